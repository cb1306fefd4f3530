#!/usr/bin/env python
"""Would a richer Lyapunov function close LASA's gap to GMR alone? An experiment, not the library.

docs/benchmarks.md ("Where the gap to GMR alone is") found that six LASA shapes, whose
demonstrations climb the fitted WSAQF at 21-30 % of their samples, carry most of the gap. This
script keeps EM-GMR (K = 8, seeded ``--seed``, default 0) fixed and fits only the Lyapunov function, by Ipopt
(L-BFGS) on the closed-loop velocity error at every 5th sample, with Sontag's formula at a
constant gain ``rho0`` (no gain on the data, no control step, no rest), for two families:

* ``wsaqf``: the library's ``V = x'P0 x + max(x'P1(x - mu), 0)^2`` (trace P0 = 2);
* ``diffeo``: the same ``W`` of ``y = tau(x)``, ``tau`` = ``--layers`` maps ``y -> y + sum_j
  c_j (phi_j(y) - phi_j(0))`` with ``--centres`` Gaussian bumps ``phi_j`` of width ``--width``
  (internal units) at k-means centres of the data, each map's ``sum_j |c_j| e^-1/2 / width <=
  0.9`` (a constraint): each map is then ``y`` plus a displacement of Lipschitz constant below 1,
  so invertible, with ``tau(0) = 0``. ``V = W(tau(x))`` is positive definite and ``grad V =
  D tau' grad W(tau)`` vanishes only at 0, so Sontag's formula keeps ``dV/dt < 0`` for any
  parameters (the structural guarantee carries over).

Per shape: the fit's J, the SEA of explicit Euler reproductions from each demo's start at its dt
(mm², the all-demos protocol of bench_lasa), the share of samples that climb V
(``metrics.climb_fraction``'s definition) and 200 random starts (data box + 20 %, Euler, 5x the
longest demo, within 1 % of the workspace).

    python scripts/exp_diffeo_v.py BendedLine Leaf_2              # both families
    python scripts/exp_diffeo_v.py --family diffeo --layers 3 --centres 16 --width 0.3 --rho0 0.2
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import casadi as ca
import numpy as np
from bench_lasa import gmr_alone
from sklearn.cluster import KMeans

from clfgmr.clf import energy, sontag_control
from clfgmr.metrics import swept_error_area


def _spd(l: ca.MX) -> ca.MX:
    c = ca.vertcat(ca.horzcat(ca.exp(l[0]), 0), ca.horzcat(l[1], ca.exp(l[2])))
    return ca.mtimes(c, c.T)


def run_shape(name: str, family: str, layers: int, centres: int, width: float, rho0: float,
              seed: int = 0) -> dict[str, float]:
    from problems.lasa import load_shape

    data = load_shape(name)
    gmr = gmr_alone(data, 8, seed)
    ps, vs = np.asarray(gmr.scaling.position_scale), np.asarray(gmr.scaling.velocity_scale)
    params_gmr = gmr.field_parameters()
    x, v = data.stacked()
    z, w = x / ps, v / vs
    nc = centres if family == "diffeo" else 0
    cent = KMeans(nc, n_init=4, random_state=seed).fit(z).cluster_centers_ if nc else np.zeros((0, 2))
    n_c = 2 * nc * layers
    th = ca.SX.sym("theta", 3 + 3 + 2 + n_c)  # P0's factor, P1's factor, mu, the bumps' coefficients
    p0r = _spd(th[0:3])
    p0 = 2 * p0r / ca.trace(p0r)
    p1, mu = _spd(th[3:6]), th[6:8]
    X = ca.SX.sym("x", 2)
    y = X
    lips = []
    for layer in range(layers if nc else 0):
        base = y
        total = 0
        for j in range(nc):
            c = th[8 + 2 * (layer * nc + j): 10 + 2 * (layer * nc + j)]
            m = ca.DM(cent[j])
            phi0 = float(np.exp(-np.sum(cent[j] ** 2) / (2 * width**2)))
            y = y + c * (ca.exp(-ca.sumsqr(base - m) / (2 * width**2)) - phi0)
            total = total + ca.sqrt(ca.sumsqr(c) + 1e-12)
        lips.append(total * np.exp(-0.5) / width)
    V = energy(y, p0, [p1], [mu])
    grad = ca.gradient(V, X)
    vg = params_gmr.gmr(X)
    f = vg + sontag_control(vg, grad, rho0)
    F = ca.Function("f", [X, th], [f])
    G = ca.Function("g", [X, th], [grad])
    zs, ws = z[::5], w[::5]
    t = ca.MX.sym("t", th.shape[0])
    r = F.map(zs.shape[0])(ca.DM(zs.T), t) - ca.DM(ws.T)
    g = ca.vertcat(*[ca.Function("lip", [th], [q])(t) for q in lips]) if lips else ca.MX(0, 1)
    solver = ca.nlpsol("s", "ipopt", {"x": t, "f": ca.sumsqr(r) / (2 * zs.shape[0]), "g": g},
                       {"ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": 400,
                        "ipopt.hessian_approximation": "limited-memory"})
    x0 = np.zeros(th.shape[0])
    x0[6:8] = -0.3
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solver(x0=x0, lbg=-np.inf, ubg=0.9)
    fit_time = time.perf_counter() - t0
    theta = ca.DM(sol["x"])
    fn = ca.Function("fn", [X], [F(X, theta)])
    seas = []
    for pos, tt in zip(data.positions, data.times):
        dt, zz, path = float(tt[1] - tt[0]), pos[0] / ps, [pos[0] / ps]
        for _ in range(len(pos) - 1):
            zz = zz + dt * np.asarray(fn(zz)).ravel() * vs / ps
            path.append(zz)
        seas.append(swept_error_area(pos, np.array(path) * ps))
    gz = np.asarray(G.map(z.shape[0])(ca.DM(z.T), theta)).T
    counted = np.any(gz != 0, axis=1)
    climb = float(np.mean(np.sum(gz[counted] * w[counted], axis=1) > 0))
    rng = np.random.default_rng(0)
    lo, hi = x.min(0), x.max(0)
    pad = 0.1 * (hi - lo)
    zz = (rng.uniform(lo - pad, hi + pad, (200, 2)) / ps).T
    dt = float(data.times[0][1] - data.times[0][0])
    horizon = 5 * max(float(tt[-1] - tt[0]) for tt in data.times)
    fm = fn.map(200)
    with np.errstate(all="ignore"):
        for _ in range(int(horizon / dt)):
            zz = zz + dt * np.asarray(fm(zz)) * (vs / ps)[:, None]
    dist = np.linalg.norm(zz.T * ps, axis=1)
    home = float(np.mean(dist < 0.01 * float(np.max(hi - lo))))
    return {"J": float(sol["f"]), "sea": float(np.mean(seas)), "climb": climb, "home": home, "fit_time": fit_time}


def main() -> None:
    from problems.lasa import SHAPES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shapes", nargs="*", default=None)
    parser.add_argument("--family", choices=("wsaqf", "diffeo", "both"), default="both")
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--centres", type=int, default=16)
    parser.add_argument("--width", type=float, default=0.3)
    parser.add_argument("--rho0", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0, help="EM's and the bump centres' k-means seed")
    args = parser.parse_args()
    shapes = args.shapes or list(SHAPES)
    families = ("wsaqf", "diffeo") if args.family == "both" else (args.family,)
    rows = {f: [] for f in families}
    for name in shapes:
        cells = []
        for fam in families:
            r = run_shape(name, fam, args.layers, args.centres, args.width, args.rho0, args.seed)
            rows[fam].append(r)
            cells.append(f"{fam} J {r['J']:.4f} SEA {r['sea']:7.1f} climbs V {100 * r['climb']:4.1f} % "
                         f"home {100 * r['home']:5.1f} % ({r['fit_time']:.0f} s)")
        print(f"{name:16s} " + "   ".join(cells), flush=True)
    for fam in families:
        seas = [r["sea"] for r in rows[fam]]
        print(f"{fam}: mean SEA {statistics.fmean(seas):.0f} mm², median {statistics.median(seas):.0f}, "
              f"shapes below 100 % home {sum(r['home'] < 1 for r in rows[fam])} of {len(seas)}")


if __name__ == "__main__":
    main()
