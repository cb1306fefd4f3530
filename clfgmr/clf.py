# CasADi's stubs resolve ca.sum1, ca.fabs, ca.repmat ... on untyped (Sym) arguments to their
# Sparsity overload, so every arithmetic operator on their results is reported; the symbolic
# expressions here are checked by the tests against closed forms instead.
# mypy: disable-error-code="operator"
"""The WSAQF control Lyapunov function, its gradient and Sontag's controller, in CasADi.

States are ``(n_dims, n_points)`` CasADi matrices, one column per point (see :mod:`clfgmr.gmr`).

Energy (paper eq. V1)::

    V(x) = x^T P_0 x + sum_l max(sigma_l(x), 0)^2,     sigma_l(x) = x^T P_l (x - mu_l)

Gradient (paper eq. Vnabla, with symmetric P_l)::

    grad V(x) = 2 P_0 x + sum_l 2 max(sigma_l, 0) P_l (2 x - mu_l)

Sontag's controller (paper eq. uopt) with a = grad V . v_hat, b = grad V,
rho = rho_0 sqrt(a^2 + |b|^4)::

    u = -max(a + rho, 0) b / |b|^2

It is evaluated in the algebraically equal form ``u = -max(a_n + rho_n, 0) b_n`` with the unit
vector ``b_n = b/|b|``, ``a_n = b_n . v_hat`` and ``rho_n = rho_0 sqrt(a_n^2 + |b|^2)``, where
``b_n`` is computed after dividing ``b`` by its largest component.  That form never squares a
tiny ``|b|`` into a division, so ``u`` is finite for |x| down to the smallest subnormal double,
and ``u(0) = 0`` exactly.  Every guarded division uses the ``y + (y == 0)`` substitution so
that the *derivatives* (needed by the fit) are finite at ``x = 0`` as well.

With this ``u`` the closed loop ``f = v_hat + u`` gives ``dV/dt = b . f = min(a, -rho) < 0`` for
every ``x != 0`` whatever the parameters: ``x^T grad V(x) > 0`` away from the origin for SPD
``P_l`` (Lemma 1 of Becerra-Mora & Acosta 2024), so ``b != 0`` there.
"""

from __future__ import annotations

import casadi as ca

from ._sym import Sym, maximum, positive_part

__all__ = ["energy", "energy_gradient", "energy_curvature", "sontag_control"]


def _sigma(x: Sym, p: Sym, mu: Sym) -> Sym:
    n = x.shape[1]
    return ca.sum1(x * ca.mtimes(p, x - ca.repmat(mu, 1, n)))


def energy(x: Sym, p0: Sym, p_asym: list[Sym], mu_asym: list[Sym]) -> Sym:
    """WSAQF energy V(x), shape (1, n_points).

    Parameters
    ----------
    x : (d, n_points)
    p0 : (d, d) symmetric positive definite
    p_asym : L entries of (d, d) symmetric positive definite P_l (L may be 0)
    mu_asym : L entries of (d, 1)
    """
    out = ca.sum1(x * ca.mtimes(p0, x))
    for p, mu in zip(p_asym, mu_asym):
        out = out + positive_part(_sigma(x, p, mu)) ** 2
    return out


def energy_gradient(x: Sym, p0: Sym, p_asym: list[Sym], mu_asym: list[Sym]) -> Sym:
    """Closed-form grad V(x) for symmetric P_l, shape (d, n_points)."""
    n = x.shape[1]
    d = x.shape[0]
    out = 2 * ca.mtimes(p0, x)
    for p, mu in zip(p_asym, mu_asym):
        active = positive_part(_sigma(x, p, mu))
        out = out + 2 * ca.repmat(active, d, 1) * ca.mtimes(p, 2 * x - ca.repmat(mu, 1, n))
    return out


def energy_curvature(x: Sym, v: Sym, p0: Sym, p_asym: list[Sym], mu_asym: list[Sym]) -> Sym:
    """A continuous upper bound of ``v^T hess V(x) v``, shape (1, n_points), for symmetric P_l::

        2 v^T P_0 v + sum_l [ 2 (v . P_l (2 x - mu_l))^2 + 4 max(sigma_l, 0) v^T P_l v ]

    The exact second derivative has ``2 [sigma_l > 0] (v . P_l (2x - mu_l))^2`` in place of the
    middle term, which jumps where ``sigma_l`` crosses 0; dropping the indicator (``<= 1``) keeps
    the bound continuous and equal to the exact value wherever every ``sigma_l > 0`` (and for
    ``L = 0``). It is what a step ``h`` of explicit Euler adds to V at second order:
    ``V(x + h v) = V(x) + h grad V . v + (h^2 / 2) v^T hess V v + O(h^3)``.
    """
    n = x.shape[1]
    out = 2 * ca.sum1(v * ca.mtimes(p0, v))
    for p, mu in zip(p_asym, mu_asym):
        sigma = positive_part(_sigma(x, p, mu))
        slope = ca.sum1(v * ca.mtimes(p, 2 * x - ca.repmat(mu, 1, n)))
        out = out + 2 * slope * slope + 4 * sigma * ca.sum1(v * ca.mtimes(p, v))
    return out


def _nonzero(y: Sym) -> Sym:
    """``y`` where ``y != 0``, else 1 (for guarded divisions; derivative unchanged elsewhere)."""
    return y + (y == 0)


def sontag_control(v_hat: Sym, grad: Sym, rho0: float | Sym, extra: Sym | None = None) -> Sym:
    """Sontag's universal formula ``u = -max(a + rho, 0) b / |b|^2``, shape (d, n_points).

    With ``extra = e(x) >= 0`` (shape (1, n_points)) the switch also asks for that much
    decrease: ``u = -max(a + e + rho, 0) b / |b|^2``, so that ``dV/dt = b . (v_hat + u) =
    min(a, -e - rho) < -e`` wherever ``b != 0`` (``e = lambda V`` gives an exponential rate, a
    disturbance margin adds to it, see :mod:`clfgmr.field`). ``e`` must vanish at the target
    faster than ``|b|`` (``e / |b| = O(|x|)``) for ``u`` to stay continuous there.

    Parameters
    ----------
    v_hat : (d, n_points) open-loop field (GMR)
    grad : (d, n_points) b = grad V
    rho0 : rho_0 > 0, a number or a (1, n_points) row (a gain that varies with the state)
    extra : (1, n_points) the extra decrease e(x) >= 0, optional
    """
    d = grad.shape[0]
    largest = ca.fabs(grad[0, :])
    for i in range(1, d):
        largest = maximum(largest, ca.fabs(grad[i, :]))
    b_scaled = grad / ca.repmat(_nonzero(largest), d, 1)  # not * (1/largest): that overflows for subnormal largest
    norm2_scaled = ca.sum1(b_scaled * b_scaled)  # in [1, d] when grad != 0, else 0
    b_unit = b_scaled * ca.repmat(1 / ca.sqrt(_nonzero(norm2_scaled)), d, 1)
    a_unit = ca.sum1(b_unit * v_hat)
    grad_norm2 = largest * largest * norm2_scaled
    s = a_unit * a_unit + grad_norm2
    rho_unit = rho0 * ca.sqrt(_nonzero(s)) * (s > 0)
    switch = a_unit + rho_unit
    if extra is not None:
        # |b|, with the square root guarded like b_unit's: at the target norm2_scaled is 0 for every
        # parameter value, and an unguarded sqrt would make the fit's derivatives inf * 0 = NaN there
        grad_norm = largest * ca.sqrt(_nonzero(norm2_scaled))
        switch = switch + extra / _nonzero(grad_norm)  # e / |b|: 0 at the target, where e = 0
    return -ca.repmat(positive_part(switch), d, 1) * b_unit
