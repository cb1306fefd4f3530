#!/usr/bin/env python
"""Scaling benchmark: fit wall time and peak memory against the number of samples N*M and against K.

Data: LASA 'Angle', demos 0-2, each resampled to ``n`` samples (a cubic spline in time: the same
paths at any sample rate, so the fit's work grows with the samples and not with what they show);
the 3-D rows add the heading-like angle of ``problems.lasa.load_shape_with_heading``. Two
configurations of :func:`clfgmr.fit`:

* ``defaults`` - the library's defaults (K as given, L = 1, rho0 = 0.1): EM and the full-data
  stage see every sample;
* ``core set`` - ``core_spacing=0.005, solver="lm"`` (the vessel pipeline's fast fit): the
  full-data stage fits block means of consecutive samples about 0.005 (internal units) long,
  with their counts, so past the rate where blocks hold several samples its size stops growing.

Each fit runs in a fresh process (its own imports and caches); the figures are the median of
``--repeat`` runs: ``fit()``'s wall time, the time of its solver stages, J, the Gauss-Newton
rows of its final stage and the process's peak resident memory (``ru_maxrss``) with what it was
before ``fit()`` (imports and data). Prints a Markdown table, a least-squares line
``wall = a + b N M`` per configuration and the log-log slope between the two largest sizes
(1 = linear), and with ``--plot FILE`` draws the figure.

Usage::

    python scripts/bench_scaling.py                       # the N*M sweep and the K sweep, 2-D and 3-D
    python scripts/bench_scaling.py --sizes 1000 3000 --ks 5 --repeat 1     # a quick look
    python scripts/bench_scaling.py --plot docs/scaling.png
    python scripts/bench_scaling.py --day                 # one day of a 10 Hz log (864 000 samples), core set
    python scripts/bench_scaling.py --configs defaults --sizes --ks --sizes-3d 30000 90000 --max-iter 15 \
        --repeat 1 --baseline /tmp/base                   # peak memory beside another checkout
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

CONFIGS = {"defaults": {}, "core set": {"core_spacing": 0.005, "solver": "lm"}}
N_DEMOS = 3


def child(spec: dict) -> None:
    """One fit described by ``spec`` (dims, n per demo, K, config, the checkout's root, an
    iteration limit or None); prints one JSON line."""
    import resource

    sys.path.insert(0, spec["root"])
    for name in [m for m in sys.modules if m == "clfgmr" or m.startswith(("clfgmr.", "problems"))]:
        del sys.modules[name]

    import sklearn.mixture  # noqa: F401  - a one-time import, kept out of the timings

    from clfgmr import fit
    from clfgmr.metrics import velocity_rms
    from problems.lasa import load_shape_resampled, load_shape_with_heading

    n = spec["n"]
    demos = (load_shape_resampled("Angle", list(range(N_DEMOS)), n) if spec["dims"] == 2
             else load_shape_with_heading("Angle", list(range(N_DEMOS)), n))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        limit = {} if spec.get("max_iter") is None else {"max_iter": spec["max_iter"]}
        model = fit(demos, n_gaussians=spec["k"], n_asym=1, rho0=0.1, random_state=0, **CONFIGS[spec["config"]], **limit)
        wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    r = model.fit_result
    final = r.stages[-1]
    print(json.dumps({"wall": wall, "stages_time": sum(s.time for s in r.stages), "vrms": velocity_rms(model, demos),
                      "per_iteration": final.time / max(final.iterations, 1),
                      "iterations": [s.iterations for s in r.stages], "samples": int(sum(len(p) for p in demos.positions)),
                      "rss_before": before, "rss_peak": peak}))


def run(spec: dict, repeat: int) -> dict:
    outs = []
    for _ in range(repeat):
        proc = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True,
                              env={**os.environ, "PYTHONHASHSEED": "0"})
        if proc.returncode != 0:
            raise SystemExit(f"fit {spec} failed:\n{proc.stderr[-3000:]}")
        outs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    med = {key: statistics.median(o[key] for o in outs) for key in ("wall", "stages_time", "per_iteration", "vrms", "rss_before",
                                                                  "rss_peak")}
    return {**spec, **med, "samples": outs[0]["samples"], "iterations": outs[0]["iterations"]}


def line(rows: list[dict], key: str) -> tuple[float, float, float]:
    """Least squares ``rows[key] = a + b N`` and the log-log slope between the two largest N."""
    import numpy as np

    n = np.array([r["samples"] for r in rows], dtype=float)
    w = np.array([r[key] for r in rows])
    b, a = np.polyfit(n, w, 1)
    order = np.argsort(n)
    i, j = order[-2], order[-1]
    slope = float(np.log(w[j] / w[i]) / np.log(n[j] / n[i]))
    return float(a), float(b), slope


def table(rows: list[dict]) -> None:
    print("\n| state | config | K | N·M | fit wall [s] | solver stages [s] | iterations per stage | final stage [ms/iteration] "
          "| Vrms (all samples) | peak RSS [MiB] | of which before fit() |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['dims']}-D | {r['config']} | {r['k']} | {r['samples']} | {r['wall']:.2f} | {r['stages_time']:.2f} | "
              f"{'/'.join(map(str, r['iterations']))} | {1e3 * r['per_iteration']:.1f} | {r['vrms']:.4g} | "
              f"{r['rss_peak']:.0f} | {r['rss_before']:.0f} |")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax_n, ax_i, ax_m, ax_k) = plt.subplots(1, 4, figsize=(19, 4.6))
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["sweep"], r["dims"], r["config"]), []).append(r)
    for (sweep, dims, config), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: (r["samples"], r["k"]))
        label = f"{dims}-D K={rs[0]['k']}, {config}" if sweep == "n" else f"{dims}-D N·M={rs[0]['samples']}, {config}"
        style = "-o" if config == "defaults" else "--s"
        if sweep == "n":
            n = np.array([r["samples"] for r in rs])
            ax_n.loglog(n, [r["wall"] for r in rs], style, label=label)
            ax_i.loglog(n, [1e3 * r["per_iteration"] for r in rs], style, label=label)
            ax_m.loglog(n, [r["rss_peak"] - r["rss_before"] for r in rs], style, label=label)
        else:
            ax_k.plot([r["k"] for r in rs], [r["wall"] for r in rs], style, label=label)
    n_all = np.array(sorted({r["samples"] for r in rows if r["sweep"] == "n"}), dtype=float)
    if n_all.size:
        ref = [r for r in rows if r["sweep"] == "n" and r["samples"] == n_all[-1]]
        top = max(r["wall"] for r in ref)
        ax_n.loglog(n_all, top * n_all / n_all[-1], ":", color="grey", label="linear (slope 1)")
        top = max(1e3 * r["per_iteration"] for r in ref)
        ax_i.loglog(n_all, top * n_all / n_all[-1], ":", color="grey", label="linear (slope 1)")
    ax_n.set(xlabel="samples N·M", ylabel="fit() wall time [s]", title="time against the data")
    ax_i.set(xlabel="samples N·M", ylabel="final stage: ms per iteration", title="one iteration against the data")
    ax_k.set(xlabel="K (Gaussians)", ylabel="fit() wall time [s]", title="time against K")
    ax_m.set(xlabel="samples N·M", ylabel="peak RSS during fit() [MiB]", title="memory against the data")
    for ax in (ax_n, ax_i, ax_m, ax_k):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("clfgmr fit() on LASA Angle resampled (3 demos), medians, 2 cores")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        child(json.loads(sys.argv[2]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="*", type=int, default=[1000, 3000, 10000, 30000], help="N*M values (2-D)")
    ap.add_argument("--sizes-3d", nargs="*", type=int, default=[1000, 3000, 9000, 30000], help="N*M values (3-D, K=12)")
    ap.add_argument("--ks", nargs="*", type=int, default=[2, 5, 8, 12, 16], help="K values (2-D, N*M = 3000)")
    ap.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), default=sorted(CONFIGS))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--day", action="store_true", help="only: one day of a 10 Hz log, 864 000 samples, 2-D K=5, core set")
    ap.add_argument("--plot", type=Path, default=None, help="write the figure here (PNG)")
    ap.add_argument("--max-iter", type=int, default=None, help="FitOptions.max_iter (peak memory needs few iterations)")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout: every fit there too, alternating, printed side by side")
    args = ap.parse_args()
    specs = []
    if args.day:
        specs.append({"sweep": "day", "dims": 2, "n": 864_000 // N_DEMOS, "k": 5, "config": "core set"})
    else:
        for config in args.configs:
            specs += [{"sweep": "n", "dims": 2, "n": s // N_DEMOS, "k": 5, "config": config} for s in args.sizes]
            specs += [{"sweep": "n", "dims": 3, "n": s // N_DEMOS, "k": 12, "config": config} for s in args.sizes_3d]
            specs += [{"sweep": "k", "dims": 2, "n": 3000 // N_DEMOS, "k": k, "config": config} for k in args.ks]
    here = str(Path(__file__).resolve().parents[1])
    roots = [here] if args.baseline is None else [str(args.baseline.resolve()), here]
    specs = [{**spec, "max_iter": args.max_iter, "root": root} for spec in specs for root in roots]
    print(f"{len(specs)} fits x {args.repeat} runs, each a fresh process; medians", flush=True)
    rows, done = [], {}
    for spec in specs:
        key = (spec["dims"], spec["n"], spec["k"], spec["config"], spec["root"])
        if key not in done:  # a fit in both sweeps runs once
            done[key] = run(spec, 1 if args.day else args.repeat)
            r = done[key]
            print(f"  {'' if len(roots) == 1 else ('baseline ' if r['root'] != here else 'current  ')}"
                  f"{r['dims']}-D {r['config']:8s} K={r['k']:2d} N·M={r['samples']:6d}: wall {r['wall']:7.2f} s "
                  f"(stages {r['stages_time']:.2f}) {1e3 * r['per_iteration']:.1f} ms/iteration at the end, "
                  f"iterations {r['iterations']}, Vrms {r['vrms']:.4g}, peak {r['rss_peak']:.0f} MiB "
                  f"(before fit {r['rss_before']:.0f})", flush=True)
        rows.append({**done[key], "sweep": spec["sweep"]})
    if args.baseline is not None:
        print("\nbaseline:")
        table([r for r in rows if r["root"] != here])
        print("\ncurrent:")
        rows = [r for r in rows if r["root"] == here]
    table(rows)
    for dims in (2, 3):
        for config in args.configs:
            rs = [r for r in rows if r["sweep"] == "n" and r["dims"] == dims and r["config"] == config]
            if len(rs) >= 2:
                a, b, slope = line(rs, "wall")
                ai, bi, slope_i = line(rs, "per_iteration")
                print(f"{dims}-D {config}: wall ≈ {a:.2f} s + {1e3 * b:.3f} s per 1000 samples (log-log slope between "
                      f"the two largest {slope:.2f}); final stage ≈ {1e3 * ai:.2f} ms + {1e6 * bi:.3f} ms per 1000 samples "
                      f"per iteration (slope {slope_i:.2f})")
    if args.plot is not None:
        plot(rows, args.plot)


if __name__ == "__main__":
    main()
