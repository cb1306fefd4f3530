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
from ._nlp import StageProblem
from ._options import FitOptions, FitProgress

__all__ = ["solve"]


class _Residuals:
    """``theta -> r`` (samples' blocks, then windows') and ``theta -> (J_r^T J_r, J_r^T r)`` via
    the stage's per-sample Jacobian, evaluated straight into numpy memory."""

    def __init__(self, problem: StageProblem) -> None:
        theta = problem.theta
        self.n = problem.n_samples
        self.r_fn = ca.Function("clfgmr_lm_residual", [theta], [problem.residual])
        factors = problem.jacobian()
        self.jac_fn, self.chain, self.rows = factors.jacobian, factors.chain, factors.rows
        n_x = int(theta.shape[0])
        d = int(self.jac_fn.size1_out(0))
        self.n_x, self.d = n_x, d
        self._x = np.zeros(n_x)
        self._jac = np.zeros((int(self.jac_fn.size2_out(0)) // n_x, n_x, d))
        self._buffer, self._trigger = self.jac_fn.buffer()
        self._buffer.set_arg(0, memoryview(self._x))  # type: ignore[call-arg, arg-type]
        self._buffer.set_res(0, memoryview(self._jac))  # type: ignore[call-arg, arg-type]

    def residual(self, x: FloatArray) -> FloatArray:
        return np.asarray(self.r_fn(x)).reshape(-1)

    def objective(self, r: FloatArray) -> float:
        return float(r @ r) / (2 * self.n)

    def normal_equations(self, x: FloatArray, r: FloatArray) -> tuple[FloatArray, FloatArray]:
        self._x[:] = x
        self._trigger()
        blocks = r.reshape(-1, self.d)  # vec of (d, n): sample-major, d per sample
        h = np.tensordot(self._jac, self._jac, axes=([0, 2], [0, 2])) / self.n
        g = np.tensordot(self._jac, blocks, axes=([0, 2], [0, 1])) / self.n
        if self.chain is not None:  # J_theta = J_phi G
            gm = np.eye(self.n_x)
            gm[self.rows] = np.asarray(self.chain(x))
            h, g = gm.T @ h @ gm, gm.T @ g
        return h, g


def solve(problem: StageProblem, options: FitOptions, start: float,
          progress: Callable[[FitProgress], None] | None) -> tuple[StageResult, FloatArray]:
    """Solve one stage by projected Levenberg-Marquardt; returns its record and the best
    (projected) iterate, as :func:`clfgmr.fit._ipopt.solve` does."""
    name = problem.stage.name
    t0 = time.perf_counter()
    res = _Residuals(problem)
    lbx, ubx = problem.lbx, problem.ubx
    rows = problem.trace_rows

    def feasible(x: FloatArray) -> FloatArray:
        return problem.project(np.clip(x, lbx, ubx))

    x = feasible(np.asarray(problem.x0, dtype=float))
    r = res.residual(x)
    f = res.objective(r)
    if not math.isfinite(f):
        return StageResult(stage=name, objective=f, status="LM_Invalid_Start", iterations=0,
                           time=time.perf_counter() - t0, history=(f,)), x
    history, best = [f], [f]
    mu, nu = 1e-3, 2.0
    status = "LM_Maximum_Iterations"
    it = 0
    h, g = res.normal_equations(x, r)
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
            normal = np.zeros_like(x)
            normal[rows] = x[rows]
            step -= normal * float(normal @ step) / float(normal @ normal)
        trial = feasible(x + step)
        r_trial = res.residual(trial)
        f_trial = res.objective(r_trial)
        predicted = -float(g @ step) - 0.5 * float(step @ (h @ step))
        if math.isfinite(f_trial) and f_trial < f:
            gain = (f - f_trial) / predicted if predicted > 0 else 1.0
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3)
            nu = 2.0
            x, r, f = trial, r_trial, f_trial
            h, g = res.normal_equations(x, r)
        else:
            mu *= nu
            nu *= 2.0
        history.append(f)
        best.append(f)
        if progress is not None:
            progress(FitProgress(name, it, f, time.perf_counter() - start))
        if mu > 1e12:
            status = "LM_Converged"  # no step lowers J: a (local) stationary point
            break
        if options.stall_tol > 0 and len(best) > 3 * options.stall_iter:
            past = best[-1 - options.stall_iter]
            if past - f <= options.stall_tol * abs(f):
                status = "Stalled"
                break
    return StageResult(stage=name, objective=f, status=status, iterations=it, time=time.perf_counter() - t0,
                       history=tuple(history)), x
