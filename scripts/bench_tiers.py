#!/usr/bin/env python
"""What compiling in two tiers saves a fit: the same fits with the optimised compiler alone
("one tier", the behaviour before) and with :func:`clfgmr._jit.tiered` ("two tiers"), each in a
fresh process with an empty compiled-function cache (a first fit of its structure), alternating.

    python scripts/bench_tiers.py                          # 3 rounds, the shapes below
    python scripts/bench_tiers.py --repeat 1 --shapes Worm --options faithful

Each fit is LASA's all-demos protocol of ``scripts/bench_lasa.py`` (all 7 demos, K = 8, L = 1,
seed 0) with ``FitOptions.faithful(warm_starts=1)`` (``--options faithful``, the default: the
preset with one warm start, as benchmarks.md's figures were measured; the starts do not change
the Jacobian the tiers compile) or ``fit()``'s
defaults (``--options defaults``: no function is long enough for two tiers, the control). Printed
per shape and mode: the median wall time of the fit (``fit()`` alone, inside the process), the
median time of each stage, and whether the final J is the same double in every run (the tiers
compute the same numbers, so the fit's path is the same).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # problems/ lives at the repository root

import argparse
import json
import os
import statistics
import subprocess
import tempfile

ONE_FIT = r"""
import json, sys, time, warnings
sys.path.insert(0, sys.argv[1])
from clfgmr import _jit, fit
from clfgmr.fit import FitOptions
from problems.lasa import load_shape
if sys.argv[3] == "one":
    _jit.TIERED_MIN_INSTRUCTIONS = 10**12  # nothing is long enough: the optimised compiler alone
base = FitOptions.faithful(warm_starts=1) if sys.argv[4] == "faithful" else FitOptions()
import dataclasses
options = dataclasses.replace(base, n_gaussians=8, n_asym=1, random_state=0)
data = load_shape(sys.argv[2])
warnings.simplefilter("ignore")
t0 = time.perf_counter()
model = fit(data, options)
wall = time.perf_counter() - t0
r = model.fit_result
print(json.dumps({"wall": wall, "J": r.objective.hex(), "stages": [[s.stage, s.iterations, s.time] for s in r.stages]}))
"""


def one_fit(shape: str, mode: str, options: str) -> dict:
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="clfgmr-tiers-") as cache:
        env = {**os.environ, "CLFGMR_JIT_CACHE": cache}
        out = subprocess.run([sys.executable, "-c", ONE_FIT, str(root), shape, mode, options], env=env,
                             capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", nargs="+", default=["CShape", "Worm", "Sshape"])
    parser.add_argument("--repeat", type=int, default=3, help="rounds (each: one tier, then two tiers, per shape)")
    parser.add_argument("--options", choices=("faithful", "defaults"), default="faithful")
    args = parser.parse_args()
    print(f"python scripts/bench_tiers.py --shapes {' '.join(args.shapes)} --repeat {args.repeat} --options {args.options}")
    runs: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.repeat):
        for shape in args.shapes:
            for mode in ("one", "two"):
                runs.setdefault((shape, mode), []).append(one_fit(shape, mode, args.options))
    print("| shape | fit, one tier | fit, two tiers | stages, one tier | stages, two tiers | same J in every run |")
    print("| --- | --- | --- | --- | --- | --- |")
    for shape in args.shapes:
        cells, js = [], set()
        for mode in ("one", "two"):
            rs = runs[(shape, mode)]
            cells.append(f"{statistics.median(r['wall'] for r in rs):.2f} s")
            js |= {r["J"] for r in rs}
        stage_cells = []
        for mode in ("one", "two"):
            rs = runs[(shape, mode)]
            stages = [f"{name} {statistics.median(r['stages'][i][2] for r in rs):.2f}"
                      for i, (name, _, _) in enumerate(rs[0]["stages"])]
            stage_cells.append(", ".join(stages))
        print(f"| {shape} | {cells[0]} | {cells[1]} | {stage_cells[0]} | {stage_cells[1]} | "
              f"{'yes' if len(js) == 1 else 'NO: ' + ' '.join(sorted(js))} |")


if __name__ == "__main__":
    main()
