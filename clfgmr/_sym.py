"""Three symbolic primitives shared by the GMR field and the Lyapunov controller, and the options
of the CasADi Functions that evaluate and export a model.

None of them is written with ``fmax`` on purpose: C compilers inline ``fabs`` (one bit mask) and
a comparison with two selects, but must call ``fmax`` from libm (its NaN rules forbid the
``maxsd`` instruction), and the exported C of a 3-D, K=12 model takes a max ~15 times per
evaluation.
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
    e.g. a normalising scale)."""
    return 0.5 * (a + b + ca.fabs(a - b))


def larger(a: Sym, b: Sym) -> Sym:
    """``max(a, b)`` exactly: ``a`` where ``a > b``, else ``b`` (so ``b`` where either is NaN,
    the C expression ``a > b ? a : b``). CasADi writes it inline as a comparison, two selects
    and an exact addition of 0, which turns a chosen -0.0 into +0.0: the one difference from the
    C expression, the sign of a zero (a floored exponent of -0.0 at a Gaussian's centre; its
    ``exp`` is 1 either way).

    Used for the log-sum-exps' shifts and floors (:mod:`clfgmr.gmr`): being exact, a maximum over
    many values does not depend on the order in which they are taken, so the exported C takes it
    as a tree that compilers vectorise (:func:`clfgmr._cgated.gate_source`) where
    :func:`maximum`'s running form is a chain of dependent roundings, and it is still the model's
    value bit for bit."""
    return ca.if_else(a > b, a, b)

