"""The fit: one NLP built symbolically in CasADi and solved by Ipopt (paper Algorithm 1).

Minimise ``J = 1/(2 N M) sum |v - f(x)|^2`` over every sample, with the closed-loop field
``f = v_hat + u`` (GMR plus Sontag's correction), jointly over the GMR parameters (priors on the
simplex, means, precisions, regression gains) and the Lyapunov function (``P_0``, ``P_l``,
``mu_l``).  See :mod:`clfgmr.params` for the decision vector and its SPD parametrisation.

Procedure
---------
1. Scale the data (:class:`clfgmr.demos.Scaling`).
2. Warm start: scikit-learn GMM on ``[x, v]``, then least-squares experts ``(A_k, c_k)`` for its
   gating (``refit_experts``); ``P_l = I``, ``mu_l = 0`` (the paper's start).
3. CLF pre-fit (``clf_prefit=True``, default): Ipopt over the Lyapunov parameters alone with the
   GMR fixed, so that the correction starts where it is needed instead of fighting the demos.
4. Joint fit: Ipopt over every parameter, first on a subsample (``subsample``), then on all
   data. Constraints: priors on the simplex, ``trace(P_0) = d`` (fixes the scale of V, see
   :func:`_scale_constraint`), optionally ``v_gmr(0) = 0`` (``rest_at_target``); after each
   stage the chosen iterate is projected onto them exactly (:func:`_project`).
   The max() terms make ``J`` non-smooth, so Ipopt's own tolerance is rarely met; the fit also
   stops when the lowest ``J`` improved by less than ``stall_tol`` (relative) over the last
   ``stall_iter`` iterations (checked after a burn-in of ``3 * stall_iter`` iterations). Iterates
   are compared at their projection onto the equality constraints, so the best one is the one
   returned.

The whole objective is one CasADi MX graph whose operations act on ``(d, N)`` matrices of all
samples at once; no Python loop over samples grows the graph.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .clf import energy_gradient, sontag_control
from .demos import Demonstrations, Scaling
from .gmr import GMMParameters, RegressionGMM, fit_gmm, gmr_field, responsibilities
from .params import Layout

__all__ = ["FitOptions", "FitProgress", "FitResult", "FitError", "fit", "objective_function"]

FloatArray = NDArray[np.float64]
logger = logging.getLogger("clfgmr.fit")

HessianMode = Literal["gauss-newton", "exact", "limited-memory"]

#: Ipopt options that the fit sets itself (passing them through ``ipopt_options`` is refused).
_RESERVED_IPOPT = frozenset({"max_iter", "tol", "hessian_approximation", "print_level", "sb"})
_MIN_DIAG = 1e-3
_AUTO_SUBSAMPLE = 300
_MU_MAX = 1e-3
#: Bound on the entries of the Cholesky factors R_l of P_l (internal units, where the data span
#: [-1, 1]): without it the fit can make the asymmetric terms arbitrarily steep off the data,
#: which leaves stability intact but makes the closed loop stiff (RK4 and on-board integrators
#: then need tiny steps).
_MAX_ASYM_CHOL = 3.0


class FitError(RuntimeError):
    """The solver failed. ``status`` is Ipopt's return status, ``result`` the partial record."""

    def __init__(self, message: str, status: str, result: FitResult | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.result = result


class FitWarning(UserWarning):
    """The fit stopped early (iteration limit) but improved the objective."""


@dataclass(frozen=True)
class FitOptions:
    """Hyperparameters of :func:`fit` (validated on construction).

    Parameters
    ----------
    n_gaussians : int
        K, the number of Gaussians (paper: 5 in 2-D, 12 in 3-D).
    n_asym : int
        L, the number of asymmetric quadratic terms in V (0 gives a pure quadratic).
    rho0 : float
        Sontag's gain rho_0 in (0, 1): larger forces convergence harder at the cost of fidelity.
    max_iter : int
        Ipopt iteration limit of each joint stage (the CLF pre-fit has its own limit of 200).
    tol : float
        Ipopt's convergence tolerance.
    stall_tol, stall_iter : float, int
        Stop a stage when the lowest J improved by less than ``stall_tol`` (relative) over the
        last ``stall_iter`` iterations; checked only after ``3 * stall_iter`` iterations of each
        stage, since the first interior-point iterations seldom lower J (a burn-in of only
        ``stall_iter`` in the full-data stage made the 3-D benchmark stop at J 0.059 instead of
        0.027). J is measured at the iterate projected onto the equality constraints.
        ``stall_tol=0`` disables the rule.
    hessian : {"gauss-newton", "exact", "limited-memory"}
        Ipopt's Hessian: Gauss-Newton ``J_r^T J_r / N`` with Levenberg-Marquardt damping
        (default; see docs/benchmarks.md for why), CasADi's exact Hessian of J, or L-BFGS.
    gn_damping : float
        Relative Levenberg-Marquardt damping of the Gauss-Newton Hessian (> 0).
    clf_prefit : bool
        Fit the Lyapunov function first with the GMR fixed (recommended).
    refit_experts : bool
        Replace the GMM's conditional-mean gains by least-squares gains for the same gating
        before the fit (closed form; lowers the warm-start J of GMR alone).
    rest_at_target : bool
        Constrain the GMR field to vanish at the target, ``v_gmr(0) = 0`` (d equalities). The
        demonstrations end at rest there; without it GMR usually keeps a residual velocity at
        the target that Sontag's term must cancel, which makes the closed loop discontinuous at
        the target and the final approach slow (``dV/dt ~ -rho_0 |grad V|^2``) and chattering
        in discrete time. With it the closed loop is continuous at the target.
    subsample : int or None
        Solve first on every ``subsample``-th sample of each demo, then refine on all data
        (1 = off). ``None`` (default) picks the step that leaves about 300 samples: consecutive
        samples of a demonstration are nearly identical, so the bulk of the iterations runs 10x
        cheaper and the full-data stage only polishes (see docs/benchmarks.md).
    axis_weights : "uniform", "balanced" or sequence of float
        Weights ``w_i`` of the state components in ``J = 1/(2N) sum_i w_i sum (v_i - f_i)^2``
        (internal units). ``"uniform"`` (default) is the paper's J. ``"balanced"`` sets
        ``w_i = 1 / mean(v_i^2)`` (normalised to mean 1), so that every component counts the
        same: use it when one component's velocity is much larger or noisier than the others in
        internal units (a vessel's yaw rate next to its slow position change). Loss weights do
        not touch the field's structure: the convergence guarantee is unaffected.
    random_state : int or None
        Seed of the GMM warm start.
    ipopt_options : mapping
        Extra Ipopt options (names without the ``ipopt.`` prefix). Unknown names are rejected.
    """

    n_gaussians: int = 5
    n_asym: int = 1
    rho0: float = 0.1
    max_iter: int = 1000
    tol: float = 1e-8
    stall_tol: float = 1e-3
    stall_iter: int = 20
    hessian: HessianMode = "gauss-newton"
    gn_damping: float = 1e-2
    clf_prefit: bool = True
    refit_experts: bool = True
    rest_at_target: bool = False
    subsample: int | None = None
    axis_weights: str | tuple[float, ...] = "uniform"
    random_state: int | None = 0
    ipopt_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.axis_weights, str):
            if self.axis_weights not in ("uniform", "balanced"):
                raise ValueError(f"axis_weights must be 'uniform', 'balanced' or a sequence of weights, got {self.axis_weights!r}")
        else:
            try:
                weights = tuple(float(w) for w in self.axis_weights)
            except (TypeError, ValueError) as err:
                raise ValueError(f"axis_weights must be 'uniform', 'balanced' or numbers, got {self.axis_weights!r}") from err
            if not weights or not all(math.isfinite(w) and w > 0 for w in weights):
                raise ValueError(f"axis weights must be finite and > 0, got {self.axis_weights!r}")
            object.__setattr__(self, "axis_weights", weights)
        _check_int("n_gaussians", self.n_gaussians, 1)
        _check_int("n_asym", self.n_asym, 0)
        _check_int("max_iter", self.max_iter, 1)
        _check_int("stall_iter", self.stall_iter, 1)
        if self.subsample is not None:
            _check_int("subsample", self.subsample, 1)
        if not _is_real(self.rho0) or not 0 < self.rho0 < 1:
            raise ValueError(f"rho0 must be a number in (0, 1), got {self.rho0!r}")
        if not _is_real(self.tol) or not self.tol > 0:
            raise ValueError(f"tol must be > 0, got {self.tol!r}")
        if not _is_real(self.stall_tol) or not self.stall_tol >= 0:
            raise ValueError(f"stall_tol must be >= 0, got {self.stall_tol!r}")
        if self.hessian not in ("gauss-newton", "exact", "limited-memory"):
            raise ValueError(f"hessian must be 'gauss-newton', 'exact' or 'limited-memory', got {self.hessian!r}")
        if not _is_real(self.gn_damping) or not self.gn_damping > 0:
            raise ValueError(f"gn_damping must be > 0, got {self.gn_damping!r}")
        for flag in ("clf_prefit", "refit_experts", "rest_at_target"):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{flag} must be a bool, got {getattr(self, flag)!r}")
        if self.random_state is not None and not isinstance(self.random_state, (int, np.integer)):
            raise ValueError(f"random_state must be an int or None, got {self.random_state!r}")
        if not isinstance(self.ipopt_options, Mapping):
            raise ValueError(f"ipopt_options must be a mapping, got {type(self.ipopt_options).__name__}")
        for key in self.ipopt_options:
            if not isinstance(key, str):
                raise ValueError(f"Ipopt option names must be strings, got {key!r}")
            if key in _RESERVED_IPOPT:
                raise ValueError(f"Ipopt option {key!r} is set by FitOptions; use the matching field instead")
        _check_ipopt_options(self.ipopt_options)
        object.__setattr__(self, "ipopt_options", MappingProxyType(dict(self.ipopt_options)))


@dataclass(frozen=True)
class FitProgress:
    """One progress report: stage ('clf', 'joint_subsampled' or 'joint'), Ipopt iteration, J (of
    that stage's data), seconds since the fit started."""

    stage: str
    iteration: int
    objective: float
    elapsed: float


@dataclass(frozen=True)
class FitResult:
    """What the fit did.

    ``objective_*`` values are J in internal (scaled) units.
    """

    success: bool
    status: str
    message: str
    iterations: int
    objective_gmr: float
    objective_warm_start: float
    objective_after_clf_prefit: float
    objective: float
    wall_time: float
    stages: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True)
class _Fitted:
    """Internal: fitted parameters in internal units (consumed by :mod:`clfgmr.model`)."""

    gmm: GMMParameters
    p0: FloatArray
    p_asym: FloatArray
    mu_asym: FloatArray
    scaling: Scaling
    rho0: float


def _check_int(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool) and math.isfinite(value)


def _check_ipopt_options(extra: Mapping[str, Any]) -> None:
    """Let Ipopt itself vet names and values on a one-variable probe problem."""
    if not extra:
        return
    x = ca.MX.sym("x")
    opts = {f"ipopt.{k}": v for k, v in extra.items()}
    opts.update({"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False})
    try:
        ca.nlpsol("clfgmr_probe", "ipopt", {"x": x, "f": x**2}, opts)
    except RuntimeError as err:
        text = str(err).strip().splitlines()[-1]
        raise ValueError(f"invalid Ipopt option in {dict(extra)!r}: {text}") from err


# --- the NLP ----------------------------------------------------------------------------------


def _closed_loop(x: ca.MX, sym: dict[str, Any], rho0: float) -> tuple[ca.MX, ca.MX]:
    """(v_hat, f) for the symbolic parameter views ``sym`` (internal units)."""
    v_hat = gmr_field(x, sym["priors"], sym["mu_x"], sym["precision_chol"], sym["gains"], sym["offsets"])
    p0 = ca.mtimes(sym["p0_chol"], sym["p0_chol"].T)
    p_asym = [ca.mtimes(r, r.T) for r in sym["p_chol"]]
    grad = energy_gradient(x, p0, p_asym, sym["mu_asym"])
    u = sontag_control(v_hat, grad, rho0)
    return v_hat, v_hat + u


def _root_weights(weights: FloatArray | None, n: int) -> ca.DM | float:
    return 1.0 if weights is None else ca.repmat(ca.DM(np.sqrt(weights)), 1, n)


def residual(layout: Layout, theta: ca.MX, x: FloatArray, v: FloatArray, rho0: float,
             weights: FloatArray | None = None) -> ca.MX:
    """Stacked closed-loop velocity errors ``vec(sqrt(w) * (v - f(x)))`` (d N entries)."""
    xs = ca.DM(np.ascontiguousarray(x.T))
    vs = ca.DM(np.ascontiguousarray(v.T))
    _, f = _closed_loop(xs, layout.unpack_sym(theta), rho0)
    return ca.vec(_root_weights(weights, x.shape[0]) * (vs - f))


def objective_function(layout: Layout, x: FloatArray, v: FloatArray, rho0: float,
                       weights: FloatArray | None = None) -> ca.Function:
    """CasADi Function ``theta -> (J_closed_loop, J_gmr_alone)`` on data x, v (n, d), internal units."""
    theta = ca.MX.sym("theta", layout.size)
    xs = ca.DM(np.ascontiguousarray(x.T))
    vs = ca.DM(np.ascontiguousarray(v.T))
    v_hat, f = _closed_loop(xs, layout.unpack_sym(theta), rho0)
    n = x.shape[0]
    sw = _root_weights(weights, n)
    j_cl = ca.sumsqr(sw * (vs - f)) / (2 * n)
    j_gmr = ca.sumsqr(sw * (vs - v_hat)) / (2 * n)
    return ca.Function("clfgmr_objective", [theta], [j_cl, j_gmr], ["theta"], ["J", "J_gmr"])


def _sample_jacobian(layout: Layout, x: FloatArray, v: FloatArray, rho0: float, weights: FloatArray | None,
                     fixed_head: FloatArray | None = None) -> ca.Function:
    """``theta -> J_r`` laid out ``(d, P N)`` (sample-major blocks of ``(d, P)``), for the
    Gauss-Newton Hessian.

    One SX function of a single sample, differentiated and ``map``-ped over the data: built in
    0.5 s and evaluated in 0.36 s for the 3-D case (27000 x 279), where the Jacobian of the MX
    graph of all samples took 13.5 s to build and 0.42 s to evaluate. With ``fixed_head`` the
    first parameters are constants and ``theta`` holds the rest (the CLF pre-fit).
    """
    d = layout.n_dims
    n_free = layout.size - (0 if fixed_head is None else fixed_head.size)
    ts = ca.SX.sym("theta", n_free)
    full = ts if fixed_head is None else ca.vertcat(ca.SX(ca.DM(fixed_head)), ts)
    xi, vi = ca.SX.sym("x", d), ca.SX.sym("v", d)
    _, f = _closed_loop(xi, layout.unpack_sym(full), rho0)
    r = vi - f
    if weights is not None:
        r = ca.DM(np.sqrt(weights)) * r
    one = ca.Function("clfgmr_sample_jacobian", [ts, xi, vi], [ca.densify(ca.jacobian(r, ts))])
    many = one.map(x.shape[0], "serial")
    th = ca.MX.sym("theta", n_free)
    return ca.Function("clfgmr_residual_jacobian", [th],
                       [many(th, ca.DM(np.ascontiguousarray(x.T)), ca.DM(np.ascontiguousarray(v.T)))])


def _axis_weights(options: FitOptions, vs: FloatArray) -> FloatArray | None:
    """The loss weights per state component (None = uniform)."""
    d = vs.shape[1]
    if options.axis_weights == "uniform":
        return None
    if options.axis_weights == "balanced":
        w = 1.0 / np.maximum(np.mean(vs**2, axis=0), 1e-12)
    else:
        w = np.asarray(options.axis_weights, dtype=float)
        if w.size != d:
            raise ValueError(f"axis_weights has {w.size} entries for {d}-dimensional states")
    return w / w.mean()


class _GaussNewtonHessian(ca.Callback):
    """Ipopt ``hess_lag`` for ``J = |r|^2 / (2 N)``: ``sigma (J_r^T J_r / N + damping D)``.

    ``J_r`` comes from :func:`_sample_jacobian` (evaluated straight into numpy memory); the
    product is one BLAS call. The
    Gauss-Newton matrix is singular along redundant directions of the parametrisation (the
    mixture's gating has a few), so a Levenberg-Marquardt term ``D = diag(J_r^T J_r / N) +
    1e-6 mean(diag)`` is added. Constraint curvature: the simplex is linear; the scale constraint
    ``|R_0|_F^2 = d``, which must be the *last* constraint, adds ``2 lam I`` on the entries of
    ``R_0`` (``trace_rows``); the curvature of ``v_gmr(0) = 0`` is left out.
    """

    def __init__(
        self, jacobian: ca.Function, n_x: int, n_g: int, n_samples: int, damping: float, trace_rows: np.ndarray
    ) -> None:
        ca.Callback.__init__(self)
        self.jacobian, self.n_x, self.n_g = jacobian, n_x, n_g
        self.scale, self.damping = 1.0 / n_samples, damping
        self.trace_rows = trace_rows  # entries of R_0: the constraint |R_0|_F^2 = d has Hessian 2 I there
        # Evaluate the Jacobian straight into numpy memory (Function.buffer): converting the
        # returned DM cost more than computing it (3-D case, 27000 x 279: 1.0 s of 1.4 s).
        self._x = np.zeros(n_x)
        d = int(jacobian.size1_out(0))
        # (d, n_x * N) column-major = (N, n_x, d) row-major
        self._jac = np.zeros((int(jacobian.size2_out(0)) // n_x, n_x, d))
        self._buffer, self._trigger = jacobian.buffer()
        self._buffer.set_arg(0, memoryview(self._x))
        self._buffer.set_res(0, memoryview(self._jac))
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

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        self._x[:] = np.asarray(arg[0]).reshape(-1)
        self._trigger()
        h = np.tensordot(self._jac, self._jac, axes=([0, 2], [0, 2])) * self.scale
        diag = np.diag(h).copy()
        h[np.diag_indices_from(h)] += self.damping * (diag + 1e-6 * max(float(diag.mean()), 1e-300))
        h *= float(arg[2])
        lam_trace = float(np.asarray(arg[3]).reshape(-1)[-1])
        h[self.trace_rows, self.trace_rows] += 2.0 * lam_trace
        return [ca.triu(ca.DM(h))]


class _Monitor(ca.Callback):
    """Ipopt iteration callback: records J, keeps the best iterate, applies the stall rule.

    Iterates are compared by ``score(x)``: J at the iterate *projected* onto the equality
    constraints (:func:`_project`), i.e. at the point the fit would actually return. Ipopt's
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

    def eval(self, arg: list[ca.DM]) -> list[int]:
        try:
            names = ca.nlpsol_out()
            f = float(arg[names.index("f")])
            x = np.array(arg[names.index("x")]).reshape(-1)
            g = np.array(arg[names.index("g")]).reshape(-1)
            del g  # every constraint has an exact projection (_project), applied after the stage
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


def _solve(
    name: str,
    theta: ca.MX,
    resid: ca.MX,
    n_samples: int,
    constraint: ca.MX,
    trace_rows: np.ndarray,
    x0: FloatArray,
    lbx: FloatArray,
    ubx: FloatArray,
    options: FitOptions,
    max_iter: int,
    start: float,
    progress: Callable[[FitProgress], None] | None,
    project: Callable[[FloatArray], FloatArray],
    burn_in: int,
    jacobian: Callable[[], ca.Function],
) -> dict[str, Any]:
    g = constraint
    n_g = int(g.shape[0])
    objective = ca.sumsqr(resid) / (2 * n_samples)
    j_fn = ca.Function(f"clfgmr_objective_{name}", [theta], [objective])

    def score(x: FloatArray) -> tuple[float, FloatArray]:
        xp = project(x)
        return float(j_fn(xp)), xp

    monitor = _Monitor(theta.shape[0], n_g, name, start, options.stall_tol, options.stall_iter, progress, score, burn_in)
    opts: dict[str, Any] = {
        "print_time": False,
        "iteration_callback": monitor,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter,
        "ipopt.tol": options.tol,
    }
    hessian = None  # the Callback must stay referenced until the solve returns
    if options.hessian == "gauss-newton":
        hessian = _GaussNewtonHessian(jacobian(), theta.shape[0], n_g, n_samples, options.gn_damping, trace_rows)
        opts["hess_lag"] = hessian
        opts["ipopt.mu_strategy"] = "adaptive"
        # J is O(1e-2) at a warm start; Ipopt's adaptive barrier starts near mu = 1, where the
        # barrier terms of the hundreds of bounded parameters outweigh J and the first steps
        # (||d|| ~ 30-3000) wreck the warm start. Capping mu keeps them in proportion
        # (5 LASA shapes: sum of final J 0.124 -> 0.109; see docs/benchmarks.md).
        opts["ipopt.mu_max"] = _MU_MAX
    else:
        opts["ipopt.hessian_approximation"] = options.hessian
    for key, value in options.ipopt_options.items():
        opts[f"ipopt.{key}"] = value
    solver = ca.nlpsol(f"clfgmr_{name}", "ipopt", {"x": theta, "f": objective, "g": g}, opts)
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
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
    return {
        "stage": name,
        "x": x_final,
        "f": f_final,
        "status": status,
        "iterations": int(stats.get("iter_count", len(monitor.history))),
        "time": time.perf_counter() - t0,
        "history": monitor.history,
    }


_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Stalled"}
_LIMIT = {"Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded"}


def _project(layout: Layout, theta: FloatArray, rest_at_target: bool) -> FloatArray:
    """Exact projection onto the equality constraints, in closed form.

    Priors are normalised (the gating depends on their ratios only), ``R_0`` is rescaled to
    ``|R_0|_F^2 = d`` (the GMR does not depend on it), and, with ``rest_at_target``, the offsets
    get the minimum-norm correction that makes ``sum_k gamma_k(0) c_k = 0`` (linear in ``c`` for
    the given gating).
    """
    out = np.array(theta, dtype=float)
    sl = layout.slices()
    out[sl["priors"]] /= out[sl["priors"]].sum()
    r0 = out[sl["p0_chol"]]
    out[sl["p0_chol"]] = r0 * np.sqrt(layout.n_dims / float(r0 @ r0))
    if rest_at_target:
        p = layout.unpack(out)
        zero = ca.DM.zeros(layout.n_dims, 1)
        gamma = np.array(
            responsibilities(zero, ca.DM(p["priors"]), [ca.DM(m) for m in p["mu_x"]],
                             [ca.DM(w) for w in p["precision_chol"]])
        ).reshape(-1)
        offsets = p["offsets"]
        residual_at_zero = gamma @ offsets
        offsets = offsets - np.outer(gamma, residual_at_zero) / float(gamma @ gamma)
        out[sl["offsets"]] = offsets.reshape(-1)
    return out


def _gmr_at_target(layout: Layout, theta: ca.MX) -> ca.MX:
    """``v_gmr(0)`` (d entries; = 0 when the field rests at the target)."""
    sym = layout.unpack_sym(theta)
    zero = ca.DM.zeros(layout.n_dims, 1)
    return gmr_field(zero, sym["priors"], sym["mu_x"], sym["precision_chol"], sym["gains"], sym["offsets"])


def _scale_constraint(layout: Layout, theta: ca.MX, offset: int) -> ca.MX:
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


def _warm_start(demos: Demonstrations, options: FitOptions) -> tuple[Scaling, FloatArray, FloatArray, GMMParameters]:
    x, v = demos.stacked()
    scaling = Scaling.from_data(x, v)
    xs = x / scaling.position_scale
    vs = v / scaling.velocity_scale
    gmm = fit_gmm(xs, vs, options.n_gaussians, options.random_state)
    return scaling, xs, vs, gmm


def _refit_experts(reg: RegressionGMM, xs: FloatArray, vs: FloatArray, ridge: float = 1e-8) -> RegressionGMM:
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
    offsets = coef[:, d, :]
    return RegressionGMM(reg.priors, reg.mu_x, reg.precision_chol, gains, offsets, reg.conditional_cov)


def _initial_theta(layout: Layout, reg: RegressionGMM) -> FloatArray:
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


def _bounds(layout: Layout) -> tuple[FloatArray, FloatArray]:
    lbx = np.full(layout.size, -np.inf)
    ubx = np.full(layout.size, np.inf)
    sl = layout.slices()
    if layout.n_gaussians == 1:  # the simplex is a point
        lbx[sl["priors"]] = ubx[sl["priors"]] = 1.0
    else:
        lbx[sl["priors"]] = 1e-6
        ubx[sl["priors"]] = 1 - 1e-6
    lbx[sl["p_chol"]] = -_MAX_ASYM_CHOL
    ubx[sl["p_chol"]] = _MAX_ASYM_CHOL
    lbx[layout.diagonal_mask()] = _MIN_DIAG
    return lbx, ubx


def fit(
    demos: Demonstrations,
    options: FitOptions | None = None,
    *,
    progress: Callable[[FitProgress], None] | None = None,
    **kwargs: Any,
) -> Any:
    """Fit a provably convergent guidance model to demonstrations.

    Parameters
    ----------
    demos : Demonstrations
        States relative to the target (target = origin), physical units.
    options : FitOptions, optional
        Hyperparameters; alternatively pass its fields as keywords
        (``fit(demos, n_gaussians=5, n_asym=1, rho0=0.1, random_state=0)``).
    progress : callable, optional
        Called with a :class:`FitProgress` after every Ipopt iteration.

    Returns
    -------
    GuidanceModel
        The fitted model; ``model.fit_result`` is the :class:`FitResult`.

    Raises
    ------
    FitError
        Ipopt failed (``err.status`` holds its status).
    """
    from .model import GuidanceModel

    if options is None:
        options = FitOptions(**kwargs)
    elif kwargs:
        raise TypeError("give either options or keyword hyperparameters, not both")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be a Demonstrations, got {type(demos).__name__}")

    start = time.perf_counter()
    scaling, xs, vs, gmm = _warm_start(demos, options)
    layout = Layout(demos.n_dims, options.n_gaussians, options.n_asym)
    weights = _axis_weights(options, vs)
    objective = objective_function(layout, xs, vs, options.rho0, weights)
    warm_reg = gmm.to_regression()
    j_em = None
    if options.refit_experts:
        j_em = float(objective(_initial_theta(layout, warm_reg))[1])
        warm_reg = _refit_experts(warm_reg, xs, vs)
    theta0 = _initial_theta(layout, warm_reg)
    lbx, ubx = _bounds(layout)
    j_warm, j_gmr = (float(v) for v in objective(theta0))
    logger.info("warm start: J(GMR alone)=%.6g  J(closed loop)=%.6g  (EM gains: %s)", j_gmr, j_warm, j_em)

    stages: list[dict[str, Any]] = []
    theta = theta0
    n_gmr = layout.gmr_size

    datasets = [(xs, vs)]
    step = options.subsample if options.subsample is not None else max(1, round(demos.n_samples / _AUTO_SUBSAMPLE))
    if step > 1:
        sub = demos.subsample(step)
        xsub, vsub = sub.stacked()
        datasets.insert(0, (xsub / scaling.position_scale, vsub / scaling.velocity_scale))

    if options.clf_prefit and layout.size > n_gmr:
        xd, vd = datasets[0]
        clf_theta = ca.MX.sym("clf", layout.size - n_gmr)
        full = ca.vertcat(ca.DM(theta[:n_gmr]), clf_theta)
        theta_all = ca.MX.sym("theta", layout.size)
        r_fn = ca.Function("r", [theta_all], [residual(layout, theta_all, xd, vd, options.rho0, weights)])
        r0_rows = np.arange(layout.slices()["p0_chol"].start, layout.slices()["p0_chol"].stop) - n_gmr
        gmr_part = theta[:n_gmr]

        def project_clf(x: FloatArray) -> FloatArray:
            return _project(layout, np.r_[gmr_part, x], rest_at_target=False)[n_gmr:]

        res = _solve("clf", clf_theta, r_fn(full), xd.shape[0], _scale_constraint(layout, clf_theta, -n_gmr), r0_rows,
                     theta[n_gmr:], lbx[n_gmr:], ubx[n_gmr:], options, 200, start, progress, project_clf,
                     3 * options.stall_iter,
                     lambda: _sample_jacobian(layout, xd, vd, options.rho0, weights, fixed_head=gmr_part))
        stages.append(res)
        theta = np.r_[theta[:n_gmr], res["x"]]
    # Priors and trace(P0) = d are projected before the joint stages; v_gmr(0) = 0 is left to
    # Ipopt (started from the projected point it crawled: measured, see docs/benchmarks.md) and
    # projected exactly after each stage.
    theta = _project(layout, theta, rest_at_target=False)
    j_prefit = float(objective(theta)[0])

    sym = ca.MX.sym("theta", layout.size)
    parts = [ca.sum1(sym[layout.slices()["priors"]]) - 1]
    if options.rest_at_target:
        parts.append(_gmr_at_target(layout, sym))
    constraints = ca.vertcat(*parts, _scale_constraint(layout, sym, 0))
    r0_rows = np.arange(layout.slices()["p0_chol"].start, layout.slices()["p0_chol"].stop)
    for i, (xd, vd) in enumerate(datasets):
        stage = "joint" if i == len(datasets) - 1 else "joint_subsampled"
        r_sym = residual(layout, sym, xd, vd, options.rho0, weights)
        res = _solve(stage, sym, r_sym, xd.shape[0], constraints, r0_rows, theta, lbx, ubx, options, options.max_iter,
                     start, progress, lambda x: _project(layout, x, options.rest_at_target),
                     3 * options.stall_iter,
                     lambda xd=xd, vd=vd: _sample_jacobian(layout, xd, vd, options.rho0, weights))
        stages.append(res)
        theta = _project(layout, res["x"], options.rest_at_target)

    last = stages[-1]
    j_final = float(objective(theta)[0])
    wall = time.perf_counter() - start
    status = last["status"]
    iterations = sum(s["iterations"] for s in stages)
    result = FitResult(
        success=status in _SUCCESS,
        status=status,
        message=_MESSAGES.get(status, status),
        iterations=iterations,
        objective_gmr=j_gmr,
        objective_warm_start=j_warm,
        objective_after_clf_prefit=j_prefit,
        objective=j_final,
        wall_time=wall,
        stages=tuple({k: v for k, v in s.items() if k not in ("x",)} for s in stages),
    )
    if not np.all(np.isfinite(theta)):
        raise FitError(f"the fit produced non-finite parameters (Ipopt status {status})", status, result)
    if status not in _SUCCESS:
        if status in _LIMIT and j_final < j_warm:
            warnings.warn(
                f"Ipopt stopped at its limit ({status}) after {iterations} iterations; "
                f"J improved from {j_warm:.4g} to {j_final:.4g} and the model is returned",
                FitWarning,
                stacklevel=2,
            )
        else:
            raise FitError(f"Ipopt failed: {status} ({_MESSAGES.get(status, 'see Ipopt documentation')})", status, result)

    fitted = _fitted_from_theta(layout, theta, gmm, scaling, options.rho0)
    return GuidanceModel._from_fit(fitted, result, options)


_MESSAGES = {
    "Solve_Succeeded": "Ipopt converged to its tolerance",
    "Solved_To_Acceptable_Level": "Ipopt converged to its acceptable tolerance",
    "Stalled": "J stopped improving (stall rule)",
    "Maximum_Iterations_Exceeded": "iteration limit reached",
    "Maximum_WallTime_Exceeded": "wall-time limit reached",
    "Maximum_CpuTime_Exceeded": "CPU-time limit reached",
    "Restoration_Failed": "Ipopt's restoration phase failed",
    "Invalid_Number_Detected": "NaN or inf met in the objective or its derivatives",
    "Infeasible_Problem_Detected": "the constraints look infeasible",
    "User_Requested_Stop": "stopped by a callback",
}


def _fitted_from_theta(layout: Layout, theta: FloatArray, warm: GMMParameters, scaling: Scaling, rho0: float) -> _Fitted:
    p = layout.unpack(theta)
    warm_reg = warm.to_regression()
    reg = RegressionGMM(
        priors=p["priors"] / p["priors"].sum(),
        mu_x=p["mu_x"],
        precision_chol=p["precision_chol"],
        gains=p["gains"],
        offsets=p["offsets"],
        conditional_cov=warm_reg.conditional_cov,
    )
    r0 = p["p0_chol"]
    p_asym = np.array([r @ r.T for r in p["p_chol"]]).reshape(layout.n_asym, layout.n_dims, layout.n_dims)
    return _Fitted(reg.to_joint(), r0 @ r0.T, p_asym, p["mu_asym"], scaling, rho0)
