"""The residual Jacobian of the Gauss-Newton Hessian and its normal equations, compiled when it pays.

:func:`residual_jacobian` builds it from one-sample SX functions of :mod:`._residual`, mapped over
the data (compiled by :mod:`clfgmr._jit` when a stage evaluates them often enough: the same
doubles); :class:`NormalEquations` turns it into ``J_r^T J_r / N`` and ``J_r^T r / N`` for the
Ipopt Hessian callback and the Levenberg-Marquardt loop.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import _jit
from .._threads import threads
from .._typing import FloatArray, IntArray
from ..field import LoopSettings
from ._layout import Layout
from ._residual import Windows, _columns, _pull_at, residuals

__all__ = ["Upgrade", "ResidualJacobian", "NormalEquations", "residual_jacobian", "JIT_MIN_EVALUATIONS",
           "EXPECTED_ITERATIONS"]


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
