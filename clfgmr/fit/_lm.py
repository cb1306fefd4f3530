"""A projected Levenberg-Marquardt loop for one joint stage (``FitOptions.solver="lm"``).

The same least-squares problem as :mod:`._ipopt` (``J = |r|^2 / (2 N)``, the Gauss-Newton matrix
``H = J_r^T J_r / N``), solved without an interior point: each iteration solves
``(H + mu D) delta = -g`` with ``D = diag(H) + 1e-6 mean(diag H)`` and ``g = J_r^T r / N`` over
the parameters that are not held at a bound by the gradient, takes the step in the tangent
space of the scale constraint ``|R_0|_F^2 = d`` (the component along ``R_0`` removed), then
clips to the bounds and projects onto the equalities (:func:`clfgmr.fit._nlp.project`). A step
is kept when J decreases; ``mu`` follows Nielsen's rule (shrinks by up to 3x on a good step,
doubles its growth on each rejected one); ``mu > 1e12`` (no step lowers J) ends the stage as
converged. The stall rule is the Ipopt driver's:
stop when the lowest J improved by less than ``stall_tol`` (relative) over the last
``stall_iter`` iterations, after a burn-in of ``3 * stall_iter``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import casadi as ca
import numpy as np

from .._typing import FloatArray
from ..model import StageResult
from ._nlp import NormalEquations, StageProblem
from ._options import FitOptions, FitProgress

__all__ = ["solve"]


def solve(problem: StageProblem, options: FitOptions, start: float,
          progress: Callable[[FitProgress], None] | None) -> tuple[StageResult, FloatArray]:
    """Solve one stage by projected Levenberg-Marquardt; returns its record and the best
    (projected) iterate, as :func:`clfgmr.fit._ipopt.solve` does."""
    name = problem.stage.name
    t0 = time.perf_counter()
    r_fn = ca.Function("clfgmr_lm_residual", [problem.theta], [problem.residual])
    normal = NormalEquations(problem.jacobian(), int(problem.theta.shape[0]), problem.n_samples)

    def residual(x: FloatArray) -> tuple[FloatArray, float]:
        r = np.asarray(r_fn(x)).reshape(-1)
        return r, float(r @ r) / (2 * problem.n_samples)

    lbx, ubx = problem.lbx, problem.ubx
    rows = problem.trace_rows

    def feasible(x: FloatArray) -> FloatArray:
        return problem.project(np.clip(x, lbx, ubx))

    x = feasible(np.asarray(problem.x0, dtype=float))
    r, f = residual(x)
    if not math.isfinite(f):
        return StageResult(stage=name, objective=f, status="LM_Invalid_Start", iterations=0,
                           time=time.perf_counter() - t0, history=(f,)), x
    history = [f]
    mu, nu = 1e-3, 2.0
    status = "LM_Maximum_Iterations"
    it = 0
    h, g = normal.with_gradient(x, r)
    while it < problem.stage.max_iter:
        it += 1
        diag = np.diag(h).copy()
        damp = diag + 1e-6 * max(float(diag.mean()), 1e-300)
        # variables at a bound that the gradient pushes outward stay there (a projected step)
        at_bound = ((x <= lbx + 1e-12) & (g > 0)) | ((x >= ubx - 1e-12) & (g < 0))
        free = ~at_bound
        step = np.zeros_like(x)
        try:
            hf = h[np.ix_(free, free)] + mu * np.diag(damp[free])
            step[free] = np.linalg.solve(hf, -g[free])
        except np.linalg.LinAlgError:
            mu *= nu
            nu *= 2.0
            continue
        if rows.size:  # the tangent space of |R_0|^2 = d
            axis = np.zeros_like(x)
            axis[rows] = x[rows]
            step -= axis * float(axis @ step) / float(axis @ axis)
        trial = feasible(x + step)
        r_trial, f_trial = residual(trial)
        predicted = -float(g @ step) - 0.5 * float(step @ (h @ step))
        if math.isfinite(f_trial) and f_trial < f:
            gain = (f - f_trial) / predicted if predicted > 0 else 1.0
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3)
            nu = 2.0
            x, r, f = trial, r_trial, f_trial
            h, g = normal.with_gradient(x, r)
        else:
            mu *= nu
            nu *= 2.0
        history.append(f)  # the lowest J so far: only decreasing steps are kept
        if progress is not None:
            progress(FitProgress(name, it, f, time.perf_counter() - start))
        if mu > 1e12:
            status = "LM_Converged"  # no step lowers J: a (local) stationary point
            break
        if options.stall_tol > 0 and len(history) > 3 * options.stall_iter:
            past = history[-1 - options.stall_iter]
            if past - f <= options.stall_tol * abs(f):
                status = "Stalled"
                break
    return StageResult(stage=name, objective=f, status=status, iterations=it, time=time.perf_counter() - t0,
                       history=tuple(history)), x
