"""Packing of the model parameters into one decision vector (numeric and symbolic).

The decision vector of the fit holds, in internal units and in this order::

    priors (K) | mu_x (K d) | W_k lower triangles (K t) | A_k (K d d) | c_k (K d)
    | R_0 lower triangle (t) | R_l lower triangles (L t) | mu_l (L d) | r_i (n J d)

with ``t = d (d + 1) / 2``; ``r_i`` are the free numbers of the warp's ``n`` layers of ``J``
bumps (:func:`clfgmr.warp.bounded_coefficients`, ``J`` entries of ``d`` each; none without a
warp). ``W_k`` is the lower-triangular factor of the GMR precision (``W_k^T W_k =
(Sigma_k^x)^-1``) and ``R_l`` the Cholesky factor of ``P_l = R_l R_l^T``; their diagonal
entries carry positive lower bounds, which makes every ``Sigma_k^x`` and ``P_l`` symmetric
positive definite by construction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .._sym import Sym
from .._typing import BoolArray, FloatArray, IntArray
from ..field import FieldParameters
from ..gmr import responsibilities
from ..warp import LIPSCHITZ, Warp, bounded_coefficients

__all__ = ["Layout"]


@dataclass(frozen=True)
class Layout:
    """Sizes of the model (d, K, L), where each parameter block sits in the decision vector,
    and whether the field rests at the target by construction: by its offsets
    (``rest_at_target``, see :meth:`effective`) or by the local rest of radius ``rest_radius``
    (:func:`clfgmr.field.local_rest`, internal units; not both); the warp of the energy: its number
    of layers, its centres (J entries of d numbers, internal units) and width (:mod:`clfgmr.warp`)."""

    n_dims: int
    n_gaussians: int
    n_asym: int
    rest_at_target: bool = False
    p0_floor: float = 0.0
    rest_radius: float | None = None
    warp_layers: int = 0
    warp_centres: tuple[tuple[float, ...], ...] = ()
    warp_width: float = 0.3
    warp_lipschitz: float = LIPSCHITZ

    @property
    def n_centres(self) -> int:
        return len(self.warp_centres) if self.warp_layers else 0

    def p0(self, r0: Sym) -> Sym:
        """``P_0 = eps I + (1 - eps) R_0 R_0^T`` (``eps = p0_floor``; CasADi or numpy): with the fit's
        ``|R_0|_F^2 = d`` its trace is ``d`` and every eigenvalue is at least ``eps``."""
        eps = self.p0_floor
        if isinstance(r0, np.ndarray):
            return eps * np.eye(self.n_dims) + (1 - eps) * (r0 @ r0.T)
        prod = ca.mtimes(r0, r0.T)
        return prod if eps == 0 else eps * ca.DM.eye(self.n_dims) + (1 - eps) * prod

    @property
    def n_tri(self) -> int:
        return self.n_dims * (self.n_dims + 1) // 2

    def _sizes(self) -> list[tuple[str, int]]:
        d, k, l, t = self.n_dims, self.n_gaussians, self.n_asym, self.n_tri
        return [
            ("priors", k),
            ("mu_x", k * d),
            ("precision_chol", k * t),
            ("gains", k * d * d),
            ("offsets", k * d),
            ("p0_chol", t),
            ("p_chol", l * t),
            ("mu_asym", l * d),
            ("warp", self.warp_layers * self.n_centres * d),
        ]

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in self._sizes():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def size(self) -> int:
        return sum(s for _, s in self._sizes())

    @property
    def gmr_size(self) -> int:
        """Number of GMR parameters (the head of the vector; the CLF parameters follow)."""
        return int(self.slices()["p0_chol"].start)

    def block(self, name: str) -> IntArray:
        """Indices of one parameter block (e.g. ``"p0_chol"``)."""
        sl = self.slices()[name]
        return np.arange(sl.start, sl.stop)

    def tri_indices(self) -> tuple[IntArray, IntArray]:
        rows, cols = np.tril_indices(self.n_dims)
        return rows.astype(np.int64), cols.astype(np.int64)

    def diagonal_mask(self) -> BoolArray:
        """Boolean mask of the entries that are diagonals of a triangular factor."""
        rows, cols = self.tri_indices()
        diag = rows == cols
        mask = np.zeros(self.size, dtype=bool)
        sl = self.slices()
        mask[sl["precision_chol"]] = np.tile(diag, self.n_gaussians)
        mask[sl["p0_chol"]] = diag
        mask[sl["p_chol"]] = np.tile(diag, self.n_asym)
        return mask

    # -- numeric ------------------------------------------------------------------------------
    def pack(
        self,
        priors: FloatArray,
        mu_x: FloatArray,
        precision_chol: FloatArray,
        gains: FloatArray,
        offsets: FloatArray,
        p0_chol: FloatArray,
        p_chol: FloatArray,
        mu_asym: FloatArray,
        warp: FloatArray | None = None,
    ) -> FloatArray:
        rows, cols = self.tri_indices()
        parts = [
            np.ravel(priors),
            np.ravel(mu_x),
            np.concatenate([w[rows, cols] for w in precision_chol]) if len(precision_chol) else np.zeros(0),
            np.ravel(gains),
            np.ravel(offsets),
            np.asarray(p0_chol)[rows, cols],
            np.concatenate([r[rows, cols] for r in p_chol]) if len(p_chol) else np.zeros(0),
            np.ravel(mu_asym),
            np.zeros(self.slices()["warp"].stop - self.slices()["warp"].start) if warp is None else np.ravel(warp),
        ]
        out = np.concatenate(parts).astype(float)
        if out.size != self.size:
            raise ValueError(f"packed {out.size} values, layout needs {self.size}")
        return out

    def unpack(self, theta: FloatArray) -> dict[str, FloatArray]:
        d, k, l = self.n_dims, self.n_gaussians, self.n_asym
        sl = self.slices()
        theta = np.asarray(theta, dtype=float)

        def tri(values: FloatArray, count: int) -> FloatArray:
            out = np.zeros((count, d, d))
            rows, cols = self.tri_indices()
            for i in range(count):
                out[i][rows, cols] = values[i * self.n_tri : (i + 1) * self.n_tri]
            return out

        return {
            "priors": theta[sl["priors"]].copy(),
            "mu_x": theta[sl["mu_x"]].reshape(k, d),
            "precision_chol": tri(theta[sl["precision_chol"]], k),
            "gains": theta[sl["gains"]].reshape(k, d, d),
            "offsets": theta[sl["offsets"]].reshape(k, d),
            "p0_chol": tri(theta[sl["p0_chol"]], 1)[0],
            "p_chol": tri(theta[sl["p_chol"]], l),
            "mu_asym": theta[sl["mu_asym"]].reshape(l, d),
            "warp": theta[sl["warp"]].reshape(self.warp_layers, self.n_centres, d),
        }

    def warp_coefficients(self, theta: FloatArray) -> FloatArray:
        """The warp's coefficients ``c_ij`` (n, J, d) of a numeric ``theta`` (the numbers a model keeps)."""
        free = self.unpack(theta)["warp"]
        centres = np.array(self.warp_centres, dtype=float)
        out = [np.array(bounded_coefficients(ca.DM(r.T), self.warp_width, centres, self.warp_lipschitz)).T for r in free]
        return np.array(out).reshape(self.warp_layers, self.n_centres, self.n_dims)

    # -- symbolic -----------------------------------------------------------------------------
    @property
    def plain(self) -> Layout:
        """The same sizes without the rest parametrisation (the field of the effective vector)."""
        return dataclasses.replace(self, rest_at_target=False)

    def effective(self, theta: Sym) -> Sym:
        """The vector the field is built from: ``theta`` itself, or with ``rest_at_target`` its
        offsets replaced by their minimum-norm correction for the gating at the target,
        ``c_k' = c_k - gamma_k(0) r / |gamma(0)|^2`` with ``r = sum_j gamma_j(0) c_j``, so that
        ``v_gmr(0) = sum_k gamma_k(0) c_k' = 0`` for every value of the parameters (the map is
        idempotent: :func:`clfgmr.fit._nlp.project` applies it to the numbers the model keeps)."""
        if not self.rest_at_target:
            return theta
        sym = self.unpack_sym(theta)
        zero = ca.DM.zeros(self.n_dims, 1)
        gamma = responsibilities(zero, sym["priors"], sym["mu_x"], sym["precision_chol"])  # (K, 1)
        at_target = sum(gamma[k] * c for k, c in enumerate(sym["offsets"]))
        norm2 = ca.sumsqr(gamma)
        offsets = [c - at_target * (gamma[k] / norm2) for k, c in enumerate(sym["offsets"])]
        sl = self.slices()["offsets"]
        return ca.vertcat(theta[: sl.start], *offsets, theta[sl.stop :])

    def field_parameters(self, theta: Sym) -> FieldParameters:
        """The closed loop's parameters as symbolic views of ``theta`` (``P_l = R_l R_l^T``),
        through :meth:`effective`."""
        sym = self.unpack_sym(self.effective(theta))
        r0 = sym["p0_chol"]
        return FieldParameters(
            priors=sym["priors"],
            mu_x=sym["mu_x"],
            precision_chol=sym["precision_chol"],
            gains=sym["gains"],
            offsets=sym["offsets"],
            p0=self.p0(r0),
            p_asym=[ca.mtimes(r, r.T) for r in sym["p_chol"]],
            mu_asym=sym["mu_asym"],
            rest_radius=self.rest_radius,
            warp=self._warp(sym["warp"]),
        )

    def _warp(self, free: list[Sym]) -> Warp | None:
        if not self.warp_layers:
            return None
        centres = np.array(self.warp_centres, dtype=float)
        return Warp(centres, self.warp_width, tuple(bounded_coefficients(r, self.warp_width, centres, self.warp_lipschitz) for r in free))

    def unpack_sym(self, theta: Sym) -> dict[str, Any]:
        """Symbolic views: lists of (d, d) / (d, 1) matrices of theta's type, MX or SX (row-major like numpy)."""
        d, k, l, t = self.n_dims, self.n_gaussians, self.n_asym, self.n_tri
        sl = self.slices()
        rows, cols = self.tri_indices()

        def block(name: str, i: int, size: int) -> Sym:
            start = sl[name].start + i * size
            return theta[start : start + size]

        def tri(name: str, i: int) -> Sym:
            v = block(name, i, t)
            entries = [[type(theta)(0) for _ in range(d)] for _ in range(d)]
            for j, (r, c) in enumerate(zip(rows, cols)):
                entries[r][c] = v[j]
            return ca.vertcat(*[ca.horzcat(*row) for row in entries])

        def square(name: str, i: int) -> Sym:
            # numpy row-major order: reshape(d, d) of the block
            return ca.reshape(block(name, i, d * d), d, d).T

        return {
            "priors": theta[sl["priors"]],
            "mu_x": [block("mu_x", i, d) for i in range(k)],
            "precision_chol": [tri("precision_chol", i) for i in range(k)],
            "gains": [square("gains", i) for i in range(k)],
            "offsets": [block("offsets", i, d) for i in range(k)],
            "p0_chol": tri("p0_chol", 0),
            "p_chol": [tri("p_chol", i) for i in range(l)],
            "mu_asym": [block("mu_asym", i, d) for i in range(l)],
            "warp": [ca.reshape(block("warp", i, self.n_centres * d), d, self.n_centres) for i in range(self.warp_layers)],
        }
