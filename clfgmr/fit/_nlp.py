"""The NLP of one stage: the residual, its objective and Jacobian, bounds, constraints, projection.

Everything derives from one residual (:func:`residuals`), ``r = sqrt(w) * (v - f(x))`` per
sample, written for ``(d, n)`` matrices of states so that the same expression gives the
objective ``J = |r|^2 / (2 N)`` on all data at once (MX) and the per-sample Jacobian of the
Gauss-Newton Hessian (SX, one sample, mapped).

A :class:`Stage` says what is solved (which parameters are free, on which data, with which
constraints); :func:`build` turns it into a :class:`StageProblem` for :mod:`._ipopt`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import _jit
from .._sym import Sym
from .._threads import threads
from .._typing import FloatArray, IntArray
from ..field import FieldParameters, LoopSettings, Pull, closed_loop
from ..gmr import responsibilities
from ._layout import Layout
from ._options import FitOptions

__all__ = ["Stage", "StageProblem", "ResidualJacobian", "NormalEquations", "Windows", "build", "residuals", "window_residuals",
           "objective_function", "axis_weights", "project", "bounds"]

#: Lower bound of every diagonal entry of a triangular factor (W_k, R_0, R_l): SPD by construction.
MIN_DIAG = 1e-3
#: Bound on the entries of the Cholesky factors R_l of P_l (internal units, where the data span
#: [-1, 1]): without it the fit can make the asymmetric terms arbitrarily steep off the data,
#: which leaves stability intact but makes the closed loop stiff (RK4 and on-board integrators
#: then need tiny steps).
MAX_ASYM_CHOL = 3.0


# --- the residual ------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class Upgrade:
    """A compiled form of a :class:`ResidualJacobian`'s ``jacobian`` (the same doubles), to switch to
    after ``after`` evaluations on the virtual machine; ``build`` compiles what is not yet."""

    after: int
    build: Callable[[], ca.Function]


@dataclass(frozen=True)
class ResidualJacobian:
    """The residual Jacobian for the Gauss-Newton Hessian, possibly in two factors.

    ``jacobian``: ``theta -> J_phi^T`` laid out ``(P, d N)`` (sample-major blocks of ``(P, d)``:
    in column-major memory, the rows of the ``(d N, P)`` matrix ``J_phi``, one per sample and
    component; :meth:`stacked`), the per-sample Jacobian with respect to the *effective* vector
    ``phi`` of :meth:`Layout.effective`. ``chain``: None when ``phi = theta``; otherwise ``theta ->
    d phi[rows] / d theta`` for the entries ``rows`` that differ (the offsets of the rest
    parametrisation), so that ``J_theta = J_phi G`` with ``G`` the identity but for those rows.
    ``upgrade``: its compiled form, to switch to once the evaluations on the virtual machine have
    cost what compiling does (None: nothing left to compile, or compilation is off).
    """

    jacobian: ca.Function
    chain: ca.Function | None = None
    rows: IntArray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    upgrade: Upgrade | None = None

    def stacked(self, theta: FloatArray) -> FloatArray:
        """``J_phi`` at ``theta`` as a ``(d N, P)`` array, row ``d s + c`` for sample ``s``,
        component ``c`` (samples' rows, then windows')."""
        return np.asarray(self.jacobian(theta)).T


class NormalEquations:
    """``theta -> (J_r^T J_r / N, J_r^T r / N)`` of a :class:`ResidualJacobian` (the Gauss-Newton
    matrix and the gradient of ``J = |r|^2 / (2 N)``), shared by the Ipopt Hessian callback and
    the Levenberg-Marquardt loop.

    The Jacobian is evaluated straight into numpy memory (``Function.buffer``): converting the
    returned DM cost more than computing it (3-D case, 27000 x 279: 1.0 s of 1.4 s). It arrives
    as the C-ordered ``(d N, P)`` matrix ``A``; the products are ``dot(A^T, A)`` and
    ``dot(A^T, r)`` with ``A^T`` copied to C order once per evaluation — the BLAS calls (and so
    the rounding) of ``numpy.tensordot``, which made two copies of a differently laid-out array
    (3-D case: 0.20 of 0.44 s per iteration in those copies). With the
    rest parametrisation ``J_theta = J_phi G`` and the matrix is ``G^T (J_phi^T J_phi) G`` (the
    second derivatives of ``phi(theta)`` are left out, as Gauss-Newton leaves out those of the
    residual).
    """

    def __init__(self, factors: ResidualJacobian, n_x: int, n_samples: float) -> None:
        jacobian = factors.jacobian
        self.n_x = n_x
        self._chain, self._chain_rows = factors.chain, factors.rows
        self.scale = 1.0 / n_samples
        self._x = np.zeros(n_x)
        self.n_rows = int(jacobian.size2_out(0))  # d N rows: (P, d N) column-major = (d N, P) row-major
        self._jac = np.zeros((self.n_rows, n_x))
        self._jac_t = np.zeros((n_x, self.n_rows))  # A^T in C order, filled per evaluation
        self._bind(jacobian)
        self._upgrade, self.evaluations = factors.upgrade, 0

    def _bind(self, jacobian: ca.Function) -> None:
        self._jacobian_fn = jacobian  # kept alive with the buffer
        self._buffer, self._trigger = jacobian.buffer()
        # CasADi's stubs want a size argument that its Python binding takes from the memoryview
        self._buffer.set_arg(0, memoryview(self._x))  # type: ignore[call-arg, arg-type]
        self._buffer.set_res(0, memoryview(self._jac))  # type: ignore[call-arg, arg-type]

    @property
    def upgrade_pending(self) -> bool:
        """Whether a compiled form will replace the virtual machine after more evaluations."""
        return self._upgrade is not None

    def matrix(self, x: FloatArray) -> FloatArray:
        """``J_r^T J_r / N`` at ``x``."""
        return self.with_gradient(x, None)[0]

    def gradient_at_last(self, r: FloatArray) -> FloatArray:
        """``J_r^T r / N`` with the Jacobian of the point last given to :meth:`with_gradient` and
        another residual ``r`` (the structured secant's ``J_k^T r_{k+1}``; no new evaluation)."""
        g = np.dot(self._jac_t, r.reshape(-1)) * self.scale
        gm = self._chain_matrix()
        return np.asarray(g if gm is None else gm.T @ g)

    def _chain_matrix(self) -> FloatArray | None:
        """``G = d phi / d theta`` at the last point (None without the rest parametrisation)."""
        if self._chain is None:
            return None
        gm = np.eye(self.n_x)
        gm[self._chain_rows] = np.asarray(self._chain(self._x))
        return gm

    def with_gradient(self, x: FloatArray, r: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """The matrix at ``x`` and the gradient ``J_r^T r / N`` for the residual ``r`` there
        (``vec`` of the (d, n) residuals, samples' then windows'; None: an empty gradient)."""
        self._x[:] = np.asarray(x).reshape(-1)
        if self._upgrade is not None and self.evaluations >= self._upgrade.after:
            self._bind(self._upgrade.build())  # the same doubles from here on, faster
            self._upgrade = None
        self._trigger()
        self.evaluations += 1
        self._jac_t[...] = self._jac.T
        h = np.dot(self._jac_t, self._jac) * self.scale
        g = np.zeros(0) if r is None else np.dot(self._jac_t, r.reshape(-1)) * self.scale
        gm = self._chain_matrix()
        if gm is not None:  # J_theta = J_phi G: G^T (J_phi^T J_phi) G, O(P^3)
            h = gm.T @ h @ gm
            g = g if r is None else gm.T @ g
        return h, g


def residual_jacobian(layout: Layout, x: FloatArray, v: FloatArray, settings: LoopSettings, weights: FloatArray | None,
                      fixed_head: FloatArray | None = None, windows: Windows | None = None,
                      counts: FloatArray | None = None) -> ResidualJacobian:
    """The residual Jacobian of the Gauss-Newton Hessian (see :class:`ResidualJacobian`).

    One SX function of a single sample, differentiated and ``map``-ped over the data (on two
    threads: the samples are independent, so the result is the same bit for bit) and compiled
    to machine code when the data are large enough (:data:`JIT_MIN_EVALUATIONS`; the same doubles):
    built in 0.5 s and evaluated in 0.36 s for the 3-D case (27000 x 279; today 0.13 s on the
    virtual machine, 0.03 s compiled), where the Jacobian of the MX
    graph of all samples took 13.5 s to build and 0.42 s to evaluate. The per-sample function
    is always that of the plain field: the rest parametrisation's correction, which depends on
    every gating parameter, is differentiated once per iteration (``chain``) instead of once per
    sample (measured on the held-out xyh log, 13908 samples: 0.31 s per evaluation with the
    correction inside, 0.22 s without). With ``fixed_head`` the first parameters are constants
    and ``theta`` holds the rest (the CLF pre-fit). ``counts`` (n,) weigh the samples as in
    :func:`residual`.
    """
    d = layout.n_dims
    plain = layout.plain
    n_free = layout.size - (0 if fixed_head is None else fixed_head.size)
    ts = ca.SX.sym("theta", n_free)
    if fixed_head is None:
        full = ts
    else:
        # the corrected offsets depend on the fixed head only: constants of this stage
        head = np.array(layout.effective(ca.DM(np.r_[fixed_head, np.zeros(n_free)]))).reshape(-1)[: fixed_head.size]
        full = ca.vertcat(ca.SX(ca.DM(head)), ts)
    xi, vi, ci, ni = ca.SX.sym("x", d), ca.SX.sym("v", d), ca.SX.sym("pull", d), ca.SX.sym("sqrt_count")
    pulled = settings.pull is not None
    r, _ = residuals(plain.field_parameters(full), xi, vi, settings, weights, ci if pulled else None)
    if counts is not None:
        r = ni * r
    kind = "joint" if fixed_head is None else "clf"
    parts = [_Part(ca.Function("clfgmr_sample_jacobian", [ts, xi, vi, ci, ni], [ca.densify(ca.jacobian(r, ts)).T]),
                   x.shape[0], kind)]
    pull = _pull_at(settings, x)
    if pull is None:
        pull = ca.DM.zeros(d, x.shape[0])
    root = ca.DM(np.ones((1, x.shape[0])) if counts is None else np.sqrt(counts).reshape(1, -1))
    inputs: list[list[ca.DM]] = [[_columns(x), _columns(v), pull, root]]
    if windows is not None:  # the windows' blocks after the samples' (the Gauss-Newton sum does not mind)
        za, zb, tw = ca.SX.sym("za", d), ca.SX.sym("zb", d), ca.SX.sym("tw")
        rw = windows.scaled(plain.field_parameters(full), za, zb, tw, settings, weights)
        parts.append(_Part(ca.Function("clfgmr_window_jacobian", [ts, za, zb, tw], [ca.densify(ca.jacobian(rw, ts)).T]),
                           windows.n, kind))
        inputs.append([_columns(windows.za), _columns(windows.zb), ca.DM(windows.tw.reshape(1, -1))])
    th = ca.MX.sym("theta", n_free)
    rest = fixed_head is None and layout.rest_at_target
    phi = layout.effective(th) if rest else th

    def jacobian(functions: list[ca.Function]) -> ca.Function:
        blocks = [f.map(part.rows, "thread", min(2, threads()))(phi, *data)
                  for f, part, data in zip(functions, parts, inputs)]
        return ca.Function("clfgmr_residual_jacobian", [th], [ca.horzcat(*blocks)])

    first = [part.first() for part in parts]
    slow = [part for part, f in zip(parts, first) if f is part.vm]
    upgrade = None
    if slow and _jit.enabled():
        # ski rental: compile once the evaluations made on the virtual machine have cost what
        # compiling costs (both in proportion to the instructions), i.e. at most twice the best
        # whatever the number of iterations; the same doubles before and after
        after = math.ceil(JIT_MIN_EVALUATIONS * sum(p.size for p in slow) / sum(p.size * p.rows for p in slow))
        upgrade = Upgrade(after, lambda: jacobian([_jit.compiled(p.vm) for p in parts]))
    jac = jacobian(first)
    if not rest:
        return ResidualJacobian(jac, upgrade=upgrade)
    rows = layout.block("offsets")
    chain = ca.Function("clfgmr_rest_chain", [th], [ca.densify(ca.jacobian(phi[rows.tolist()], th))])
    return ResidualJacobian(jac, chain, rows, upgrade)


@dataclass(frozen=True)
class _Part:
    """One per-sample Jacobian Function of a stage (samples' or windows'), its rows per evaluation
    and the stage kind of :data:`EXPECTED_ITERATIONS`."""

    vm: ca.Function
    rows: int
    kind: str

    @property
    def size(self) -> int:
        return int(self.vm.n_instructions())

    def first(self) -> ca.Function:
        """The Function to start the stage with (:func:`_fast`)."""
        return _fast(self.vm, self.rows, self.kind)


#: A per-sample Jacobian is compiled (:func:`clfgmr._jit.compiled`; the same doubles, 4-5 times
#: faster to evaluate) when a stage is expected to evaluate it at least this many times (rows
#: times iterations), or when this process compiled the same source before. Both costs scale
#: with the function's size (measured here: compiling ~0.4 ms, the virtual machine ~3 ns per
#: instruction and row on two threads), so the break-even is a count of evaluations, whatever
#: the model: ~140 000.
JIT_MIN_EVALUATIONS = 150_000
#: Iterations a stage is expected to run, for that rule: the joint stages' per-sample function is
#: the same source in both (compiled once, ~60-300 iterations in all); the CLF pre-fit's has the
#: GMR's numbers in it (its own source) and usually stops at the stall rule's burn-in (60).
EXPECTED_ITERATIONS = {"joint": 150, "clf": 60}


def _fast(one: ca.Function, rows: int, kind: str = "joint") -> ca.Function:
    """``one`` compiled when ``rows`` evaluations per call over a stage's expected iterations pay
    for the compiler (:data:`JIT_MIN_EVALUATIONS`), or when it is compiled already; else ``one``."""
    if rows * EXPECTED_ITERATIONS[kind] >= JIT_MIN_EVALUATIONS:
        return _jit.compiled(one)
    return _jit.lookup(one) or one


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


# --- stages -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stage:
    """What one solver stage solves.

    ``name``: 'clf', 'joint_subsampled' or 'joint'; ``x``, ``v``: its data (n, d), internal
    units; ``free_from``: the first free parameter (0: all are free; ``layout.gmr_size``: the
    Lyapunov parameters alone, the GMR held fixed); ``counts`` (n,): how many samples each row
    stands for when the rows are block means (:mod:`._core`; None: one each).
    """

    name: str
    x: FloatArray
    v: FloatArray
    max_iter: int
    free_from: int = 0
    windows: Windows | None = None
    counts: FloatArray | None = None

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
