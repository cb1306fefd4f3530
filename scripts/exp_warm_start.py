#!/usr/bin/env python
"""Experiment (issue 10, item 8): choose the GMM warm start by a trajectory criterion.

    python scripts/exp_warm_start.py 6 --no-write --starts 200     # then any bench_port.py arguments

Among N EM runs (seeds s, s+1, ..., s+N-1, one k-means initialisation each; s = the fit's seed)
the warm start whose GMR field alone reproduces the demonstrations best (mean SEA of explicit
Euler rollouts from each demo's start at its dt, numpy) is kept, instead of seed s; then
``scripts/bench_port.py`` runs with that warm start patched into the fit. Not a library option:
measured mixed (docs/benchmarks.md, "Port benchmark"), kept here so that the figures can be
rerun. Candidate 0 is today's warm start, so a run where it is chosen reproduces the defaults.
"""
import importlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from scipy.special import logsumexp

proc = importlib.import_module("clfgmr.fit._procedure")
from clfgmr.demos import Scaling
from clfgmr.fit._warm_start import WarmStart
from clfgmr.gmr import fit_gmm
from clfgmr.metrics import swept_error_area

N = int(sys.argv[1])


def gmr_v(reg, x):
    """The GMR field of ``reg`` at the rows of ``x`` (numpy)."""
    lw = []
    for k in range(len(reg.priors)):
        z = (x - reg.mu_x[k]) @ reg.precision_chol[k].T
        lw.append(np.log(reg.priors[k]) - 0.5 * np.sum(z * z, axis=1) + np.sum(np.log(np.abs(np.diag(reg.precision_chol[k])))))
    lw = np.array(lw).T
    g = np.exp(lw - logsumexp(lw, axis=1, keepdims=True))
    v = np.zeros_like(x)
    for k in range(len(reg.priors)):
        v += g[:, k:k + 1] * (x @ reg.gains[k].T + reg.offsets[k])
    return v


def score(gmm, scaling, demos):
    reg = gmm.transformed(np.asarray(scaling.position_scale), np.asarray(scaling.velocity_scale)).to_regression()
    out = []
    for p, t in zip(demos.positions, demos.times):
        dt = float(t[1] - t[0])
        x = p[0].copy()[None]
        path = [x[0]]
        for _ in range(len(p) - 1):
            x = x + dt * gmr_v(reg, x)
            path.append(x[0])
        path = np.array(path)
        s = swept_error_area(p[:, :2], path[:, :2])
        out.append(s if np.isfinite(s) else np.inf)
    return float(np.mean(out))


def warm_start(demos, n_gaussians, random_state, n_init=1):
    x, v = demos.stacked()
    scaling = Scaling.from_data(x, v)
    xs = x / scaling.position_scale
    vs = v / scaling.velocity_scale
    t0 = time.perf_counter()
    cands = [fit_gmm(xs, vs, n_gaussians, (random_state or 0) + i, 1) for i in range(N)]
    scores = [score(g, scaling, demos) for g in cands]
    best = int(np.argmin(scores))
    print(f"    [warm start: candidate {best} of {N}; GMR SEA {[round(s) for s in scores]}; "
          f"{time.perf_counter() - t0:.1f} s]", flush=True)
    return WarmStart(scaling, xs, vs, cands[best])


proc.warm_start = warm_start
import bench_port  # noqa: E402 (after the patch)

sys.exit(bench_port.main(sys.argv[2:]))
