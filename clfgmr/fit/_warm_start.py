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

__all__ = ["WarmStart", "warm_start", "refit_experts", "initial_theta"]


@dataclass(frozen=True)
class WarmStart:
    """The data in internal units and the EM mixture fitted to them."""

    scaling: Scaling
    x: FloatArray  # (n, d) internal positions
    v: FloatArray  # (n, d) internal velocities
    gmm: GMMParameters


def warm_start(demos: Demonstrations, n_gaussians: int, random_state: int | None, n_init: int = 1) -> WarmStart:
    """Scale the data (:meth:`Scaling.from_data`) and fit the EM GMM on ``[x, v]`` (the best of
    ``n_init`` EM runs)."""
    x, v = demos.stacked()
    scaling = Scaling.from_data(x, v)
    xs = x / scaling.position_scale
    vs = v / scaling.velocity_scale
    return WarmStart(scaling, xs, vs, fit_gmm(xs, vs, n_gaussians, random_state, n_init))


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
