"""The warm start: internal scaling, the EM GMM (scikit-learn), least-squares experts, the
paper's initial Lyapunov function (``P_l = I``, ``mu_l = 0``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import casadi as ca
import numpy as np

from .._typing import FloatArray
from ..demos import Demonstrations, Scaling
from ..gmr import GMMParameters, RegressionGMM, fit_gmm, responsibilities
from ._layout import Layout

__all__ = ["WarmStart", "warm_start", "phase_mixture", "refit_experts", "initial_theta"]


@dataclass(frozen=True)
class WarmStart:
    """The data in internal units and the EM mixture fitted to them."""

    scaling: Scaling
    x: FloatArray  # (n, d) internal positions
    v: FloatArray  # (n, d) internal velocities
    gmm: GMMParameters


def warm_start(demos: Demonstrations, n_gaussians: int, random_state: int | None, n_init: int = 1,
               seeding: str = "kmeans") -> WarmStart:
    """Scale the data (:meth:`Scaling.from_data`) and fit the EM GMM on ``[x, v]``: from
    ``n_init`` k-means initialisations (the most likely run is kept) or, with ``seeding`` "phase"
    or "time", from :func:`phase_mixture`."""
    x, v = demos.stacked()
    scaling = Scaling.from_data(x, v)
    xs = x / scaling.position_scale
    vs = v / scaling.velocity_scale
    init = None
    if seeding != "kmeans":
        init = phase_mixture(demos, scaling, n_gaussians, by=seeding)
    return WarmStart(scaling, xs, vs, fit_gmm(xs, vs, n_gaussians, random_state, n_init, init=init))


def phase_mixture(demos: Demonstrations, scaling: Scaling, n_gaussians: int, by: str = "phase") -> GMMParameters:
    """A deterministic starting mixture along the demonstrations: each demo is cut into
    ``n_gaussians`` pieces of equal length of its path (``by="phase"``) or of equal duration
    (``by="time"``), and Gaussian k is the sample mean and covariance (in internal units, over
    ``[x, v]``) of every demo's k-th piece, with a prior proportional to its samples.

    This is the time-based initialisation of the LfD literature (e.g. Calinon's GMR toolbox).
    Unlike k-means it draws nothing at random, so the seed does not matter, and a small change of
    the data gives a nearby start (a sample more or less changes one piece by that sample). A piece's covariance gets
    a ridge of 1e-3 of the data's own variance per component, so a straight piece is not singular."""
    pieces: list[list[FloatArray]] = [[] for _ in range(n_gaussians)]
    for p, v, t in zip(demos.positions, demos.velocities, demos.times):
        ps, vs = p / scaling.position_scale, v / scaling.velocity_scale
        if by == "phase":
            s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ps, axis=0), axis=1))]
        elif by == "time":
            s = np.asarray(t, dtype=float) - float(t[0])
        else:
            raise ValueError(f"seeding must be 'kmeans', 'phase' or 'time', got {by!r}")
        if s[-1] <= 0:
            s = np.arange(ps.shape[0], dtype=float)
        piece = np.minimum((s / s[-1] * n_gaussians).astype(int), n_gaussians - 1)
        z = np.hstack([ps, vs])
        for k in range(n_gaussians):
            pieces[k].append(z[piece == k])
    x, v = demos.stacked()
    z_all = np.hstack([x / scaling.position_scale, v / scaling.velocity_scale])
    ridge = 1e-3 * np.diag(np.var(z_all, axis=0) + 1e-12)
    counts, means, covs = [], [], []
    for k in range(n_gaussians):
        zk = np.vstack(pieces[k])
        if zk.shape[0] == 0:  # a demo shorter than K samples leaves a piece empty: borrow the nearest samples
            zk = z_all[np.argsort(np.abs(np.arange(z_all.shape[0]) - (k + 0.5) * z_all.shape[0] / n_gaussians))[:2]]
        counts.append(zk.shape[0])
        means.append(zk.mean(axis=0))
        centred = zk - means[-1]
        covs.append(centred.T @ centred / max(1, zk.shape[0] - 1) + ridge)
    priors = np.asarray(counts, dtype=float)
    return GMMParameters(priors / priors.sum(), np.array(means), np.array(covs))


def refit_experts(reg: RegressionGMM, xs: FloatArray, vs: FloatArray, ridge: float = 1e-8) -> RegressionGMM:
    """Least-squares experts for the GMM's gating: the GMR field is linear in (A_k, c_k), so
    with the responsibilities gamma_k(x) held fixed the velocity-optimal gains solve one linear
    least-squares problem (a tiny ridge keeps it well posed for components with little data)."""
    k, d = reg.mu_x.shape
    x = ca.MX.sym("x", d, xs.shape[0])
    gamma_fn = ca.Function(
        "gamma",
        [x],
        [responsibilities(x, ca.DM(reg.priors), [ca.DM(m) for m in reg.mu_x], [ca.DM(w) for w in reg.precision_chol])],
    )
    gamma = np.array(gamma_fn(xs.T)).T  # (n, K)
    features = np.hstack([xs, np.ones((xs.shape[0], 1))])  # (n, d + 1)
    design = (gamma[:, :, None] * features[:, None, :]).reshape(xs.shape[0], k * (d + 1))
    gram = design.T @ design
    gram[np.diag_indices_from(gram)] += ridge * max(1.0, float(np.trace(gram)) / gram.shape[0])
    coef = np.linalg.solve(gram, design.T @ vs).reshape(k, d + 1, d)  # coef[k] maps [x, 1] -> v
    gains = np.transpose(coef[:, :d, :], (0, 2, 1))
    offsets = cast(FloatArray, coef[:, d, :])
    return RegressionGMM(reg.priors, reg.mu_x, reg.precision_chol, gains, offsets, reg.conditional_cov)


def initial_theta(layout: Layout, reg: RegressionGMM) -> FloatArray:
    """The decision vector of ``reg`` with the paper's initial energy ``P_0 = P_l = I``, ``mu_l = 0``."""
    d, l = layout.n_dims, layout.n_asym
    return layout.pack(
        reg.priors,
        reg.mu_x,
        reg.precision_chol,
        reg.gains,
        reg.offsets,
        np.eye(d),
        np.tile(np.eye(d), (l, 1, 1)),
        np.zeros((l, d)),
    )
