"""Classical RK4, written once, used by everything that rolls a field out.

:func:`rk4_step` is plain arithmetic on whatever ``rhs`` returns, so the same step serves
CasADi symbols (:func:`rk4_function`, mapped over many starts by :func:`rollout`) and numpy
arrays (the disturbed rollouts of :mod:`clfgmr.simulate`, the toy problems).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import casadi as ca
import numpy as np

from . import _jit
from ._threads import threads
from ._typing import FloatArray

__all__ = ["rk4_step", "rk4_function", "euler_function", "step_function", "rollout", "advance", "compiled",
           "METHODS", "JIT_MIN_STEPS"]

#: The fixed-step integrators a rollout can use.
METHODS = ("rk4", "euler")

X = TypeVar("X")



def rk4_step(rhs: Callable[[Any, X], X], x: X, h: Any, t: Any = 0.0) -> X:
    """One classical Runge-Kutta step of ``dx/dt = rhs(t, x)`` from ``(t, x)`` with step ``h``."""
    k1: Any = rhs(t, x)
    k2: Any = rhs(t + h / 2, x + h / 2 * k1)
    k3: Any = rhs(t + h / 2, x + h / 2 * k2)
    k4: Any = rhs(t + h, x + h * k3)
    x_next: X = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x_next


def rk4_function(field: Callable[[ca.SX], ca.SX], n_dims: int, name: str) -> ca.Function:
    """``name: (x (d,1), h) -> x_next``, one RK4 step of the autonomous ``dx/dt = field(x)``."""
    x = ca.SX.sym("x", n_dims)
    h = ca.SX.sym("h")
    x_next = rk4_step(lambda _t, s: field(s), x, h)
    return ca.Function(name, [x, h], [x_next], ["x", "h"], ["x_next"])


def euler_function(field: Callable[[ca.SX], ca.SX], n_dims: int, name: str) -> ca.Function:
    """``name: (x (d,1), h) -> x_next``, one explicit Euler step ``x + h field(x)``."""
    x = ca.SX.sym("x", n_dims)
    h = ca.SX.sym("h")
    return ca.Function(name, [x, h], [x + h * field(x)], ["x", "h"], ["x_next"])


def step_function(field: Callable[[ca.SX], ca.SX], n_dims: int, name: str, method: str = "rk4") -> ca.Function:
    """The step Function of ``method`` (one of :data:`METHODS`)."""
    if method == "rk4":
        return rk4_function(field, n_dims, name)
    if method == "euler":
        return euler_function(field, n_dims, name)
    raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


#: Rollouts of at least this many steps in all (starts x steps) run a compiled step (see
#: :func:`compiled`); shorter ones are not worth the compiler's ~0.2 s, but they run it too once
#: it exists (a long check's later, shorter segments: the starts that settled drop out).
JIT_MIN_STEPS = 50_000
#: Where a compiled step comes from: ``fast(True)`` compiles it if need be (called when a rollout
#: is long enough to want it), ``fast(False)`` returns it only if it exists already, else None
#: (the caller keeps it, e.g. :class:`clfgmr.GuidanceModel` per step Function).
Compiler = Callable[[bool], "ca.Function | None"]


def compiled(step: ca.Function) -> ca.Function:
    """``step`` compiled to machine code by the system C compiler (:func:`clfgmr._jit.compiled`;
    3-4x faster per step, the same numbers), or ``step`` itself when there is no working compiler
    or ``$CLFGMR_JIT`` is ``0``."""
    if not _jit.enabled():
        return step
    x = [ca.SX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(step.n_in())]
    return _jit.compiled(ca.Function(f"{step.name()}_jit", x, step.call(x), step.name_in(), step.name_out()))


def _fast(step: ca.Function, fast: Compiler | None, total_steps: int) -> ca.Function:
    if fast is None:
        return step
    return fast(total_steps >= JIT_MIN_STEPS) or step


def _mapped(fn: ca.Function, m: int) -> ca.Function:
    n = min(threads(), m)
    return fn.map(m, "thread", n) if n > 1 else fn.map(m)


def rollout(step: ca.Function, starts: FloatArray, dt: float, n_steps: int, fast: Compiler | None = None) -> FloatArray:
    """``n_steps`` steps of ``step`` (from :func:`rk4_function`) from each row of ``starts``
    (m, d), evaluated as one mapped CasADi call on :func:`clfgmr._threads.threads` threads; with ``fast``, its
    compiled form when there are at least :data:`JIT_MIN_STEPS` steps in all or it is compiled
    already (the same numbers either way). Returns
    (m, n_steps + 1, d)."""
    m, d = starts.shape
    out = np.zeros((m, n_steps + 1, d))
    out[:, 0] = starts
    if n_steps and m:
        many = _mapped(_fast(step, fast, m * n_steps).mapaccum(n_steps), m)
        traj = np.array(many(ca.DM(np.ascontiguousarray(starts.T)), ca.DM.ones(1, n_steps * m) * dt))
        out[:, 1:] = traj.T.reshape(m, n_steps, d)
    return out


def advance(step: ca.Function, states: FloatArray, dt: float, n_steps: int, fast: Compiler | None = None) -> FloatArray:
    """The states (m, d) after ``n_steps`` steps of ``step`` from each row of ``states``: the same
    arithmetic as :func:`rollout` (equal to its last sample bit for bit) without storing the path
    (CasADi ``fold``), on :func:`clfgmr._threads.threads` threads."""
    m, d = states.shape
    if not n_steps or not m:
        return np.array(states, dtype=float, copy=True)
    many = _mapped(_fast(step, fast, m * n_steps).fold(n_steps), m)
    end = np.array(many(ca.DM(np.ascontiguousarray(states.T)), dt))
    return np.ascontiguousarray(end.T.reshape(m, d))
