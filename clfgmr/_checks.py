"""Small declarative validators: constraints written as data, one message format.

In the spirit of scikit-learn's ``_parameter_constraints`` (not its private module)::

    validate("rho0", 0.1, Interval(float, 0, 1, closed="neither"))
    validate("random_state", seed, Interval(int, None, None), None)   # None allowed
    validate("hessian", mode, Options(("gauss-newton", "exact")))

A value passes if it satisfies any of the constraints; otherwise ``ValueError`` names the
parameter, what it must be, and the offending value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ._typing import FloatArray

__all__ = ["Interval", "Options", "validate", "validate_fields", "is_integer", "is_real", "check_spd", "index_groups",
           "indices"]


def is_integer(value: Any) -> bool:
    """An ``int`` (or numpy integer), not a ``bool``."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value: Any) -> bool:
    """A finite real number (int or float, numpy included), not a ``bool``."""
    return (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, (bool, np.bool_))
        and math.isfinite(value)
    )


@dataclass(frozen=True)
class Interval:
    """Integers (``kind=int``) or finite reals (``kind=float``) between ``low`` and ``high``."""

    kind: type
    low: float | None
    high: float | None
    closed: Literal["both", "left", "right", "neither"] = "both"

    def accepts(self, value: Any) -> bool:
        if not (is_integer(value) if self.kind is int else is_real(value)):
            return False
        if self.low is not None:
            if value < self.low or (value == self.low and self.closed in ("right", "neither")):
                return False
        if self.high is not None:
            if value > self.high or (value == self.high and self.closed in ("left", "neither")):
                return False
        return True

    def __str__(self) -> str:
        what = "an integer" if self.kind is int else "a number"
        left, right = self.closed in ("both", "left"), self.closed in ("both", "right")
        if self.low is not None and self.high is not None:
            return f"{what} in {'[' if left else '('}{self.low:g}, {self.high:g}{']' if right else ')'}"
        if self.low is not None:
            return f"{what} {'>=' if left else '>'} {self.low:g}"
        if self.high is not None:
            return f"{what} {'<=' if right else '<'} {self.high:g}"
        return what


@dataclass(frozen=True)
class Options:
    """One of a fixed set of values (compared with ``==``; type must match for strings)."""

    values: tuple[Any, ...]

    def accepts(self, value: Any) -> bool:
        return any(type(value) is type(v) and value == v for v in self.values)

    def __str__(self) -> str:
        return "one of " + ", ".join(repr(v) for v in self.values)


Constraint = Interval | Options | type | None


def _accepts(constraint: Constraint, value: Any) -> bool:
    if constraint is None:
        return value is None
    if isinstance(constraint, type):
        return isinstance(value, constraint)
    return constraint.accepts(value)


def _describe(constraint: Constraint) -> str:
    if constraint is None:
        return "None"
    if isinstance(constraint, type):
        return "a bool" if constraint is bool else f"a {constraint.__name__}"
    return str(constraint)


def validate(name: str, value: Any, *constraints: Constraint) -> None:
    """Raise ``ValueError`` unless ``value`` satisfies one of ``constraints``."""
    if not any(_accepts(c, value) for c in constraints):
        wanted = " or ".join(_describe(c) for c in constraints)
        raise ValueError(f"{name} must be {wanted}, got {value!r}")


def validate_fields(obj: Any, constraints: Mapping[str, tuple[Constraint, ...]]) -> None:
    """:func:`validate` each attribute of ``obj`` named in ``constraints``."""
    for name, allowed in constraints.items():
        validate(name, getattr(obj, name), *allowed)


def index_groups(name: str, value: Any) -> tuple[tuple[int, ...], ...]:
    """``value`` as non-empty, non-overlapping groups of state component indices (integers >= 0);
    ``ValueError`` naming ``name`` and the value otherwise."""
    try:
        groups = [list(g) for g in value]
    except TypeError as err:
        raise ValueError(f"{name} must be groups of component indices, got {value!r}") from err
    flat = [i for g in groups for i in g]
    if not groups or any(not g for g in groups) or not all(is_integer(i) and i >= 0 for i in flat) \
            or len(set(flat)) != len(flat):
        raise ValueError(f"{name} must be non-empty, non-overlapping groups of integer indices >= 0, got {value!r}")
    return tuple(tuple(int(i) for i in g) for g in groups)


def indices(name: str, value: Any) -> tuple[int, ...]:
    """``value`` as distinct state component indices (integers >= 0), at least one."""
    try:
        items = list(value)
    except TypeError as err:
        raise ValueError(f"{name} must be component indices, got {value!r}") from err
    return index_groups(name, [items])[0]


def check_spd(name: str, matrix: Any) -> FloatArray:
    """The symmetric part of ``matrix`` after checking that it is square, finite, symmetric
    (to ``rtol=1e-10``, ``atol=1e-12 max(1, max|m|)``) and positive definite."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains NaN or inf")
    if not np.allclose(m, m.T, rtol=1e-10, atol=1e-12 * max(1.0, float(np.abs(m).max(initial=0.0)))):
        raise ValueError(f"{name} is not symmetric")
    sym: FloatArray = 0.5 * (m + m.T)
    if m.size and np.linalg.eigvalsh(sym).min() <= 0:
        raise ValueError(f"{name} is not positive definite")
    return sym
