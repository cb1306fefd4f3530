"""THE residual of a stage, ``r = sqrt(w) * (v - f(x))`` per sample, and what is built from it
directly: the rollout windows' residual, the objective Function, the loss weights per component.

Written for ``(d, n)`` matrices of states, so that the same expression gives the objective
``J = |r|^2 / (2 N)`` on all data at once (MX) and the per-sample Jacobian of the Gauss-Newton
Hessian (SX, one sample, mapped: :mod:`._jacobian`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._sym import Sym
from .._typing import FloatArray
from ..field import FieldParameters, LoopSettings, Pull, closed_loop
from ._layout import Layout
from ._options import FitOptions

__all__ = ["Windows", "residuals", "window_residuals", "residual", "objective_function", "axis_weights"]


def _weighted(r: Sym, weights: FloatArray | None) -> Sym:
    return r if weights is None else ca.repmat(ca.DM(np.sqrt(weights)), 1, r.shape[1]) * r


def _counted(r: Sym, counts: FloatArray | None) -> Sym:
    """``sqrt(n_i) r_i`` per column: a sample that stands for ``n_i`` merged ones (see
    :mod:`._core`) weighs as much as they did."""
    return r if counts is None else ca.repmat(ca.DM(np.sqrt(counts).reshape(1, -1)), r.shape[0], 1) * r


def residuals(params: FieldParameters, x: Sym, v: Sym, settings: LoopSettings,
              weights: FloatArray | None, pull: Sym | None = None) -> tuple[Sym, Sym]:
    """THE residual: ``sqrt(w) * (v - f(x))`` of the closed loop and ``sqrt(w) * (v - v_gmr(x))``
    of the GMR alone, each (d, n) for states ``x`` and velocities ``v`` (d, n), internal units
    (``pull``: the corridor pull at ``x`` if known, see :func:`clfgmr.field.closed_loop`)."""
    loop = closed_loop(x, params, settings, pull)
    return _weighted(v - loop.f, weights), _weighted(v - loop.v_gmr, weights)


def window_residuals(params: FieldParameters, za: Sym, zb: Sym, tw: Sym, substeps: int, settings: LoopSettings,
                     weights: FloatArray | None) -> Sym:
    """``sqrt(w) * (z_b - Phi(z_a)) / T`` (d, n): the mean-velocity error of ``substeps`` explicit
    Euler steps of the closed loop over each window of internal length ``T`` (1, n) from ``z_a``
    against the demonstration's ``z_b`` (see :mod:`._windows`)."""
    d = za.shape[0]
    h = ca.repmat(tw / substeps, d, 1)
    z = za
    for _ in range(substeps):
        z = z + h * closed_loop(z, params, settings).f
    return _weighted((zb - z) / ca.repmat(tw, d, 1), weights)


@dataclass(frozen=True)
class Windows:
    """The rollout windows of a stage: anchors ``za``, ends ``zb`` (n, d), lengths ``tw`` (n,),
    internal units; ``weight`` of their residuals against the samples'; Euler ``substeps``."""

    za: FloatArray
    zb: FloatArray
    tw: FloatArray
    weight: float
    substeps: int

    @property
    def n(self) -> int:
        return int(self.za.shape[0])

    def scaled(self, params: FieldParameters, za: Sym, zb: Sym, tw: Sym, settings: LoopSettings,
               weights: FloatArray | None) -> Sym:
        """The weighted window residuals (d, n) for windows ``za``, ``zb``, ``tw`` (symbols or data)."""
        r = window_residuals(params, za, zb, tw, self.substeps, settings, weights)
        return float(np.sqrt(self.weight)) * r

    def residual(self, params: FieldParameters, settings: LoopSettings, weights: FloatArray | None) -> Sym:
        """This stage's windows' residuals, stacked (d n entries)."""
        return ca.vec(self.scaled(params, _columns(self.za), _columns(self.zb), ca.DM(self.tw.reshape(1, -1)),
                                  settings, weights))


def _columns(a: FloatArray) -> ca.DM:
    """(n, d) samples as a (d, n) DM, one column per sample."""
    return ca.DM(np.ascontiguousarray(a.T))


def _pull_at(settings: LoopSettings, x: FloatArray) -> ca.DM | None:
    """The corridor pull at the samples x (n, d) as a (d, n) DM (None without one): it does not
    depend on the parameters, so it is evaluated once per stage, not in every residual."""
    if settings.pull is None:
        return None
    out: ca.DM = _pull_function(settings.pull, x.shape[1])(_columns(x))
    return out


@functools.lru_cache(maxsize=4)
def _pull_function(pull: Pull, n_dims: int) -> ca.Function:
    """The pull of one state as an SX Function, mapped over columns on call (the same numbers
    as the term on a DM of all samples, at a fraction of the cost: 7 evaluations on the bundled
    log took 2.7 s as DM operations)."""
    xs = ca.SX.sym("x", n_dims)
    return ca.Function("clfgmr_pull", [xs], [pull.term(xs)])


def residual(layout: Layout, theta: Sym, x: FloatArray, v: FloatArray, settings: LoopSettings,
             weights: FloatArray | None, counts: FloatArray | None = None) -> Sym:
    """The closed-loop residual on data x, v (n, d), stacked ``vec`` (d N entries); ``counts``
    (n,): how many samples each one stands for (None: one each)."""
    r, _ = residuals(layout.field_parameters(theta), _columns(x), _columns(v), settings, weights, _pull_at(settings, x))
    return ca.vec(_counted(r, counts))


def objective_function(layout: Layout, x: FloatArray, v: FloatArray, settings: LoopSettings,
                       weights: FloatArray | None = None) -> ca.Function:
    """CasADi Function ``theta -> (J_closed_loop, J_gmr_alone)`` on data x, v (n, d), internal units."""
    theta = ca.MX.sym("theta", layout.size)
    r_cl, r_gmr = residuals(layout.field_parameters(theta), _columns(x), _columns(v), settings, weights,
                            _pull_at(settings, x))
    n = x.shape[0]
    return ca.Function("clfgmr_objective", [theta], [ca.sumsqr(r_cl) / (2 * n), ca.sumsqr(r_gmr) / (2 * n)],
                       ["theta"], ["J", "J_gmr"])


def axis_weights(options: FitOptions, vs: FloatArray) -> FloatArray | None:
    """The loss weights per state component, normalised to mean 1 (None = uniform)."""
    d = vs.shape[1]
    if options.axis_weights == "uniform":
        return None
    if options.axis_weights == "balanced":
        w = 1.0 / np.maximum(np.mean(vs**2, axis=0), 1e-12)
    else:
        w = np.asarray(options.axis_weights, dtype=float)
        if w.size != d:
            raise ValueError(f"axis_weights has {w.size} entries for {d}-dimensional states")
    out: FloatArray = w / w.mean()
    return out
