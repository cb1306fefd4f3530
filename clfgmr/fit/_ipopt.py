"""The Ipopt driver of one stage: the Gauss-Newton Hessian, the stall monitor, the solve.

The max() terms make ``J`` non-smooth, so Ipopt's own tolerance is rarely met; a stage also
stops when the lowest ``J`` improved by less than ``stall_tol`` (relative) over the last
``stall_iter`` iterations (checked after a burn-in of ``3 * stall_iter`` iterations). Iterates
are compared at their projection onto the equality constraints, so the best one is the one
returned.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from .._typing import FloatArray, IntArray
from ..model import StageResult
from ._jacobian import NormalEquations, ResidualJacobian
from ._nlp import StageProblem, proximal_scale
from ._options import FitOptions
from ._progress import FitProgress

__all__ = ["solve", "SUCCESS", "LIMIT", "MESSAGES", "MU_MAX"]

logger = logging.getLogger("clfgmr.fit")

#: Cap of Ipopt's adaptive barrier parameter (see :func:`solve`).
MU_MAX = 1e-3

SUCCESS = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level", "Stalled", "LM_Converged"})
LIMIT = frozenset({"Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded",
                   "LM_Maximum_Iterations"})
MESSAGES = {
    "Solve_Succeeded": "Ipopt converged to its tolerance",
    "Solved_To_Acceptable_Level": "Ipopt converged to its acceptable tolerance",
    "Stalled": "J stopped improving (stall rule)",
    "LM_Converged": "the Levenberg-Marquardt loop found no step that lowers J",
    "LM_Maximum_Iterations": "the Levenberg-Marquardt loop reached its iteration limit",
    "LM_Invalid_Start": "J is not finite at the start of the Levenberg-Marquardt loop",
    "Maximum_Iterations_Exceeded": "iteration limit reached",
    "Maximum_WallTime_Exceeded": "wall-time limit reached",
    "Maximum_CpuTime_Exceeded": "CPU-time limit reached",
    "Restoration_Failed": "Ipopt's restoration phase failed",
    "Invalid_Number_Detected": "NaN or inf met in the objective or its derivatives",
    "Infeasible_Problem_Detected": "the constraints look infeasible",
    "User_Requested_Stop": "stopped by a callback",
}


class _GaussNewtonHessian(ca.Callback):
    """Ipopt ``hess_lag`` for ``J = |r|^2 / (2 N)``: ``sigma (J_r^T J_r / N + damping D)``.

    ``J_r`` comes from :func:`clfgmr.fit._jacobian.residual_jacobian` (evaluated straight into numpy memory); the
    product is one BLAS call. With the rest parametrisation ``J_r = J_phi G`` and the matrix is
    ``G^T (J_phi^T J_phi) G`` (the second derivatives of ``phi(theta)`` are left out, as
    Gauss-Newton leaves out those of the residual). The
    Gauss-Newton matrix is singular along redundant directions of the parametrisation (the
    mixture's gating has a few), so a Levenberg-Marquardt term ``D = diag(J_r^T J_r / N) +
    1e-6 mean(diag)`` is added. Constraint curvature: the simplex is linear; the scale constraint
    ``|R_0|_F^2 = d`` (row ``trace_index`` of the constraints) adds ``2 lam I`` on the entries of
    ``R_0`` (``trace_rows``).
    """

    def __init__(
        self, factors: ResidualJacobian, n_x: int, n_g: int, n_samples: float, damping: float, trace_rows: IntArray,
        trace_index: int,
    ) -> None:
        ca.Callback.__init__(self)
        self.normal = NormalEquations(factors, n_x, n_samples)
        self.n_x, self.n_g, self.damping = n_x, n_g, damping
        self.trace_rows = trace_rows  # entries of R_0: the constraint |R_0|_F^2 = d has Hessian 2 I there
        self.trace_index = trace_index
        self.proximal: FloatArray | None = None  # weight * D of a proximal term: its exact Hessian, on the diagonal
        self.construct("clfgmr_gauss_newton", {})

    def get_n_in(self) -> int:
        return 4

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ("x", "p", "lam_f", "lam_g")[i]

    def get_name_out(self, i: int) -> str:
        return "hess"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return (ca.Sparsity.dense(self.n_x), ca.Sparsity(0, 1), ca.Sparsity.scalar(), ca.Sparsity.dense(self.n_g))[i]

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.upper(self.n_x)

    def eval(self, arg: Sequence[ca.DM]) -> list[ca.DM]:
        h = self.normal.matrix(np.asarray(arg[0]).reshape(-1))
        diag = np.diag(h).copy()
        h[np.diag_indices_from(h)] += self.damping * (diag + 1e-6 * max(float(diag.mean()), 1e-300))
        if self.proximal is not None:
            h[np.diag_indices_from(h)] += self.proximal
        h *= float(arg[2])
        lam_trace = float(np.asarray(arg[3]).reshape(-1)[self.trace_index])
        h[self.trace_rows, self.trace_rows] += 2.0 * lam_trace
        return [ca.triu(ca.DM(h))]


class _Monitor(ca.Callback):
    """Ipopt iteration callback: records J, keeps the best iterate, applies the stall rule.

    Iterates are compared by ``score(x)``: J at the iterate *projected* onto the equality
    constraints (:func:`clfgmr.fit._nlp.project`), i.e. at the point the fit would actually return. Ipopt's
    iterates are infeasible by up to ~0.1 and their raw J can be far below what is left after
    projection (measured on LASA Sshape: best raw J 0.0179, 0.0348 once projected).
    """

    def __init__(
        self,
        n_x: int,
        n_g: int,
        stage: str,
        start: float,
        stall_tol: float,
        stall_iter: int,
        progress: Callable[[FitProgress], None] | None,
        score: Callable[[FloatArray], tuple[float, FloatArray]],
        burn_in: int,
    ) -> None:
        ca.Callback.__init__(self)
        self.score, self.burn_in = score, burn_in
        self.n_x, self.n_g = n_x, n_g
        self.stage, self.start = stage, start
        self.stall_tol, self.stall_iter = stall_tol, stall_iter
        self.progress = progress
        self.history: list[float] = []
        self.best_history: list[float] = []
        self.best_f = math.inf  # lowest projected J (the iterate returned; drives the stall rule)
        self.best_x: FloatArray | None = None
        self.stalled = False
        self.error: BaseException | None = None
        self.construct(f"clfgmr_monitor_{stage}", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.n_x)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.n_g)
        return ca.Sparsity(0, 0)

    def eval(self, arg: Sequence[ca.DM]) -> list[int]:
        try:
            names = ca.nlpsol_out()
            f = float(arg[names.index("f")])
            x = np.array(arg[names.index("x")]).reshape(-1)
            g = np.array(arg[names.index("g")]).reshape(-1)
            del g  # every constraint has an exact projection (StageProblem.project), applied after the stage
            self.history.append(f)
            if math.isfinite(f) and np.all(np.isfinite(x)):
                f_proj, x_proj = self.score(x)
                if math.isfinite(f_proj) and f_proj < self.best_f:
                    self.best_f, self.best_x = f_proj, x_proj
            it = len(self.history) - 1
            if self.progress is not None:
                self.progress(FitProgress(self.stage, it, f, time.perf_counter() - self.start))
            if logger.isEnabledFor(logging.DEBUG) or it % 25 == 0:
                logger.info("%s iter %4d  J=%.6g  %.2fs", self.stage, it, f, time.perf_counter() - self.start)
            self.best_history.append(self.best_f)
            if self.stall_tol > 0 and len(self.best_history) > self.burn_in and math.isfinite(self.best_f):
                past = self.best_history[-1 - self.stall_iter]
                if past - self.best_f <= self.stall_tol * abs(self.best_f):
                    self.stalled = True
                    return [1]
        except Exception as err:  # noqa: BLE001 - re-raised after the solver returns
            self.error = err
            return [1]
        return [0]


def solve(problem: StageProblem, options: FitOptions, start: float,
          progress: Callable[[FitProgress], None] | None) -> tuple[StageResult, FloatArray]:
    """Solve one stage with Ipopt; returns its record and the best (projected) iterate.

    ``start`` is the ``time.perf_counter()`` of the fit (progress reports count from it).
    """
    name = problem.stage.name
    theta, g = problem.theta, problem.constraints
    n_g = int(g.shape[0])
    objective = ca.sumsqr(problem.residual) / (2 * problem.n_samples)
    hessian = None  # the Callback must stay referenced until the solve returns
    if options.hessian in ("gauss-newton", "secant"):  # "secant" is the LM loop's; its CLF pre-fit is Ipopt's, Gauss-Newton
        hessian = _GaussNewtonHessian(problem.jacobian(), theta.shape[0], n_g, problem.n_samples, options.gn_damping,
                                      problem.trace_rows, problem.trace_index)
    if problem.stage.proximal is not None:
        normal = hessian.normal if hessian is not None else NormalEquations(problem.jacobian(), theta.shape[0],
                                                                            problem.n_samples)
        scale = proximal_scale(problem, normal)
        assert scale is not None
        objective = objective + 0.5 * ca.sumsqr(ca.DM(np.sqrt(scale)) * (theta - ca.DM(problem.stage.proximal.anchor)))
        if hessian is not None:
            hessian.proximal = scale
    j_fn = ca.Function(f"clfgmr_objective_{name}", [theta], [objective])

    def score(x: FloatArray) -> tuple[float, FloatArray]:
        xp = problem.project(x)
        return float(j_fn(xp)), xp

    monitor = _Monitor(theta.shape[0], n_g, name, start, options.stall_tol, options.stall_iter, progress, score,
                       3 * options.stall_iter)
    opts: dict[str, Any] = {
        "print_time": False,
        "iteration_callback": monitor,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": problem.stage.max_iter,
        "ipopt.tol": options.tol,
    }
    if hessian is not None:
        opts["hess_lag"] = hessian
        opts["ipopt.mu_strategy"] = "adaptive"
        # J is O(1e-2) at a warm start; Ipopt's adaptive barrier starts near mu = 1, where the
        # barrier terms of the hundreds of bounded parameters outweigh J and the first steps
        # (||d|| ~ 30-3000) wreck the warm start. Capping mu keeps them in proportion
        # (5 LASA shapes: sum of final J 0.124 -> 0.109; see docs/benchmarks.md).
        opts["ipopt.mu_max"] = MU_MAX
    else:
        opts["ipopt.hessian_approximation"] = options.hessian
    for key, value in options.ipopt_options.items():
        opts[f"ipopt.{key}"] = value
    solver = ca.nlpsol(f"clfgmr_{name}", "ipopt", {"x": theta, "f": objective, "g": g}, opts)
    t0 = time.perf_counter()
    sol = solver(x0=problem.x0, lbx=problem.lbx, ubx=problem.ubx, lbg=0, ubg=0)
    stats = solver.stats()
    if monitor.error is not None:
        raise monitor.error
    x_final = np.array(sol["x"]).reshape(-1)
    f_final = math.nan
    if np.all(np.isfinite(x_final)):
        f_final, x_final = score(x_final)
    final_ok = math.isfinite(f_final)
    best_x, best_f = monitor.best_x, monitor.best_f
    if best_x is not None and (not final_ok or best_f < f_final):
        x_final, f_final = best_x, best_f
    status = str(stats.get("return_status", "unknown"))
    if monitor.stalled:
        status = "Stalled"
    record = StageResult(
        stage=name,
        objective=f_final,
        status=status,
        iterations=int(stats.get("iter_count", len(monitor.history))),
        time=time.perf_counter() - t0,
        history=tuple(monitor.history),
    )
    return record, x_final
