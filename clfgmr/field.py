"""The closed loop, built once: ``(x, parameters) -> v_gmr, u, f = v_gmr + u, V``.

Both the fit (symbolic parameters, internal units) and the fitted model (numeric parameters)
build their field here, so the formula ``f = v_gmr + u`` with Sontag's ``u`` for the WSAQF
energy exists exactly once. States are ``(n_dims, n_points)`` CasADi matrices, one column per
point (see :mod:`clfgmr.gmr`).
"""

from __future__ import annotations

from dataclasses import dataclass

from ._sym import Sym
from .clf import energy, energy_gradient, sontag_control
from .gmr import gmr_field

__all__ = ["FieldParameters", "ClosedLoop", "closed_loop", "energy_of"]


@dataclass(frozen=True)
class FieldParameters:
    """The parameters the closed loop depends on, as CasADi matrices (symbols or numbers),
    internal units.

    Attributes
    ----------
    priors : (K, 1);  mu_x, offsets : K entries of (d, 1);  precision_chol, gains : K of (d, d)
        The GMR in regression form (see :mod:`clfgmr.gmr`).
    p0 : (d, d);  p_asym : L entries of (d, d);  mu_asym : L entries of (d, 1)
        The WSAQF energy (symmetric positive definite ``P``).
    """

    priors: Sym
    mu_x: list[Sym]
    precision_chol: list[Sym]
    gains: list[Sym]
    offsets: list[Sym]
    p0: Sym
    p_asym: list[Sym]
    mu_asym: list[Sym]

    def gmr(self, x: Sym) -> Sym:
        """The GMR field ``v_gmr(x)``, shape (d, n_points)."""
        return gmr_field(x, self.priors, self.mu_x, self.precision_chol, self.gains, self.offsets)


@dataclass(frozen=True)
class ClosedLoop:
    """``v_gmr``, Sontag's ``u``, the guidance ``f = v_gmr + u`` and ``grad V`` (all (d, n))."""

    v_gmr: Sym
    u: Sym
    f: Sym
    grad: Sym


def closed_loop(x: Sym, params: FieldParameters, rho0: float | Sym) -> ClosedLoop:
    """The closed loop at states ``x`` (d, n_points): ``dV/dt = grad V . f = min(a, -rho) < 0``
    for every ``x != 0``, whatever the parameters (see :mod:`clfgmr.clf`)."""
    v_gmr = params.gmr(x)
    grad = energy_gradient(x, params.p0, params.p_asym, params.mu_asym)
    u = sontag_control(v_gmr, grad, rho0)
    return ClosedLoop(v_gmr, u, v_gmr + u, grad)


def energy_of(x: Sym, params: FieldParameters) -> Sym:
    """The WSAQF energy ``V(x)``, shape (1, n_points)."""
    return energy(x, params.p0, params.p_asym, params.mu_asym)
