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

``hessian="secant"`` adds to ``H`` the structured secant ``S`` of the part Gauss-Newton leaves
out, ``sum_i r_i grad^2 r_i / N`` (Dennis, Gay & Welsch 1981, the update of NL2SOL; see
:func:`secant_update`): J is not a small-residual problem (LASA DoubleBendedLine, K = 8, at the
start of the joint stages: that term is 1-5 times the Gauss-Newton matrix block by block and the
exact Hessian has negative eigenvalues), so along the steps the true curvature was up to 450
times ``s^T H s`` (27 at the start of the full-data stage), ``mu`` settled where its damping stood in for the missing curvature (gain ratio
~0.5 at every step) and the loop crept. ``H + S`` may be indefinite: a trial whose damped
matrix has no Cholesky factor counts as a rejected step (``mu`` grows).

``lm_acceleration="geodesic"`` adds Transtrum and Sethna's geodesic acceleration (2012,
"Improvements to the Levenberg-Marquardt algorithm for nonlinear least-squares minimization"):
with the velocity ``delta_1`` above, the second directional derivative of the residuals along
it, ``r'' ~ (r(x + t delta_1) - 2 r(x) + r(x - t delta_1)) / t^2`` (``t`` = 0.1, two residual
evaluations; a stage whose Jacobian comes in several pieces evaluates them once more for
``J_r^T r''``), gives the acceleration ``delta_2 = -(H + mu D)^{-1} J_r^T r'' / (2 N)`` (the same
factor, the same free set and tangent space) and the trial step ``delta_1 + delta_2``: the second-order
path along a curved valley, where ``delta_1`` alone leaves it. A trial with
``2 |delta_2|_D / |delta_1|_D > 0.75`` (the path's curvature too large for the model to be trusted)
counts as rejected; the gain ratio uses ``delta_1``'s predicted decrease.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import casadi as ca
import numpy as np
from scipy.linalg import cho_solve

from .._typing import BoolArray, FloatArray
from ..model import StageResult
from ._jacobian import NormalEquations
from ._nlp import StageProblem, proximal_scale
from ._options import FitOptions
from ._progress import FitProgress

__all__ = ["solve", "secant_update", "GEODESIC_RATIO", "GEODESIC_STEP"]

#: Geodesic acceleration: the largest ``2 |delta_2|_D / |delta_1|_D`` of a kept step (Transtrum
#: and Sethna's alpha) and the finite-difference step ``t`` along ``delta_1``.
GEODESIC_RATIO = 0.75
GEODESIC_STEP = 0.1


def _cho_solve(factor: FloatArray, b: FloatArray) -> FloatArray:
    """``A^{-1} b`` from the lower Cholesky factor of ``A``."""
    return np.asarray(cho_solve((factor, True), b))


def _acceleration(residual: Callable[[FloatArray], tuple[FloatArray, float]], normal: NormalEquations,
                  x: FloatArray, r: FloatArray, velocity: FloatArray, free: BoolArray, factor: FloatArray,
                  axis: FloatArray | None) -> FloatArray | None:
    """Transtrum and Sethna's geodesic acceleration ``delta_2`` for the velocity ``delta_1``
    (module docstring); None where the residuals along ``delta_1`` are not finite."""
    t = GEODESIC_STEP
    r_plus, f_plus = residual(x + t * velocity)
    r_minus, f_minus = residual(x - t * velocity)
    if not (math.isfinite(f_plus) and math.isfinite(f_minus)):
        return None
    curvature = (r_plus - 2.0 * r + r_minus) / (t * t)
    rhs = normal.gradient_at_last(curvature)  # J_r^T r'' / N
    accel = np.zeros_like(x)
    accel[free] = -0.5 * _cho_solve(factor, rhs[free])
    if axis is not None:
        accel -= axis * float(axis @ accel) / float(axis @ axis)
    return accel


def secant_update(s_mat: FloatArray, step: FloatArray, y: FloatArray, y_sharp: FloatArray) -> FloatArray:
    """The Dennis-Gay-Welsch update of ``S ~ sum_i r_i grad^2 r_i / N`` after an accepted step.

    ``step = x+ - x``, ``y = g+ - g`` (the change of the gradient of J) and ``y_sharp = g+ -
    J_k^T r+ / N`` (the change of the Jacobian times the new residual, what ``S`` should map
    ``step`` to). ``S`` is first sized by ``tau = min(1, |step^T y_sharp| / |step^T S step|)``
    (NL2SOL's rule: it shrinks an ``S`` grown larger than the secant says), then gets the
    symmetric rank-two correction with ``S+ step = y_sharp`` that is nearest in the norm weighted
    by ``y``. Returned unchanged when ``step^T y <= 0`` (no positive curvature along the step to
    weight the norm by).
    """
    ys = float(y @ step)
    if not ys > 1e-12 * float(np.linalg.norm(y) * np.linalg.norm(step)):
        return s_mat
    sss = float(step @ (s_mat @ step))
    tau = min(1.0, abs(float(step @ y_sharp)) / abs(sss)) if sss != 0 else 1.0
    scaled = tau * s_mat
    w = y_sharp - scaled @ step
    return np.asarray(scaled + (np.outer(w, y) + np.outer(y, w)) / ys - float(w @ step) * np.outer(y, y) / ys**2)


def solve(problem: StageProblem, options: FitOptions, start: float,
          progress: Callable[[FitProgress], None] | None) -> tuple[StageResult, FloatArray]:
    """Solve one stage by projected Levenberg-Marquardt; returns its record and the best
    (projected) iterate, as :func:`clfgmr.fit._ipopt.solve` does."""
    name = problem.stage.name
    t0 = time.perf_counter()
    r_fn = ca.Function("clfgmr_lm_residual", [problem.theta], [problem.residual])
    normal = NormalEquations(problem.jacobian(), int(problem.theta.shape[0]), problem.n_samples)

    scale = proximal_scale(problem, normal)  # None, or weight * D of the proximal term
    anchor = problem.stage.proximal.anchor if problem.stage.proximal is not None else problem.x0

    def residual(x: FloatArray) -> tuple[FloatArray, float]:
        r = np.asarray(r_fn(x)).reshape(-1)
        f = float(r @ r) / (2 * problem.n_samples)
        if scale is not None:
            f += 0.5 * float((x - anchor) @ (scale * (x - anchor)))
        return r, f

    def proximal_gradient(x: FloatArray) -> FloatArray | float:
        return 0.0 if scale is None else scale * (x - anchor)

    def normal_equations(x: FloatArray, r: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The Gauss-Newton matrix and the gradient of the stage's objective (the proximal
        term's are exact: it is quadratic)."""
        h, g = normal.with_gradient(x, r)
        if scale is not None:
            h[np.diag_indices_from(h)] += scale
            g = g + proximal_gradient(x)
        return h, g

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
    secant = options.hessian == "secant"
    s_mat = np.zeros((x.size, x.size))
    mu, nu = 1e-3, 2.0
    geodesic = options.lm_acceleration == "geodesic"
    status = "LM_Maximum_Iterations"
    it = 0
    h, g = normal_equations(x, r)
    while it < problem.stage.max_iter:
        it += 1
        diag = np.diag(h).copy()
        damp = diag + 1e-6 * max(float(diag.mean()), 1e-300)
        # variables at a bound that the gradient pushes outward stay there (a projected step)
        at_bound = ((x <= lbx + 1e-12) & (g > 0)) | ((x >= ubx - 1e-12) & (g < 0))
        free = ~at_bound
        step = np.zeros_like(x)
        model = h + s_mat if secant else h
        try:
            hf = model[np.ix_(free, free)] + mu * np.diag(damp[free])
            if secant or geodesic:
                factor = np.asarray(np.linalg.cholesky(hf), dtype=float)  # H + S may be indefinite: no descent model at this mu
            if geodesic:
                step[free] = _cho_solve(factor, -g[free])  # the factor serves the acceleration too
            else:
                step[free] = np.linalg.solve(hf, -g[free])
        except np.linalg.LinAlgError:
            mu *= nu
            nu *= 2.0
            continue
        axis = np.zeros_like(x)
        if rows.size:  # the tangent space of |R_0|^2 = d
            axis[rows] = x[rows]
            step -= axis * float(axis @ step) / float(axis @ axis)
        predicted = -float(g @ step) - 0.5 * float(step @ (model @ step))
        accepted_path = True
        if geodesic:
            accel = _acceleration(residual, normal, x, r, step, free, factor, axis if rows.size else None)
            if accel is None:
                accepted_path = False
            else:
                ratio = 2.0 * math.sqrt(float(accel @ (damp * accel)) / max(float(step @ (damp * step)), 1e-300))
                accepted_path = ratio <= GEODESIC_RATIO
                step = step + accel
        if accepted_path:
            trial = feasible(x + step)
            r_trial, f_trial = residual(trial)
        else:
            f_trial = math.inf
        if accepted_path and math.isfinite(f_trial) and f_trial < f:
            gain = (f - f_trial) / predicted if predicted > 0 else 1.0
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3)
            nu = 2.0
            old_jacobian_times_new = normal.gradient_at_last(r_trial) + proximal_gradient(trial) if secant else None
            moved, g_old = trial - x, g
            x, r, f = trial, r_trial, f_trial
            h, g = normal_equations(x, r)
            if old_jacobian_times_new is not None:
                s_mat = secant_update(s_mat, moved, g - g_old, g - old_jacobian_times_new)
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
