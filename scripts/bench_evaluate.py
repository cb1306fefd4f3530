#!/usr/bin/env python
"""How long ``clfgmr evaluate``'s random-start check takes: today's path beside the previous one.

    python scripts/bench_evaluate.py                 # bundled entry log (xy) and held-out basin (xyh), 3 runs each
    python scripts/bench_evaluate.py --repeat 1 --scenes entry

Each scene's log is fitted once with the CLI's defaults (``clfgmr fit LOG --state S``). Then
1000 random starts (data box + 20 %, 5x the longest demo, RK4 at twice the data period) are
checked, alternately, by

* ``before``: the previous implementation, rebuilt here: every start to the full horizon through
  ``GuidanceModel.rollout`` (``mapaccum``, the whole path stored, chunks of <= 160 MB), on
  CasADi's virtual machine (``CLFGMR_JIT=0``);
* ``now``: :func:`clfgmr.metrics.convergence_from_random_starts` (``fold`` on every core, a
  compiled step, starts stopped inside the certified level set).

Printed: the median wall time, the fraction that arrives, and whether the two agree on every
start (arrived or not).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # problems/ lives at the repository root

import argparse
import math
import os
import statistics
import tempfile
import time

import numpy as np
from bench_port import fit_scene, scene_log  # scripts/ is on the path when a script runs

from clfgmr import GuidanceModel
from clfgmr.demos import Demonstrations
from clfgmr.metrics import convergence_from_random_starts, distance_to_target


def before(model: GuidanceModel, demos: Demonstrations, n_starts: int) -> tuple[float, np.ndarray]:
    """The previous check (commit dc25cae), same starts, horizon, step and tolerance."""
    x, _ = demos.stacked()
    lo, hi = x.min(axis=0), x.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * 1.2
    half = np.where(half > 0, half, 1.0)
    starts = centre + np.random.default_rng(0).uniform(-1, 1, (n_starts, x.shape[1])) * half
    horizon = 5.0 * max(float(t[-1] - t[0]) for t in demos.times)
    period = min(float(np.min(np.diff(t))) for t in demos.times)
    n_steps = int(min(20000, max(100, math.ceil(horizon / (2 * period)))))
    chunk = max(1, 20_000_000 // ((n_steps + 1) * x.shape[1]))
    os.environ["CLFGMR_JIT"] = "0"
    try:
        with np.errstate(all="ignore"):
            ends = np.vstack([model.rollout(starts[i:i + chunk], horizon / n_steps, n_steps)[:, -1]
                              for i in range(0, n_starts, chunk)])
    finally:
        os.environ.pop("CLFGMR_JIT")
    dist = distance_to_target(model, ends)
    return horizon, np.where(np.isfinite(dist), dist, np.inf)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["entry:xy", "basin:xyh"], help="SCENE:STATE pairs")
    parser.add_argument("--starts", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"python scripts/bench_evaluate.py --scenes {' '.join(args.scenes)} --starts {args.starts} --repeat {args.repeat}")
    print("| scene, state | before: median wall | now: median wall | speed-up | arrived before / now | same verdict per start |")
    print("| --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for pair in args.scenes:
            scene, state = pair.split(":")
            model, prep, _ = fit_scene(scene_log(scene, Path(tmp)), state)
            t_before, t_now = [], []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                _, dist_before = before(model, prep.demos, args.starts)
                t_before.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                now = convergence_from_random_starts(model, prep.demos, n_starts=args.starts)
                t_now.append(time.perf_counter() - t0)
            a, b = statistics.median(t_before), statistics.median(t_now)
            arrived_before = dist_before <= now.tolerance
            arrived_now = now.final_distances <= now.tolerance
            print(f"| {scene}, {state} | {a:.1f} s | {b:.1f} s | {a / b:.1f}x | {100 * arrived_before.mean():.1f} % / "
                  f"{100 * arrived_now.mean():.1f} % | {'yes' if np.array_equal(arrived_before, arrived_now) else 'no'} "
                  f"({int(np.sum(arrived_before != arrived_now))} differ) |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
