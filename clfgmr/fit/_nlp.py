"""The NLP of one stage: bounds, constraints, projection, and the stage itself.

Everything derives from one residual (:mod:`._residual`, ``r = sqrt(w) * (v - f(x))`` per
sample) and its Gauss-Newton Jacobian (:mod:`._jacobian`); both are re-exported here. A
:class:`Stage` says what is solved (which parameters are free, on which data, with which
constraints); :func:`build` turns it into a :class:`StageProblem` for :mod:`._ipopt` and :mod:`._lm`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._sym import Sym
from .._typing import FloatArray, IntArray
from ..field import LoopSettings
from ..gmr import responsibilities
from ._jacobian import NormalEquations, ResidualJacobian, residual_jacobian
from ._layout import Layout
from ._residual import Windows, axis_weights, objective_function, residual, residuals, window_residuals

__all__ = ["Stage", "StageProblem", "Proximal", "proximal_scale",
           "ResidualJacobian", "NormalEquations", "Windows", "build", "residuals", "window_residuals",
           "objective_function", "axis_weights", "project", "bounds", "residual", "residual_jacobian"]

#: Lower bound of every diagonal entry of a triangular factor (W_k, R_0, R_l): SPD by construction.
MIN_DIAG = 1e-3
#: Bound on the entries of the Cholesky factors R_l of P_l (internal units, where the data span
#: [-1, 1]): without it the fit can make the asymmetric terms arbitrarily steep off the data,
#: which leaves stability intact but makes the closed loop stiff (RK4 and on-board integrators
#: then need tiny steps).
MAX_ASYM_CHOL = 3.0


# --- bounds, constraints, projection ----------------------------------------------------------


def bounds(layout: Layout) -> tuple[FloatArray, FloatArray]:
    """Box bounds: priors inside the simplex, positive diagonals of the triangular factors,
    ``|R_l| <= MAX_ASYM_CHOL``."""
    lbx = np.full(layout.size, -np.inf)
    ubx = np.full(layout.size, np.inf)
    sl = layout.slices()
    if layout.n_gaussians == 1:  # the simplex is a point
        lbx[sl["priors"]] = ubx[sl["priors"]] = 1.0
    else:
        lbx[sl["priors"]] = 1e-6
        ubx[sl["priors"]] = 1 - 1e-6
    lbx[sl["p_chol"]] = -MAX_ASYM_CHOL
    ubx[sl["p_chol"]] = MAX_ASYM_CHOL
    lbx[layout.diagonal_mask()] = MIN_DIAG
    return lbx, ubx


def _scale_constraint(layout: Layout, theta: Sym, offset: int) -> Sym:
    """``trace(P_0) - d = |R_0|_F^2 - d`` (= 0): fixes the scale of V.

    ``V`` and ``c V`` certify the same stability, but Sontag's ``rho = rho_0 sqrt(a^2 + |b|^4)``
    is not scale-invariant: near the target the guaranteed decrease is ``~ rho_0 |grad V|^2``. With
    a free scale the fit shrinks V to weaken the correction (trading convergence speed for
    fidelity), which makes ``rho_0`` meaningless and convergence slow. Fixing ``trace(P_0) = d``
    (internal units) restores ``rho_0`` as the knob the paper describes.
    """
    sl = layout.slices()["p0_chol"]
    r0 = theta[sl.start + offset : sl.stop + offset]
    return ca.sumsqr(r0) - layout.n_dims


@functools.lru_cache(maxsize=32)
def _gating_at_target(layout: Layout) -> ca.Function:
    """``theta -> gamma(0)`` (K, 1), :func:`clfgmr.gmr.responsibilities` at the target as one MX
    Function of the whole vector: the same matrix kernels as evaluating that expression on DM
    numbers (the same doubles, checked on 5000 random parameter sets), without building a DM
    expression at every call (the projection runs at every step of the Levenberg-Marquardt loop:
    3.3 ms a call that way for K = 12, d = 3)."""
    theta = ca.MX.sym("theta", layout.size)
    sym = layout.unpack_sym(theta)
    gamma = responsibilities(ca.DM.zeros(layout.n_dims, 1), sym["priors"], sym["mu_x"], sym["precision_chol"])
    return ca.Function("clfgmr_gating_at_target", [theta], [gamma])


def project(layout: Layout, theta: FloatArray) -> FloatArray:
    """Exact projection onto the equality constraints, in closed form.

    Priors are normalised (the gating depends on their ratios only), ``R_0`` is rescaled to
    ``|R_0|_F^2 = d`` (the GMR does not depend on it), and, with ``layout.rest_at_target``, the
    offsets get the minimum-norm correction that makes ``sum_k gamma_k(0) c_k = 0`` (linear in
    ``c`` for the given gating): the numbers of the field that :meth:`Layout.field_parameters`
    builds, which the model keeps.
    """
    out = np.array(theta, dtype=float)
    sl = layout.slices()
    out[sl["priors"]] /= out[sl["priors"]].sum()
    r0 = out[sl["p0_chol"]]
    out[sl["p0_chol"]] = r0 * np.sqrt(layout.n_dims / float(r0 @ r0))
    if layout.rest_at_target:
        gamma = np.array(_gating_at_target(layout)(out)).reshape(-1)
        offsets = out[sl["offsets"]].reshape(layout.n_gaussians, layout.n_dims)
        residual_at_zero = gamma @ offsets
        offsets = offsets - np.outer(gamma, residual_at_zero) / float(gamma @ gamma)
        out[sl["offsets"]] = offsets.reshape(-1)
    return out


# --- stages -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Proximal:
    """A proximal term of a joint stage: ``(weight / 2) sum_i D_i (theta_i - anchor_i)^2`` added
    to its objective, ``D`` the diagonal of the stage's Gauss-Newton matrix ``J_r^T J_r / N`` at
    ``anchor`` (plus ``1e-6`` of its mean: the metric the Levenberg-Marquardt loop damps in,
    unchanged when a parameter is rescaled). ``anchor``: the full parameter vector the joint
    stages leave from (after the CLF pre-fit, projected)."""

    anchor: FloatArray
    weight: float


def proximal_scale(problem: StageProblem, normal: NormalEquations) -> FloatArray | None:
    """``weight * D`` of ``problem``'s :class:`Proximal` (None without one), evaluated with the
    stage's own normal equations at the anchor."""
    prox = problem.stage.proximal
    if prox is None:
        return None
    diag = np.diag(normal.matrix(prox.anchor)).copy()
    out: FloatArray = prox.weight * (diag + 1e-6 * max(float(diag.mean()), 1e-300))
    return out


@dataclass(frozen=True)
class Stage:
    """What one solver stage solves.

    ``name``: 'clf', 'joint_subsampled' or 'joint'; ``x``, ``v``: its data (n, d), internal
    units; ``free_from``: the first free parameter (0: all are free; ``layout.gmr_size``: the
    Lyapunov parameters alone, the GMR held fixed); ``counts`` (n,): how many samples each row
    stands for when the rows are block means (:mod:`._core`; None: one each); ``proximal``: a
    :class:`Proximal` term (joint stages only, ``free_from = 0``).
    """

    name: str
    x: FloatArray
    v: FloatArray
    max_iter: int
    free_from: int = 0
    windows: Windows | None = None
    counts: FloatArray | None = None
    proximal: Proximal | None = None

    def __post_init__(self) -> None:
        if self.proximal is not None and self.free_from:
            raise ValueError("a proximal term is a joint stage's (free_from = 0)")

    @property
    def n_samples(self) -> float:
        """How many samples the stage's data stand for (its rows, or the sum of ``counts``)."""
        return float(self.x.shape[0]) if self.counts is None else float(np.sum(self.counts))


@dataclass(frozen=True)
class StageProblem:
    """A stage as the Ipopt driver needs it (free parameters only).

    ``constraints`` are equalities ``g(theta) = 0``; ``trace_index`` is the row of
    ``|R_0|_F^2 = d`` among them and ``trace_rows`` the entries of ``R_0`` in ``theta`` (that
    constraint's curvature, ``2 lambda I`` there, enters the Gauss-Newton Hessian).
    ``project`` maps an iterate onto the equalities exactly; ``jacobian`` builds the residual
    Jacobian Function (on demand: only the Gauss-Newton Hessian needs it).
    """

    stage: Stage
    theta: ca.MX
    residual: ca.MX
    n_samples: float
    constraints: ca.MX
    trace_index: int
    trace_rows: IntArray
    x0: FloatArray
    lbx: FloatArray
    ubx: FloatArray
    project: Callable[[FloatArray], FloatArray]
    jacobian: Callable[[], ResidualJacobian]


def build(layout: Layout, stage: Stage, theta: FloatArray, settings: LoopSettings, weights: FloatArray | None) -> StageProblem:
    """The NLP of ``stage`` started from the full parameter vector ``theta``."""
    lbx, ubx = bounds(layout)
    head = stage.free_from
    r0_rows = layout.block("p0_chol") - head
    if head:
        # CLF pre-fit: the GMR parameters are constants; only the trace constraint applies.
        fixed = theta[:head]
        free = ca.MX.sym("clf", layout.size - head)
        theta_all = ca.MX.sym("theta", layout.size)
        r_fn = ca.Function("r", [theta_all], [residual(layout, theta_all, stage.x, stage.v, settings, weights,
                                                        stage.counts)])
        resid = r_fn(ca.vertcat(ca.DM(fixed), free))
        constraints = _scale_constraint(layout, free, -head)

        def project_free(x: FloatArray) -> FloatArray:
            return project(layout, np.r_[fixed, x])[head:]

        def jacobian() -> ResidualJacobian:
            return residual_jacobian(layout, stage.x, stage.v, settings, weights, fixed_head=fixed, counts=stage.counts)
    else:
        free = ca.MX.sym("theta", layout.size)
        simplex = ca.sum1(free[layout.slices()["priors"]]) - 1
        constraints = ca.vertcat(simplex, _scale_constraint(layout, free, 0))
        resid = residual(layout, free, stage.x, stage.v, settings, weights, stage.counts)
        if stage.windows is not None:
            resid = ca.vertcat(resid, stage.windows.residual(layout.field_parameters(free), settings, weights))  # type: ignore[assignment]

        def project_free(x: FloatArray) -> FloatArray:
            return project(layout, x)

        def jacobian() -> ResidualJacobian:
            return residual_jacobian(layout, stage.x, stage.v, settings, weights, windows=stage.windows,
                                     counts=stage.counts)

    n_terms = stage.n_samples + (stage.windows.n if stage.windows is not None and not head else 0)
    return StageProblem(stage, free, resid, n_terms, constraints, int(constraints.shape[0]) - 1,
                        r0_rows, theta[head:], lbx[head:], ubx[head:], project_free, jacobian)
