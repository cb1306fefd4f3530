#!/usr/bin/env python
"""Item 8 of the convergence issue, stage by stage: where does a small change of the data move
the fit? Fits one port scene and state with the vessel defaults, and again with one perturbation
of ``scripts/bench_port.py --perturb``, and prints J after each stage (the CLF pre-fit, the
subsampled and the full-data joint stage, with their status and iterations) and each demo's SEA.

    python scripts/exp_item8.py basin xy "every 100th sample dropped"
    python scripts/exp_item8.py entry xyh "target +1 cm" stall_iter=40     # FitOptions overrides after it
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_port as bp
import numpy as np

from clfgmr.metrics import evaluate_demos


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__)
        return 2
    scene, state, kind = argv[:3]
    sets = dict(bp._option(s) for s in argv[3:])
    with tempfile.TemporaryDirectory() as tmp:
        log = bp.scene_log(scene, Path(tmp))
        seas = {}
        prep0 = None
        for name in ("base", kind):
            if prep0 is None:
                lg, over = log, {}
            else:
                lg, over = bp.perturbed(log, prep0, kind)
            model, prep, wall = bp.fit_scene(lg, state, **{**sets, **over})
            prep0 = prep0 or prep
            r = model.fit_result
            assert r is not None
            stages = ", ".join(f"{s.stage} {s.objective:.6g} ({s.status}, {s.iterations} it)" for s in r.stages)
            print(f"{name}: fit {wall:.1f} s; J GMR alone {r.objective_gmr:.6g}, warm start {r.objective_warm_start:.6g}, "
                  f"after the CLF pre-fit {r.objective_after_clf_prefit:.6g}; {stages}; final {r.objective:.6g}", flush=True)
            seas[name] = np.array([s.sea for s in evaluate_demos(model, prep.demos)])
            print(f"  SEA per demo [m²]: {np.round(seas[name]).tolist()}", flush=True)
        change = np.abs(seas[kind] - seas["base"]) / seas["base"]
        print(f"SEA change per demo: {np.round(100 * change, 1).tolist()} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
