# CasADi's stubs resolve ca.sum1, ca.mtimes ... on untyped (Sym) arguments to their Sparsity
# overload, so every arithmetic operator on their results is reported (as in clf.py); the
# expressions are checked by the tests against CasADi's own derivatives and finite differences.
# mypy: disable-error-code="operator"
"""The warp ``tau`` of the Lyapunov function ``V = W(tau(x))``: a diffeomorphism that fixes the target.

``W`` is the WSAQF of :mod:`clfgmr.clf`. Its level sets are ellipsoids bent by a few half-spaces,
which a demonstration that heads away from the target before it bends back must climb (LASA's
BendedLine, Leaf_1, Snake: 21-30 % of their samples climb the fitted WSAQF, and the closed loop,
which descends V, cuts their bends; docs/benchmarks.md, "Where the gap to GMR alone is"). Warping
the state first lets the level sets follow the demonstrations. ``tau = tau_n o ... o tau_1``,
each layer the identity plus a small smooth displacement::

    tau_i(y) = y + g_i(y),   g_i(y) = sum_j c_ij b_j(y),   b_j(y) = phi_j(y) - phi_j(0) psi(y),
    phi_j(y) = exp(-|y - m_j|^2 / (2 s^2)),   psi(y) = exp(-|y|^2 / (2 s^2))

with ``J`` fixed centres ``m_j`` (internal units; the fit takes k-means centres of the data),
one width ``s`` and coefficients ``c_ij`` (d-vectors). ``b_j(0) = 0``, and ``b_j`` vanishes far
from the centres and the target, so ``tau`` is the identity far away (subtracting the constant
``phi_j(0)`` instead left ``tau(x) = x - sum_j c_j phi_j(0)`` there, and a region far outside the
data where ``tau(x)`` nearly vanished: V almost 0 there, a trap for the closed loop, measured on
LASA's Saeghe). Since ``|grad b_j| <= (1 + phi_j(0)) e^(-1/2) / s``, ``g_i`` is Lipschitz with
constant ``L_i = e^(-1/2) / s sum_j (1 + phi_j(0)) |c_ij|``, and with every ``L_i < 1``:

* ``tau(0) = 0``;
* ``|tau_i(a) - tau_i(b)| >= (1 - L_i) |a - b|`` (injective, and ``|tau(x)| >= prod_i (1 - L_i) |x|``);
* ``D tau_i = I + D g_i`` with ``|D g_i| <= L_i < 1``: nonsingular; onto (``y = z - g_i(y)`` is a
  contraction in ``y``). So ``tau`` is a smooth diffeomorphism of the whole space.

Hence ``V = W o tau`` is positive definite and radially unbounded, and ``grad V(x) = D tau(x)^T
grad W(tau(x))`` vanishes only at ``x = 0`` (``grad W(y) = 0`` only at ``y = 0``): Sontag's
formula keeps ``dV/dt < 0`` off the target for every value of the parameters.

The fit never sees a constraint: its free numbers ``r_ij`` map to coefficients that meet the
bound (:func:`bounded_coefficients`), ``c_ij = kappa r_ij / ((1 + phi_j(0)) sqrt(1 + S_i^2))``,
``S_i = sum_j sqrt(|r_ij|^2 + EPS^2) >= sum_j |r_ij|``, ``kappa = LIPSCHITZ s e^(1/2)``: then
``L_i <= LIPSCHITZ S_i / sqrt(1 + S_i^2) < LIPSCHITZ`` for all ``r``, smoothly, and ``r = 0`` is
the identity. A model keeps the coefficients themselves and checks the bound when it is built
(:func:`lipschitz`).

States are ``(d, n_points)`` CasADi matrices, one column per point, as everywhere in the core.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ._sym import Sym
from ._typing import FloatArray

__all__ = ["Warp", "EnergyWarp", "WarpTrace", "LIPSCHITZ", "EPS", "at_target", "bounded_coefficients", "lipschitz", "trace",
           "pull_back", "push_forward"]

#: The bound on each layer's Lipschitz constant the parametrisation keeps (strictly below it).
LIPSCHITZ = 0.9
#: The smoothing of ``|r_ij|`` in :func:`bounded_coefficients` (the free numbers are O(1)).
EPS = 1e-3


@dataclass(frozen=True, eq=False)
class Warp:
    """The warp's pieces: ``centres`` (J, d) and ``width`` (numbers, internal units) and one
    ``(d, J)`` CasADi matrix of coefficients per layer (column ``j`` is ``c_ij``; symbols in the
    fit, numbers in a model)."""

    centres: FloatArray
    width: float
    coefficients: tuple[Sym, ...]

    @property
    def n_layers(self) -> int:
        return len(self.coefficients)


@dataclass(frozen=True, eq=False)
class EnergyWarp:
    """A model's warp, as numbers (internal units): ``centres`` (J, d), ``width`` s > 0 and
    ``coefficients`` (n, J, d), each layer's Lipschitz bound :func:`lipschitz` below 1 (checked
    here: it is what makes ``tau`` a diffeomorphism; a fit keeps it below :data:`LIPSCHITZ`)."""

    centres: FloatArray
    width: float
    coefficients: FloatArray

    def __post_init__(self) -> None:
        centres = np.array(self.centres, dtype=float)
        if centres.ndim != 2 or centres.shape[0] < 1 or not np.all(np.isfinite(centres)):
            raise ValueError(f"warp centres must be a finite (J, d) array with J >= 1, got shape {centres.shape}")
        width = float(self.width)
        if not (math.isfinite(width) and width > 0):
            raise ValueError(f"warp width must be a number > 0, got {self.width!r}")
        coefficients = np.array(self.coefficients, dtype=float)
        if coefficients.ndim != 3 or coefficients.shape[1:] != centres.shape or coefficients.shape[0] < 1:
            raise ValueError(f"warp coefficients must have shape (n >= 1, {centres.shape[0]}, {centres.shape[1]}), "
                             f"got {coefficients.shape}")
        if not np.all(np.isfinite(coefficients)):
            raise ValueError("warp coefficients contain NaN or inf")
        bounds = [lipschitz(c, width, centres) for c in coefficients]
        if max(bounds) >= 1:
            i = int(np.argmax(bounds))
            raise ValueError(f"warp layer {i} has Lipschitz bound {bounds[i]:.6g} >= 1: tau would not be invertible")
        centres.setflags(write=False)
        coefficients.setflags(write=False)
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "coefficients", coefficients)

    @property
    def n_layers(self) -> int:
        return int(self.coefficients.shape[0])

    def lipschitz_bounds(self) -> list[float]:
        """Each layer's :func:`lipschitz` bound ``L_i`` (all below 1)."""
        return [lipschitz(c, self.width, self.centres) for c in self.coefficients]

    def contraction(self) -> float:
        """``prod_i (1 - L_i)``: ``|tau(x)| >= contraction |x|`` (internal units)."""
        return float(np.prod([1.0 - b for b in self.lipschitz_bounds()]))

    def symbolic(self) -> Warp:
        """The :class:`Warp` of these numbers (for :class:`clfgmr.field.FieldParameters`)."""
        return Warp(self.centres, self.width, tuple(ca.DM(np.ascontiguousarray(c.T)) for c in self.coefficients))

    def to_dict(self) -> dict[str, Any]:
        """The model-file form (internal units)."""
        return {"width": self.width, "centres": self.centres.tolist(), "coefficients": self.coefficients.tolist()}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> EnergyWarp:
        unknown = sorted(set(doc) - {"width", "centres", "coefficients"})
        if unknown:
            raise ValueError(f"energy_warp: unknown key {unknown[0]!r}")
        return cls(np.array(doc["centres"], dtype=float), float(doc["width"]), np.array(doc["coefficients"], dtype=float))


@dataclass(frozen=True)
class WarpTrace:
    """What :func:`trace` keeps of one evaluation: each layer's input ``y_i`` (d, n), its extended
    bumps ``[phi_1 .. phi_J, psi]`` (J + 1, n), their differences ``y_i - m_j`` (J + 1 entries of
    (d, n), the last ``y_i``) and coefficients ``[c_1 .. c_J, c_0]`` (d, J + 1), and the output ``y`` (d, n)."""

    inputs: tuple[Sym, ...]
    bumps: tuple[Sym, ...]
    differences: tuple[tuple[Sym, ...], ...]
    coefficients: tuple[Sym, ...]
    y: Sym


def at_target(centres: FloatArray, width: float) -> FloatArray:
    """``phi_j(0) = exp(-|m_j|^2 / (2 s^2))`` of centres (J, d): (J,)."""
    c = np.asarray(centres, dtype=float)
    out: FloatArray = np.exp(-np.sum(c**2, axis=1) / (2 * width**2))
    return out


def bounded_coefficients(free: Sym, width: float, centres: FloatArray, limit: float = LIPSCHITZ) -> Sym:
    """The coefficients ``c_j = kappa r_j / ((1 + phi_j(0)) sqrt(1 + S^2))`` of one layer from its
    free numbers ``r`` (d, J) (module docstring, ``kappa = limit s e^(1/2)``): its Lipschitz
    constant stays below ``limit`` (in (0, 1); :data:`LIPSCHITZ` by default) for every ``r``."""
    if not 0 < limit < 1:
        raise ValueError(f"the warp's Lipschitz limit must be in (0, 1), got {limit!r}")
    kappa = limit * width * math.exp(0.5)
    total = ca.sum2(ca.sqrt(ca.sum1(free * free) + EPS**2))  # S, a scalar
    weights = ca.DM(1.0 / (1.0 + at_target(centres, width))).T  # (1, J)
    return kappa * free * ca.repmat(weights, free.shape[0], 1) / ca.sqrt(1 + total * total)


def lipschitz(coefficients: FloatArray, width: float, centres: FloatArray) -> float:
    """A layer's Lipschitz bound ``L = e^(-1/2) / s sum_j (1 + phi_j(0)) |c_j|`` for numbers
    ``coefficients`` (J, d) at ``centres`` (J, d)."""
    norms = np.linalg.norm(np.asarray(coefficients, dtype=float), axis=1)
    return float(np.sum((1.0 + at_target(centres, width)) * norms) * math.exp(-0.5) / width)


def _bumps(y: Sym, centres: FloatArray, width: float) -> tuple[Sym, Sym, tuple[Sym, ...]]:
    """``b_j(y)`` (J, n), and the extended bumps ``[phi_1 .. phi_J, psi](y)`` (J + 1, n) with their
    differences ``y - m_j`` (and ``y``) for the derivatives (``g = sum_j c_j phi_j + c_0 psi`` with
    ``c_0 = -sum_j phi_j(0) c_j``).

    Written as ``b_j(y) = phi_j(0) psi(y) expm1(m_j . y / s^2)`` (``phi_j(y) = phi_j(0) psi(y)
    exp(m_j . y / s^2)``): exactly 0 at ``y = 0`` (``expm1(0) = 0``), so ``tau(0) = 0`` to the bit
    wherever the model is evaluated, with one exponential per bump and one for ``psi``."""
    n = y.shape[1]
    zero = at_target(centres, width)
    psi = ca.exp(-ca.sum1(y * y) / (2 * width**2))
    moved, phi, diffs = [], [], []
    for m, p0 in zip(centres, zero):
        e = ca.expm1(ca.mtimes(ca.DM(m.reshape(1, -1) / width**2), y))
        scaled = float(p0) * psi
        moved.append(scaled * e)
        phi.append(scaled * (e + 1))
        diffs.append(y - ca.repmat(ca.DM(m.reshape(-1, 1)), 1, n))
    return ca.vertcat(*moved), ca.vertcat(*phi, psi), (*diffs, y)


def trace(x: Sym, warp: Warp) -> WarpTrace:
    """``y = tau(x)`` at states ``x`` (d, n), with what the derivatives need."""
    centres = np.asarray(warp.centres, dtype=float)
    zero = ca.DM(at_target(centres, warp.width).reshape(-1, 1))
    y = x
    inputs, bumps, differences, extended = [], [], [], []
    for c in warp.coefficients:
        moved, phi, diffs = _bumps(y, centres, warp.width)
        inputs.append(y)
        bumps.append(phi)
        differences.append(diffs)
        extended.append(ca.horzcat(c, -ca.mtimes(c, zero)))
        y = y + ca.mtimes(c, moved)
    return WarpTrace(tuple(inputs), tuple(bumps), tuple(differences), tuple(extended), y)


def pull_back(tr: WarpTrace, warp: Warp, w: Sym) -> Sym:
    """``D tau(x)^T w`` for a covector ``w`` (d, n) at ``tau(x)``: ``grad V = D tau^T grad W(tau(x))``.

    Layer by layer from the last, ``w <- w + D g_i^T w`` with ``D g_i^T w = -(1/s^2) sum_j phi_j
    (c_ij . w) (y_i - m_j)`` over the extended bumps (:class:`WarpTrace`)."""
    inv = 1.0 / warp.width**2
    for c, phi, diffs in zip(reversed(tr.coefficients), reversed(tr.bumps), reversed(tr.differences)):
        a = phi * ca.mtimes(c.T, w)  # (J, n): phi_j (c_j . w)
        d = w.shape[0]
        step = 0
        for j, dj in enumerate(diffs):
            step = step + ca.repmat(a[j, :], d, 1) * dj
        w = w - inv * step
    return w


def push_forward(tr: WarpTrace, warp: Warp, v: Sym) -> tuple[Sym, Sym]:
    """The first and second derivatives of ``t -> tau(x + t v)`` at ``t = 0``: ``(D tau v,
    D^2 tau [v, v])``, each (d, n).

    Per layer, with ``a_j = (y_i - m_j) . y'``: ``D g y' = -(1/s^2) sum_j c_ij phi_j a_j`` and
    ``D^2 g [y', y'] = sum_j c_ij phi_j (a_j^2 / s^4 - |y'|^2 / s^2)``; ``y'' <- y'' + D g y'' +
    D^2 g [y', y']``, then ``y' <- y' + D g y'``."""
    inv = 1.0 / warp.width**2
    first, second = v, ca.DM.zeros(v.shape[0], v.shape[1])
    for c, phi, diffs in zip(tr.coefficients, tr.bumps, tr.differences):
        a1 = ca.vertcat(*[ca.sum1(dj * first) for dj in diffs])  # (J, n)
        a2 = ca.vertcat(*[ca.sum1(dj * second) for dj in diffs])
        speed2 = ca.repmat(ca.sum1(first * first), a1.shape[0], 1)
        curved = ca.mtimes(c, phi * (inv * inv * a1 * a1 - inv * speed2))
        second = second - inv * ca.mtimes(c, phi * a2) + curved
        first = first - inv * ca.mtimes(c, phi * a1)
    return first, second
