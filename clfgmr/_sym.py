"""Two symbolic primitives shared by the GMR field and the Lyapunov controller, and the options
of the CasADi Functions that evaluate and export a model.

Both are written with ``fabs`` instead of ``fmax`` on purpose: C compilers inline ``fabs`` (one
bit mask) but must call ``fmax`` from libm (its NaN rules forbid the ``maxsd`` instruction), and
the exported C of a 3-D, K=12 model calls max ~15 times per evaluation.
"""

from __future__ import annotations

from typing import Any, TypeAlias

import casadi as ca

#: A CasADi matrix: symbolic (``MX``, ``SX``) or numeric (``DM``). To the type checker it is
#: ``Any`` on purpose: CasADi's stubs give ``MX``, ``SX`` and ``DM`` arithmetic operators that
#: accept only their own class, so no union describes functions written once for all three (mypy
#: would report every ``a + b``). Everything else in the package is checked strictly.
Sym: TypeAlias = Any

#: Options of every Function that evaluates or exports a model: common-subexpression elimination,
#: so that a sub-expression built twice the same way (the corridor pull's and the no-go
#: reference's piece weights, see :func:`clfgmr.gmr.piece_weights`) is computed once. It
#: changes no value: the same operations on the same operands, each done once.
FUNCTION_OPTIONS: dict[str, Any] = {"cse": True}


def positive_part(y: Sym) -> Sym:
    """``max(y, 0)``, exactly (``y + |y|`` is ``2y`` or ``0`` with no rounding)."""
    return 0.5 * (y + ca.fabs(y))


def maximum(a: Sym, b: Sym) -> Sym:
    """``max(a, b)`` to within one rounding (used where any value this close to the max serves,
    e.g. the shift of a log-sum-exp or a normalising scale)."""
    return 0.5 * (a + b + ca.fabs(a - b))

