#!/usr/bin/env python
"""Fit-time benchmark: median wall time, Ipopt iterations and final J for the two issue sizes.

Cases
-----
2d   LASA 'Angle', demos 0-2 x 1000 points, K=5, L=1, fit()'s defaults
3d   LASA 'Angle' + heading-like angle, demos 0-2 x 3000 points, K=12, L=1, fit()'s defaults

``--paper`` fits with ``FitOptions.paper()`` (the paper's fit, whatever the defaults are) and
``--seed`` sets ``random_state``; ``--solver`` etc. apply on top.

The criterion is the time at which J (on all the data, internal units) first comes within 1 % of
the best J known for the case; that best J comes from a long reference run (``--reference``:
the same pipeline with the stall rule off and a large iteration limit, run once and printed), or
from ``--best`` when known. Every run also reports its own final J, and a run of ``fit()``'s
defaults' objective (no ``--paper``, ``--set`` or balanced weights) of a case in ``BEST_KNOWN``
how far its J is from the lowest one known for it and when it came within 1 %.

Side by side with another checkout (``--baseline``): each run is a fresh process of one checkout
(its own ``clfgmr``, ``problems/`` and ``scripts/``), the two alternating, ``--repeat`` rounds;
it prints the median wall time of ``fit()`` (or of the vessel pipeline's ``fit_log``) for each,
their final J and whether the two fits are the same to the last bit. The vessel cases are the
port benchmark's scenes with the vessel defaults (``entry`` = the bundled log, ``basin`` = the
generated second harbour).

Usage::

    python scripts/bench_fit.py --case 2d --repeat 5
    python scripts/bench_fit.py --case 3d --repeat 1 --seeds 0 1 2 3 4   # the speed issue's target, seed by seed
    python scripts/bench_fit.py --case 2d --reference --max-iter 3000
    python scripts/bench_fit.py --case 2d --solver ipopt --hessian exact --repeat 3   # compare configurations
    python scripts/bench_fit.py --case 3d --seed 1 --paper
    git worktree add /tmp/base HEAD~1
    python scripts/bench_fit.py --baseline /tmp/base --cases 2d 3d entry-xy entry-xyh basin-xy basin-xyh --repeat 3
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
import time
import warnings

from bench_lasa import _value as option_value  # scripts/ is the script's own directory on sys.path

from clfgmr import FitOptions, FitWarning, fit
from clfgmr.fit import PAPER
from problems.lasa import load_shape, load_shape_with_heading

#: The lowest J known for ``fit()``'s defaults' problem (any seed, solver or iteration limit: the
#: same J), and where it comes from: the speed issue's "within 1 % of the best J known".
BEST_KNOWN = {"2d": (0.009339, "--reference --max-iter 3000, seed 0 of seeds 0-4, 2026-12-21, docs/benchmarks.md")}

#: The speed issue's targets per case, (J at most, wall at most [s]): 3-D "≤ 30 s with the paper's
#: J" (0.0270), 2-D "≤ 1 s to the best J" (within 1 % of BEST_KNOWN's); a run meets its case's
#: target when its final J and its wall time are both within them (``--seeds`` prints which do).
TARGETS = {"3d": (0.0270, 30.0), "2d": (1.01 * BEST_KNOWN["2d"][0], 1.0)}

CASES = {
    "2d": dict(loader=lambda: load_shape("Angle", [0, 1, 2]), n_gaussians=5, n_asym=1),
    "3d": dict(loader=lambda: load_shape_with_heading("Angle", [0, 1, 2], 3000), n_gaussians=12, n_asym=1),
}


def run(case: str, options: FitOptions) -> dict:
    spec = CASES[case]
    demos = spec["loader"]()
    trace: list[tuple[str, float, float]] = []
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, options, progress=lambda p: trace.append((p.stage, p.elapsed, p.objective)))
    wall = time.perf_counter() - t0
    r = model.fit_result
    from clfgmr.metrics import velocity_rms

    return {"wall": wall, "J": r.objective, "vrms": velocity_rms(model, demos),
            "vrms_gmr": velocity_rms(model, demos, field="gmr"), "iterations": r.iterations, "status": r.status, "trace": trace,
            "J_gmr": r.objective_gmr, "J_warm": r.objective_warm_start, "J_prefit": r.objective_after_clf_prefit,
            "stages": [(s.stage, s.iterations, round(s.time, 2), s.status) for s in r.stages]}


def time_to(trace: list[tuple[str, float, float]], final_stage: str, target: float) -> float | None:
    """First elapsed time at which a full-data iterate has J <= target (None if never)."""
    for stage, elapsed, j in trace:
        if stage == final_stage and j <= target:
            return elapsed
    return None


VESSEL_CASES = ("entry-xy", "entry-xyh", "basin-xy", "basin-xyh")


def child(root: str, case: str, seed: int = 0) -> None:
    """One fit of ``case`` with the checkout at ``root`` (its own package, problems/ and scripts/);
    prints one JSON line: the fit's wall time, J and a digest of the fitted numbers. ``seed``: the
    LASA cases' ``random_state`` (the vessel cases fit with the vessel defaults' own)."""
    import hashlib
    import tempfile

    sys.path[:0] = [str(Path(root) / "scripts"), root]
    for name in [m for m in sys.modules if m == "clfgmr" or m.startswith(("clfgmr.", "problems"))]:
        del sys.modules[name]
    import numpy as np
    import sklearn.mixture  # noqa: F401  - a one-time import, kept out of the timings

    import clfgmr

    assert Path(clfgmr.__file__).resolve().is_relative_to(Path(root).resolve()), clfgmr.__file__
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as tmp:
        warnings.simplefilter("ignore")
        if case in VESSEL_CASES:
            import bench_port

            scene, state = case.split("-")
            log = bench_port.scene_log(scene, Path(tmp))
            model, _, _ = bench_port.fit_scene(log, state)
        else:
            from clfgmr import fit as fit_
            from problems.lasa import load_shape as load
            from problems.lasa import load_shape_with_heading as load3

            demos = load("Angle", [0, 1, 2]) if case == "2d" else load3("Angle", [0, 1, 2], 3000)
            model = fit_(demos, n_gaussians=CASES[case]["n_gaussians"], n_asym=CASES[case]["n_asym"], random_state=seed)
    r = model.fit_result
    digest = hashlib.sha256(np.ascontiguousarray(model.gmm.means).tobytes() + np.asarray(model.p0).tobytes()).hexdigest()
    print(json.dumps({"wall": r.wall_time, "J": r.objective, "digest": digest[:16],
                      "stages": [(s.stage, s.iterations, round(s.time, 2)) for s in r.stages]}))


def compare(baseline: str, cases: list[str], repeat: int, seed: int = 0) -> None:
    """``--baseline``: each case ``repeat`` times with each checkout, alternating, medians side by
    side (``seed``: the LASA cases' ``random_state``)."""
    here = str(Path(__file__).resolve().parents[1])
    roots = {"baseline": str(Path(baseline).resolve()), "current": here}
    print(f"baseline {roots['baseline']} against current {here}; {repeat} rounds, each run a fresh process")
    rows = []
    for case in cases:
        runs: dict[str, list[dict]] = {"baseline": [], "current": []}
        for _ in range(repeat):
            for which, root in roots.items():
                out = subprocess.run([sys.executable, __file__, "--child", root, case, str(seed)], capture_output=True, text=True,
                                     check=True, env={**os.environ, "PYTHONHASHSEED": "0"})
                runs[which].append(json.loads(out.stdout.strip().splitlines()[-1]))
                print(f"  {case:10s} {which:8s} wall {runs[which][-1]['wall']:7.2f} s  J {runs[which][-1]['J']:.6g}  "
                      f"stages {runs[which][-1]['stages']}", flush=True)
        b, c = runs["baseline"], runs["current"]
        same = all(r["digest"] == b[0]["digest"] for r in b + c)
        rows.append((case, statistics.median(r["wall"] for r in b), statistics.median(r["wall"] for r in c),
                     statistics.median(r["J"] for r in b), statistics.median(r["J"] for r in c), same))
    print("\n| case | baseline: median wall [s] | current: median wall [s] | speed-up | J baseline | J current | same fit, bit for bit |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for case, wb, wc, jb, jc, same in rows:
        print(f"| {case} | {wb:.2f} | {wc:.2f} | {wb / wc:.2f}x | {jb:.6g} | {jc:.6g} | {'yes' if same else 'no'} |")


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=sorted(CASES), default="2d")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--hessian", default="gauss-newton", choices=["gauss-newton", "exact", "limited-memory", "secant"])
    ap.add_argument("--subsample", type=int, default=None, help="FitOptions.subsample (default: the library's)")
    ap.add_argument("--subsample-size", type=int, default=None, help="FitOptions.subsample_size (default: the library's)")
    ap.add_argument("--solver", choices=["ipopt", "lm"], default=None, help="FitOptions.solver (default: the library's)")
    ap.add_argument("--paper", action="store_true",
                    help="the paper's fit (FitOptions.paper(): Ipopt on every sample, rho0 0.1, no gain on the data, no "
                         "rest constraint, no control step) instead of the library's defaults; --solver etc. still apply on top")
    ap.add_argument("--seed", type=int, default=0, help="FitOptions.random_state (default 0)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                    help="several random_state values in turn, --repeat runs each, and a table of each seed's "
                         "median wall, J and whether it meets the speed issue's target (TARGETS)")
    ap.add_argument("--max-iter", type=int, default=None)
    ap.add_argument("--stall-tol", type=float, default=None)
    ap.add_argument("--no-prefit", action="store_true")
    ap.add_argument("--axis-weights", choices=["uniform", "balanced"], default="uniform",
                    help="FitOptions.axis_weights (J of 'balanced' runs is weighted: compare their Vrms)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any other FitOptions field, repeatable (numbers, true/false, none; e.g. --set "
                         "core_spacing=0.005 --set lm_acceleration=geodesic)")
    ap.add_argument("--reference", action="store_true", help="one long run (stall rule off) to get the best J")
    ap.add_argument("--best", type=float, default=None, help="best known J for the 1 %% criterion")
    ap.add_argument("--baseline", default=None, help="a checkout of the previous state: run side by side with it")
    ap.add_argument("--cases", nargs="+", default=None, choices=sorted(CASES) + list(VESSEL_CASES),
                    help="with --baseline: the cases to compare (default: --case)")
    args = ap.parse_args()
    if args.baseline is not None:
        for seed in args.seeds or [args.seed]:
            compare(args.baseline, args.cases or [args.case], args.repeat, seed)
        return

    if args.seeds:
        rows = [(seed, *measure(ap, args, seed)) for seed in args.seeds]
        # the targets are of fit()'s defaults' objective: another objective's J is not comparable
        target = TARGETS.get(args.case) if _defaults_objective(args) else None
        print("\n| seed | median wall [s] | iterations | final J | meets the target " +
              (f"(J <= {target[0]:.6g} in <= {target[1]:g} s) |" if target else "|"))
        print("| --- | --- | --- | --- | --- |")
        for seed, wall, iterations, j in rows:
            met = "" if target is None else ("yes" if j <= target[0] and wall <= target[1] else "no")
            print(f"| {seed} | {wall:.2f} | {iterations} | {j:.6f} | {met} |")
        if target is not None:
            print(f"target met on {sum(j <= target[0] and w <= target[1] for _, w, _, j in rows)} of {len(rows)} seeds")
        return
    measure(ap, args, args.seed)


def _defaults_objective(args: argparse.Namespace) -> bool:
    """Whether the runs fit ``fit()``'s defaults' objective (no ``--paper``, ``--set`` or balanced
    weights), the one ``BEST_KNOWN`` and ``TARGETS`` are of."""
    return not (args.paper or args.set or args.axis_weights != "uniform")


def measure(ap: argparse.ArgumentParser, args: argparse.Namespace, seed: int) -> tuple[float, float, float]:
    """The runs of ``args`` (one case) with ``random_state = seed``, printed as before ``--seeds``
    existed; returns the median wall [s], iterations and final J."""
    spec = CASES[args.case]
    kw = dict(n_gaussians=spec["n_gaussians"], n_asym=spec["n_asym"], random_state=seed, hessian=args.hessian)
    if args.paper:
        kw.update(PAPER)
    if args.subsample is not None:
        kw["subsample"] = args.subsample
    if args.subsample_size is not None:
        kw["subsample_size"] = args.subsample_size
    if args.solver is not None:
        kw["solver"] = args.solver
    if args.max_iter is not None:
        kw["max_iter"] = args.max_iter
    if args.stall_tol is not None:
        kw["stall_tol"] = args.stall_tol
    if args.no_prefit:
        kw["clf_prefit"] = False
    kw["axis_weights"] = args.axis_weights
    for item in args.set:
        key, sep, val = item.partition("=")
        if not sep or not key.strip():
            ap.error(f"--set {item!r}: give KEY=VALUE")
        kw[key.strip()] = option_value(val.strip())
    if args.reference:
        kw["stall_tol"] = 0.0
        kw.setdefault("max_iter", 3000)
    options = FitOptions(**kw)
    import sklearn.mixture  # noqa: F401  - a one-time ~1 s import, kept out of the timings

    print(f"case {args.case}: {kw}  (wall times exclude the one-time scikit-learn import)")
    runs = [run(args.case, options) for _ in range(1 if args.reference else args.repeat)]
    best = args.best if args.best is not None else min(r["J"] for r in runs)
    for i, r in enumerate(runs):
        t1 = time_to(r["trace"], "joint", 1.01 * best)
        print(f"run {i}: wall {r['wall']:.2f}s  J {r['J']:.6f}  Vrms {r['vrms']:.4g} (its GMR alone {r['vrms_gmr']:.4g})  "
              f"iterations {r['iterations']}  status {r['status']}  "
              f"time to J<=1.01*best {'never' if t1 is None else f'{t1:.2f}s'}  stages {r['stages']}")
    print(f"warm start: J(GMR alone) {runs[0]['J_gmr']:.6f}  J(closed loop, P=I) {runs[0]['J_warm']:.6f}  "
          f"after CLF pre-fit {runs[0]['J_prefit']:.6f}")
    walls = [r["wall"] for r in runs]
    t1s = [time_to(r["trace"], "joint", 1.01 * best) for r in runs]
    print(f"MEDIAN wall {statistics.median(walls):.2f}s  iterations {statistics.median(r['iterations'] for r in runs)}  "
          f"final J {statistics.median(r['J'] for r in runs):.6f}  best J used {best:.6f}  "
          f"time-to-1% {statistics.median([t for t in t1s if t is not None]) if any(t is not None for t in t1s) else 'never'}")
    if args.case in BEST_KNOWN and _defaults_objective(args) and args.best is None:
        known, source = BEST_KNOWN[args.case]
        t_known = [time_to(r["trace"], "joint", 1.01 * known) for r in runs]
        reached = [t for t in t_known if t is not None]
        print(f"best J known for fit()'s defaults: {known:.6f} ({source}); median final J "
              f"{100 * (statistics.median(r['J'] for r in runs) / known - 1):+.1f} % from it; within 1 % of it: "
              + (f"{len(reached)} of {len(runs)} runs, median {statistics.median(reached):.2f}s" if reached else "never"))
    if args.reference:
        tr = runs[0]["trace"]
        marks = []
        for q in (0.2, 0.05, 0.01, 0.001):
            t = time_to(tr, "joint", (1 + q) * best)
            marks.append(f"{q:.1%}: {'never' if t is None else f'{t:.2f}s'}")
        print("reference trace, time to within " + ", ".join(marks))
    return statistics.median(walls), statistics.median(r["iterations"] for r in runs), statistics.median(r["J"] for r in runs)


if __name__ == "__main__":
    main()
