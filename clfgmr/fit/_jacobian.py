"""The residual Jacobian of the Gauss-Newton Hessian and its normal equations, compiled when it pays.

:func:`residual_jacobian` builds it from one-sample SX functions of :mod:`._residual`, mapped over
the data (compiled by :mod:`clfgmr._jit` when a stage evaluates them often enough: the same
doubles); :class:`NormalEquations` turns it into ``J_r^T J_r / N`` and ``J_r^T r / N`` for the
Ipopt Hessian callback and the Levenberg-Marquardt loop.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import _jit
from .._threads import threads
from .._typing import FloatArray, IntArray
from ..field import LoopSettings
from ._layout import Layout
from ._residual import Windows, _pull_at, residuals

__all__ = ["Upgrade", "Piece", "ResidualJacobian", "NormalEquations", "residual_jacobian", "JIT_MIN_EVALUATIONS",
           "EXPECTED_ITERATIONS", "QUICK_MIN_EVALUATIONS", "PIECE_BYTES", "GRAM_SPLIT_FLOPS", "gram"]

#: The Jacobian is evaluated in pieces of at most about this many bytes (rows x parameters x 8):
#: a stage below it (every benchmark case: the 3-D case, 27 000 x 279, is 60 MB) has one piece,
#: its matrix one BLAS product; above it the normal equations are summed over pieces of rows, so
#: that the Jacobian's memory stops growing with the data (a dense CasADi output also stores a row index per
#: entry: a 3-D fit of 30 000 samples used 1.1 GB to build a one-piece Jacobian).
PIECE_BYTES = 128 * 2**20


@dataclass(frozen=True)
class Piece:
    """Rows ``offset ..`` of the stacked residual's Jacobian, evaluated at once:
    ``function(theta, *data)`` is their ``J_phi^T``, laid out ``(P, rows)`` (sample-major blocks
    of ``(P, d)``: in column-major memory the C-ordered ``(rows, P)`` matrix). ``data``: its
    inputs after ``theta``, each a C-ordered ``(m, k)`` array (CasADi's ``(k, m)``, one column per
    sample or window)."""

    function: ca.Function
    data: tuple[FloatArray, ...]
    offset: int

    @property
    def n_rows(self) -> int:
        return int(self.function.size2_out(0))

    def evaluate(self, theta: FloatArray) -> FloatArray:
        """Its ``(rows, P)`` block at ``theta``."""
        args = [theta, *(ca.DM(np.ascontiguousarray(a.T)) for a in self.data)]
        return np.asarray(self.function(*args)).T


def _always() -> bool:
    return True


@dataclass(frozen=True)
class Upgrade:
    """A compiled form of a :class:`ResidualJacobian`'s pieces (the same doubles), to switch to
    after ``after`` evaluations on the virtual machine and once ``ready()`` (the optimised
    libraries that :func:`clfgmr._jit.tiered` compiles in the background are done); ``build``
    compiles what is not yet."""

    after: int
    build: Callable[[], tuple[Piece, ...]]
    ready: Callable[[], bool] = _always


@dataclass(frozen=True)
class ResidualJacobian:
    """The residual Jacobian for the Gauss-Newton Hessian, possibly in two factors.

    ``pieces``: ``J_phi``, the per-sample Jacobian with respect to the *effective* vector ``phi``
    of :meth:`Layout.effective`, by rows (:class:`Piece`; one piece unless the stage is large,
    :data:`PIECE_BYTES`). ``chain``: None when ``phi = theta``; otherwise ``theta ->
    d phi[rows] / d theta`` for the entries ``rows`` that differ (the offsets of the rest
    parametrisation), so that ``J_theta = J_phi G`` with ``G`` the identity but for those rows.
    ``upgrade``: its compiled form, to switch to once the evaluations on the virtual machine have
    cost what compiling does (None: nothing left to compile, or compilation is off).
    """

    pieces: tuple[Piece, ...]
    chain: ca.Function | None = None
    rows: IntArray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    upgrade: Upgrade | None = None

    def stacked(self, theta: FloatArray) -> FloatArray:
        """``J_phi`` at ``theta`` as a ``(d N, P)`` array, row ``d s + c`` for sample ``s``,
        component ``c`` (samples' rows, then windows')."""
        return np.vstack([piece.evaluate(theta) for piece in self.pieces])


class NormalEquations:
    """``theta -> (J_r^T J_r / N, J_r^T r / N)`` of a :class:`ResidualJacobian` (the Gauss-Newton
    matrix and the gradient of ``J = |r|^2 / (2 N)``), shared by the Ipopt Hessian callback and
    the Levenberg-Marquardt loop.

    The Jacobian is evaluated straight into numpy memory (``Function.buffer``): converting the
    returned DM cost more than computing it (3-D case, 27000 x 279: 1.0 s of 1.4 s). A piece
    arrives as the C-ordered ``(rows, P)`` matrix ``A``; the matrix is :func:`gram` (the
    symmetric rank-k product, half the flops of a general one, on up to two threads) and the
    gradient ``dot(A^T, r)``, both on ``A`` in place; several pieces are summed in order.
    With the rest parametrisation ``J_theta = J_phi G`` and the matrix is ``G^T (J_phi^T J_phi) G``
    (the second derivatives of ``phi(theta)`` are left out, as Gauss-Newton leaves out those of
    the residual).
    """

    def __init__(self, factors: ResidualJacobian, n_x: int, n_samples: float) -> None:
        self.n_x = n_x
        self._chain, self._chain_rows = factors.chain, factors.rows
        self.scale = 1.0 / n_samples
        self._x = np.zeros(n_x)
        self.n_rows = sum(piece.n_rows for piece in factors.pieces)
        self._results: dict[int, FloatArray] = {}  # rows -> A, shared by equal pieces
        self._bind(factors.pieces)
        self._upgrade, self.evaluations = factors.upgrade, 0

    def _bind(self, pieces: tuple[Piece, ...]) -> None:
        self._pieces = pieces  # kept alive with the buffers
        self._calls = []
        for piece in pieces:
            if piece.n_rows not in self._results:
                self._results[piece.n_rows] = np.zeros((piece.n_rows, self.n_x))
            jac = self._results[piece.n_rows]
            buffer, trigger = piece.function.buffer()
            # CasADi's stubs want a size argument that its Python binding takes from the memoryview
            buffer.set_arg(0, memoryview(self._x))  # type: ignore[call-arg, arg-type]
            for i, array in enumerate(piece.data, start=1):
                buffer.set_arg(i, memoryview(array))  # type: ignore[call-arg, arg-type]
            buffer.set_res(0, memoryview(jac))  # type: ignore[call-arg, arg-type]
            self._calls.append((buffer, trigger, jac, piece.offset))

    @property
    def upgrade_pending(self) -> bool:
        """Whether a compiled form will replace the virtual machine after more evaluations."""
        return self._upgrade is not None

    def matrix(self, x: FloatArray) -> FloatArray:
        """``J_r^T J_r / N`` at ``x``."""
        return self.with_gradient(x, None)[0]

    def gradient_at_last(self, r: FloatArray) -> FloatArray:
        """``J_r^T r / N`` with the Jacobian of the point last given to :meth:`with_gradient` and
        another residual ``r`` (the structured secant's ``J_k^T r_{k+1}``; no new evaluation with
        one piece, the pieces evaluated again at that point with several)."""
        r = r.reshape(-1)
        if len(self._calls) == 1:
            g = np.dot(self._calls[0][2].T, r) * self.scale
        else:  # the pieces' A were overwritten by the later pieces: evaluate them again
            g = np.zeros(self.n_x)
            for _, trigger, jac, offset in self._calls:
                trigger()
                g += np.dot(jac.T, r[offset: offset + jac.shape[0]])
            g *= self.scale
        delta = self._chain_delta()
        return np.asarray(g if delta is None else g + delta.T @ g[self._chain_rows])

    def _chain_delta(self) -> FloatArray | None:
        """``D = G[rows] - I[rows]`` at the last point, ``G = d phi / d theta`` (the identity but
        for the offsets' rows ``rows``); None without the rest parametrisation."""
        if self._chain is None:
            return None
        delta = np.array(self._chain(self._x))
        delta[np.arange(self._chain_rows.size), self._chain_rows] -= 1.0
        return delta

    def with_gradient(self, x: FloatArray, r: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """The matrix at ``x`` and the gradient ``J_r^T r / N`` for the residual ``r`` there
        (``vec`` of the (d, n) residuals, samples' then windows'; None: an empty gradient)."""
        self._x[:] = np.asarray(x).reshape(-1)
        if self._upgrade is not None and self.evaluations >= self._upgrade.after and self._upgrade.ready():
            self._bind(self._upgrade.build())  # the same doubles from here on, faster
            self._upgrade = None
        self.evaluations += 1
        rv = None if r is None else r.reshape(-1)
        if len(self._calls) == 1:  # one piece (every stage below PIECE_BYTES)
            _, trigger, jac, _ = self._calls[0]
            trigger()
            h = gram(jac) * self.scale
            g = np.zeros(0) if rv is None else np.dot(jac.T, rv) * self.scale
        else:
            h, gs = np.zeros((self.n_x, self.n_x)), np.zeros(self.n_x)
            for _, trigger, jac, offset in self._calls:
                trigger()
                h += gram(jac)
                if rv is not None:
                    gs += np.dot(jac.T, rv[offset: offset + jac.shape[0]])
            h *= self.scale
            g = np.zeros(0) if rv is None else gs * self.scale
        delta = self._chain_delta()
        if delta is not None:  # J_theta = J_phi G, G = I + E_rows^T D: G^T (J_phi^T J_phi) G in O(P^2 |rows|)
            rows = self._chain_rows
            hg = h + h[:, rows] @ delta
            h = hg + delta.T @ hg[rows]
            g = g if rv is None else g + delta.T @ g[rows]
        return h, g


#: :func:`gram` splits ``A`` into two row blocks, one a thread, from this many multiply-adds
#: (rows x P^2; the 2-D case's subsampled stage, 582 x 68, is below it: a thread costs more there).
GRAM_SPLIT_FLOPS = 4_000_000
_POOL: list[ThreadPoolExecutor] = []  # the second thread, started on first use
_POOL_LOCK = threading.Lock()
if hasattr(os, "register_at_fork"):  # a forked child has the list but not the thread: start its own
    os.register_at_fork(after_in_child=_POOL.clear)


def gram(a: FloatArray) -> FloatArray:
    """``A^T A`` for a C-ordered ``(rows, P)`` matrix ``A``, exactly symmetric.

    ``dot(A.T, A)`` is BLAS's symmetric rank-k update (numpy recognises the transposed operand):
    half the flops of a general product, and no transposed copy of ``A``. From
    :data:`GRAM_SPLIT_FLOPS` on, the rows go in two fixed blocks ``A = [A_1; A_2]``, ``A_1^T A_1``
    on a second thread (numpy releases the GIL; BLAS itself stays on one thread) and the two summed
    in that order: the split depends on the shape only, so the doubles are the same on any
    machine and any number of cores. 3-D case, 5187 x 279: 37.8 ms (transposed copy and general
    product) -> 9.7 ms (docs/benchmarks.md, "The Gauss-Newton matrix by the symmetric product").
    """
    rows, p = a.shape
    if rows < 2 or rows * p * p < GRAM_SPLIT_FLOPS:
        return np.asarray(np.dot(a.T, a))
    half = rows // 2
    top, bottom = a[:half], a[half:]
    if threads() < 2:
        return np.asarray(np.dot(top.T, top) + np.dot(bottom.T, bottom))
    with _POOL_LOCK:  # fits in two threads of one process share the one worker
        if not _POOL:
            _POOL.append(ThreadPoolExecutor(1, thread_name_prefix="clfgmr-gram"))
    first = _POOL[0].submit(np.dot, top.T, top)
    second = np.dot(bottom.T, bottom)
    return np.asarray(first.result() + second)


def residual_jacobian(layout: Layout, x: FloatArray, v: FloatArray, settings: LoopSettings, weights: FloatArray | None,
                      fixed_head: FloatArray | None = None, windows: Windows | None = None,
                      counts: FloatArray | None = None) -> ResidualJacobian:
    """The residual Jacobian of the Gauss-Newton Hessian (see :class:`ResidualJacobian`).

    One SX function of a single sample, differentiated and ``map``-ped over the data (on two
    threads: the samples are independent, so the result is the same bit for bit) and compiled
    to machine code when the data are large enough (:data:`JIT_MIN_EVALUATIONS`; the same doubles):
    built in 0.5 s and evaluated in 0.36 s for the 3-D case (27000 x 279; today 0.13 s on the
    virtual machine, 0.03 s compiled), where the Jacobian of the MX
    graph of all samples took 13.5 s to build and 0.42 s to evaluate. The data are inputs of the
    mapped Function (not constants in it), so that a large stage's pieces of rows share one
    Function (:data:`PIECE_BYTES`). The per-sample function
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
    pull = _pull_at(settings, x)
    root = np.ones((x.shape[0], 1)) if counts is None else np.sqrt(counts).reshape(-1, 1)
    parts = [_Part(ca.Function("clfgmr_sample_jacobian", [ts, xi, vi, ci, ni], [ca.densify(ca.jacobian(r, ts)).T]),
                   x.shape[0], kind,
                   (_rows(x), _rows(v), np.zeros_like(_rows(x)) if pull is None else _rows(np.asarray(pull).T), root))]
    if windows is not None:  # the windows' blocks after the samples' (the Gauss-Newton sum does not mind)
        za, zb, tw = ca.SX.sym("za", d), ca.SX.sym("zb", d), ca.SX.sym("tw")
        rw = windows.scaled(plain.field_parameters(full), za, zb, tw, settings, weights)
        parts.append(_Part(ca.Function("clfgmr_window_jacobian", [ts, za, zb, tw], [ca.densify(ca.jacobian(rw, ts)).T]),
                           windows.n, kind, (_rows(windows.za), _rows(windows.zb), windows.tw.reshape(-1, 1).astype(float))))
    th = ca.MX.sym("theta", n_free)
    rest = fixed_head is None and layout.rest_at_target
    phi = layout.effective(th) if rest else th
    groups = _groups(parts, n_free)

    def pieces(functions: list[ca.Function]) -> tuple[Piece, ...]:
        built: dict[tuple[tuple[int, int], ...], ca.Function] = {}
        out, offset = [], 0
        for group in groups:  # one Function per shape: pieces of equal rows share it
            shape = tuple((i, stop - start) for i, start, stop in group)
            if shape not in built:
                syms, blocks = [], []
                for i, m in shape:
                    f = functions[i]
                    ins = [ca.MX.sym(f.name_in(j), f.size1_in(j), m) for j in range(1, f.n_in())]
                    blocks.append(f.map(m, "thread", min(2, threads()))(phi, *ins))
                    syms += ins
                built[shape] = ca.Function("clfgmr_residual_jacobian", [th, *syms], [ca.horzcat(*blocks)])
            data = tuple(np.ascontiguousarray(a[start:stop]) for i, start, stop in group for a in parts[i].data)
            out.append(Piece(built[shape], data, offset))
            offset += sum(parts[i].width * (stop - start) for i, start, stop in group)
        return tuple(out)

    started = [part.first() for part in parts]
    first = [f for f, _ in started]
    waiting = [ready for _, ready in started if ready is not None]  # optimised forms compiling in the background
    slow = [part for part, f in zip(parts, first) if f is part.vm]
    upgrade = None
    if (slow or waiting) and _jit.enabled():
        # ski rental: compile once the evaluations made on the virtual machine have cost what
        # compiling costs (both in proportion to the instructions), i.e. at most twice the best
        # whatever the number of iterations; the same doubles before and after
        after = math.ceil(JIT_MIN_EVALUATIONS * sum(p.size for p in slow) / sum(p.size * p.rows for p in slow)) if slow else 0
        upgrade = Upgrade(after, lambda: pieces([_jit.compiled(p.vm) for p in parts]),
                          (lambda: all(ready() for ready in waiting)) if waiting else _always)
    jac = pieces(first)
    if not rest:
        return ResidualJacobian(jac, upgrade=upgrade)
    rows = layout.block("offsets")
    chain = ca.Function("clfgmr_rest_chain", [th], [ca.densify(ca.jacobian(phi[rows.tolist()], th))])
    return ResidualJacobian(jac, chain, rows, upgrade)


def _rows(a: FloatArray) -> FloatArray:
    """(n, k) data as a C-ordered float array: CasADi's (k, n), one column per sample."""
    return np.ascontiguousarray(a, dtype=float)


def _groups(parts: list[_Part], n_free: int) -> list[list[tuple[int, int, int]]]:
    """The pieces as lists of ``(part, start, stop)``: every part in one piece when the whole
    Jacobian is below :data:`PIECE_BYTES`, else each part in pieces of at most that size."""
    total = sum(p.width * p.rows for p in parts) * n_free * 8
    if total <= PIECE_BYTES:
        return [[(i, 0, p.rows) for i, p in enumerate(parts) if p.rows > 0]]
    out = []
    for i, p in enumerate(parts):
        step = max(1, PIECE_BYTES // (p.width * n_free * 8))
        out += [[(i, start, min(start + step, p.rows))] for start in range(0, p.rows, step)]
    return out


@dataclass(frozen=True)
class _Part:
    """One per-sample Jacobian Function of a stage (samples' or windows'), its rows per evaluation,
    the stage kind of :data:`EXPECTED_ITERATIONS` and its data (the inputs after ``theta``, each
    a C-ordered ``(rows, k)`` array)."""

    vm: ca.Function
    rows: int
    kind: str
    data: tuple[FloatArray, ...] = ()

    @property
    def size(self) -> int:
        return int(self.vm.n_instructions())

    @property
    def width(self) -> int:
        """Residual rows per sample or window (the one-sample Jacobian's columns)."""
        return int(self.vm.size2_out(0))

    def first(self) -> tuple[ca.Function, Callable[[], bool] | None]:
        """The Function to start the stage with, and whether its optimised form is ready (:func:`_fast`)."""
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
#: The same break-even for the quick tier of a long function (:data:`clfgmr._jit.QUICK_FLAGS`,
#: from :data:`clfgmr._jit.TIERED_MIN_INSTRUCTIONS` on): compiling it costs ~36 us an instruction
#: (0.77 s for 21 227), the virtual machine ~3 ns an instruction and row, so ~12 000.
QUICK_MIN_EVALUATIONS = 15_000


def _fast(one: ca.Function, rows: int, kind: str = "joint") -> tuple[ca.Function, Callable[[], bool] | None]:
    """``one`` compiled when ``rows`` evaluations per call over a stage's expected iterations pay
    for the compiler (:data:`JIT_MIN_EVALUATIONS`), or when it is compiled already; else ``one``.
    A long function comes in two tiers (:func:`clfgmr._jit.tiered`): with it, the test of whether
    its optimised form is ready (None: this is the last form); below that count it is compiled
    without optimisation when :data:`QUICK_MIN_EVALUATIONS` pay for that."""
    evaluations = rows * EXPECTED_ITERATIONS[kind]
    if evaluations >= JIT_MIN_EVALUATIONS:
        return _jit.tiered(one)
    if evaluations >= QUICK_MIN_EVALUATIONS and one.n_instructions() >= _jit.TIERED_MIN_INSTRUCTIONS:
        return _jit.tiered(one, optimise=False)
    return _jit.lookup(one) or one, None
