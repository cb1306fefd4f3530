# CasADi's stubs resolve ca.sum1, ca.fabs, ca.repmat ... on untyped (Sym) arguments to their
# Sparsity overload, so every arithmetic operator on their results is reported; the symbolic
# expressions here are checked by the tests against closed forms instead.
# mypy: disable-error-code="operator"
"""Gaussian mixture warm start (scikit-learn) and the GMR velocity field, written once in CasADi.

Two equivalent descriptions of the same mixture are used:

* the *joint* form of the paper, a GMM over ``[x, v]`` with priors ``pi_k``, means
  ``mu_k = [mu_k^x, mu_k^v]`` and covariances ``Sigma_k`` (what model files store and what the
  ``gmr`` package takes), and
* the *regression* form that the field actually depends on::

      W_k   lower-triangular, positive diagonal, W_k^T W_k = (Sigma_k^x)^-1
      A_k = Sigma_k^vx (Sigma_k^x)^-1,     c_k = mu_k^v - A_k mu_k^x

  so that ``v_hat(x) = sum_k gamma_k(x) (A_k x + c_k)`` and
  ``log(pi_k N(x; mu_k^x, Sigma_k^x)) = log pi_k + sum_i log W_k,ii - |W_k (x - mu_k^x)|^2 / 2 + const``.

  The conditional covariance ``Sigma_k^v - A_k Sigma_k^xv`` does not enter ``v_hat``; it is carried
  along unchanged so that the joint form can be rebuilt. The fit works in this form: the field is
  linear in ``(A_k, c_k)``, and ``W_k`` stays triangular with a bounded diagonal, which keeps
  ``Sigma_k^x`` symmetric positive definite by construction.

Symbolic functions take states as a ``(n_dims, n_points)`` CasADi matrix, *one column per point*,
so the same expression serves one point (code generation) and all data at once (the fit).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ._checks import check_spd
from ._sym import Sym, larger
from ._typing import FloatArray

#: The floor of every exponent (see :func:`_shifted_exp`).
EXP_FLOOR = -500.0

__all__ = ["GMMParameters", "RegressionGMM", "fit_gmm", "gmr_field", "log_weights", "responsibilities", "coverage",
           "coverage_exponents", "shifted_exponents", "log_weight_constant", "expert_velocity", "piece_weights"]

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class GMMParameters:
    """Joint GMM over ``[x, v]``.

    Attributes
    ----------
    priors : ndarray, shape (K,)
    means : ndarray, shape (K, 2 d)
    covariances : ndarray, shape (K, 2 d, 2 d)
    """

    priors: FloatArray
    means: FloatArray
    covariances: FloatArray

    def __post_init__(self) -> None:
        priors = np.asarray(self.priors, dtype=float)
        means = np.asarray(self.means, dtype=float)
        covs = np.asarray(self.covariances, dtype=float)
        if priors.ndim != 1 or priors.size < 1:
            raise ValueError(f"priors must have shape (K,), got {priors.shape}")
        k = priors.size
        if means.ndim != 2 or means.shape[0] != k or means.shape[1] % 2:
            raise ValueError(f"means must have shape ({k}, 2d), got {means.shape}")
        if covs.shape != (k, means.shape[1], means.shape[1]):
            raise ValueError(f"covariances must have shape ({k}, {means.shape[1]}, {means.shape[1]}), got {covs.shape}")
        for name, arr in (("priors", priors), ("means", means), ("covariances", covs)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contain NaN or inf")
        if np.any(priors <= 0) or abs(priors.sum() - 1.0) > 1e-9:
            raise ValueError(f"priors must be > 0 and sum to 1, got {priors!r}")
        for i, c in enumerate(covs):
            check_spd(f"covariance {i}", c)
        object.__setattr__(self, "priors", priors)
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "covariances", covs)

    @property
    def n_components(self) -> int:
        return int(self.priors.size)

    @property
    def n_dims(self) -> int:
        """State dimension d (the GMM is over 2 d variables)."""
        return int(self.means.shape[1] // 2)

    def transformed(self, position_scale: FloatArray, velocity_scale: FloatArray) -> GMMParameters:
        """The same mixture in other units: ``x -> position_scale * x``, ``v -> velocity_scale * v``."""
        t = np.r_[position_scale, velocity_scale]
        return GMMParameters(self.priors, self.means * t, self.covariances * np.outer(t, t))

    def to_regression(self) -> RegressionGMM:
        d = self.n_dims
        w, a, c, cond = [], [], [], []
        for mu, sigma in zip(self.means, self.covariances):
            sxx, svx, svv = sigma[:d, :d], sigma[d:, :d], sigma[d:, d:]
            chol = np.linalg.cholesky(sxx)
            w_k = np.linalg.solve(chol, np.eye(d))
            w_k = np.tril(w_k)
            a_k = np.linalg.solve(sxx, svx.T).T
            w.append(w_k)
            a.append(a_k)
            c.append(mu[d:] - a_k @ mu[:d])
            cond_k = svv - a_k @ svx.T
            cond.append(0.5 * (cond_k + cond_k.T))
        return RegressionGMM(self.priors, self.means[:, :d].copy(), np.array(w), np.array(a), np.array(c), np.array(cond))


@dataclass(frozen=True)
class RegressionGMM:
    """The regression form of a GMM (see the module docstring).

    Attributes
    ----------
    priors : (K,);  mu_x : (K, d);  precision_chol : (K, d, d) lower triangular W_k;
    gains : (K, d, d) A_k;  offsets : (K, d) c_k;  conditional_cov : (K, d, d)
    """

    priors: FloatArray
    mu_x: FloatArray
    precision_chol: FloatArray
    gains: FloatArray
    offsets: FloatArray
    conditional_cov: FloatArray

    def to_joint(self) -> GMMParameters:
        k, d = self.mu_x.shape
        means = np.zeros((k, 2 * d))
        covs = np.zeros((k, 2 * d, 2 * d))
        for i in range(k):
            w = self.precision_chol[i]
            sxx = np.linalg.inv(w.T @ w)
            sxx = 0.5 * (sxx + sxx.T)
            a = self.gains[i]
            svx = a @ sxx
            svv = svx @ a.T + self.conditional_cov[i]
            means[i, :d] = self.mu_x[i]
            means[i, d:] = a @ self.mu_x[i] + self.offsets[i]
            covs[i] = np.block([[sxx, svx.T], [svx, 0.5 * (svv + svv.T)]])
        priors = np.asarray(self.priors, dtype=float)
        return GMMParameters(priors / priors.sum(), means, covs)


def fit_gmm(x: FloatArray, v: FloatArray, n_components: int, random_state: int | None, n_init: int = 1,
            init: GMMParameters | None = None) -> GMMParameters:
    """EM warm start: scikit-learn ``GaussianMixture`` (full covariances) on ``[x, v]``.

    Parameters
    ----------
    x, v : ndarray, shape (n_samples, d)
        Positions and velocities, internal units.
    n_init : int
        EM runs from as many k-means initialisations; the one of highest likelihood is kept.
    init : GMMParameters or None
        Start EM from this mixture instead (``n_init`` and ``random_state`` are then unused:
        EM from a given start is deterministic).
    """
    from sklearn.mixture import GaussianMixture  # deferred: scikit-learn takes ~1 s to import

    data = np.hstack([x, v])
    if data.shape[0] < n_components:
        raise ValueError(f"{data.shape[0]} samples cannot support {n_components} Gaussians")
    start: dict[str, Any] = {}
    if init is not None:
        if init.priors.size != n_components or init.means.shape[1] != data.shape[1]:
            raise ValueError(f"the initial mixture has {init.priors.size} components of dimension "
                             f"{init.means.shape[1]}; expected {n_components} of {data.shape[1]}")
        start = {"weights_init": init.priors, "means_init": init.means,
                 "precisions_init": np.array([np.linalg.inv(c) for c in init.covariances])}
        n_init = 1
    gmm = GaussianMixture(
        n_components=n_components,
        covariance_type="full",
        random_state=random_state,
        reg_covar=1e-6,
        n_init=n_init,
        max_iter=500,
        **start,
    )
    gmm.fit(data)
    priors = gmm.weights_ / gmm.weights_.sum()
    covs = 0.5 * (gmm.covariances_ + np.transpose(gmm.covariances_, (0, 2, 1)))
    return GMMParameters(priors, gmm.means_, covs)


# --- symbolic field ---------------------------------------------------------------------------


def log_weights(x: Sym, priors: Sym, mu_x: list[Sym], precision_chol: list[Sym]) -> Sym:
    """``log(pi_k N(x; mu_k^x, Sigma_k^x))`` for every component, shape (K, n_points).

    Parameters
    ----------
    x : (d, n_points) states (one column per point)
    priors : (K, 1) priors (need not be normalised; only ratios matter)
    mu_x : K entries of (d, 1)
    precision_chol : K entries of (d, d) lower-triangular W_k
    """
    n = x.shape[1]
    rows = []
    for k, (mu, w) in enumerate(zip(mu_x, precision_chol)):
        z = ca.mtimes(w, x - ca.repmat(mu, 1, n))
        rows.append(log_weight_constant(priors[k], w) - 0.5 * ca.sum1(z * z))
    return ca.vertcat(*rows)


def log_weight_constant(prior: Sym, w: Sym) -> Sym:
    """``log pi_k + sum_i log W_k,ii - d/2 log(2 pi)``, the part of :func:`log_weights` that does
    not depend on ``x`` (with numbers: a ``DM``, the very value the expression folds to; the
    exported C's tables take it from here, :class:`clfgmr._cgated.GateTables`)."""
    return ca.log(prior) + ca.sum1(ca.log(ca.diag(w))) - 0.5 * w.shape[0] * _LOG_2PI


def _shifted_exp(x: Sym, priors: Sym, mu_x: list[Sym], precision_chol: list[Sym]) -> Sym:
    """``exp(log w_k - max_j log w_j)``, shape (K, n_points): in (0, 1], the largest is 1.

    The exponent is floored at -500: e^-500 ~ 7e-218 is negligible next to the largest term (1),
    and it keeps libm's ``exp`` on its fast path (arguments below about -512 take a slow path in
    glibc; a fitted 3-D, K=12 model evaluated in C went from 192 to 151 ns per call with it).

    """
    return ca.exp(shifted_exponents(x, priors, mu_x, precision_chol))


def shifted_exponents(x: Sym, priors: Sym, mu_x: list[Sym], precision_chol: list[Sym]) -> Sym:
    """``max(log w_k - max_j log w_j, EXP_FLOOR)``, shape (K, n_points): the exponents of
    :func:`_shifted_exp` (the exported C evaluates them apart, :mod:`clfgmr.codegen`)."""
    lw = log_weights(x, priors, mu_x, precision_chol)
    k = lw.shape[0]
    top = lw[0, :]
    for i in range(1, k):
        top = larger(top, lw[i, :])
    return larger(lw - ca.repmat(top, k, 1), EXP_FLOOR)


def responsibilities(x: Sym, priors: Sym, mu_x: list[Sym], precision_chol: list[Sym]) -> Sym:
    """gamma_k(x), shape (K, n_points), by log-sum-exp (no underflow far from every Gaussian)."""
    e = _shifted_exp(x, priors, mu_x, precision_chol)
    return e * ca.repmat(1 / ca.sum1(e), e.shape[0], 1)


def coverage(x: Sym, mu_x: list[Sym], precision_chol: list[Sym]) -> Sym:
    """How close ``x`` is to the mixture's Gaussians, ``psi(x) = 1 - prod_k (1 - g_k(x))`` with
    ``g_k = exp(-|W_k (x - mu_k^x)|^2 / 2)``, shape (1, n_points), in ``[0, 1]``: 1 at a
    Gaussian's centre, 0.39 at one standard deviation (Mahalanobis) from a lone Gaussian, 0.011
    at three (the priors do not enter: a thin Gaussian covers its samples as much as a wide
    one). The exponent is floored as in :func:`responsibilities` (glibc's fast ``exp`` path).
    """
    q = coverage_exponents(x, mu_x, precision_chol)
    out: Any = 1
    for k in range(len(mu_x)):
        out = out * (1 - ca.exp(q[k, :]))
    return 1 - out


def coverage_exponents(x: Sym, mu_x: list[Sym], precision_chol: list[Sym]) -> Sym:
    """``max(-|W_k (x - mu_k^x)|^2 / 2, EXP_FLOOR)`` for every component, shape (K, n_points):
    the exponents of :func:`coverage` (the exported C evaluates them apart, :mod:`clfgmr.codegen`)."""
    n = x.shape[1]
    rows = []
    for mu, w in zip(mu_x, precision_chol):
        z = ca.mtimes(w, x - ca.repmat(mu, 1, n))
        rows.append(larger(-0.5 * ca.sum1(z * z), EXP_FLOOR))
    return ca.vertcat(*rows)


def expert_velocity(x: Sym, gain: Sym, offset: Sym) -> Sym:
    """One expert's velocity ``A_k x + c_k``, shape (d, n_points) (:func:`gmr_field`'s terms)."""
    return ca.mtimes(gain, x) + ca.repmat(offset, 1, x.shape[1])


def gmr_field(
    x: Sym,
    priors: Sym,
    mu_x: list[Sym],
    precision_chol: list[Sym],
    gains: list[Sym],
    offsets: list[Sym],
) -> Sym:
    """GMR velocity ``v_hat(x) = sum_k gamma_k(x) (A_k x + c_k)``, shape (d, n_points).

    Evaluated as ``sum_k e_k (A_k x + c_k) / sum_k e_k`` with the shifted exponentials ``e_k``
    (normalising once per point instead of once per component).
    """
    d = x.shape[0]
    e = _shifted_exp(x, priors, mu_x, precision_chol)
    out = 0
    for k, (a, c) in enumerate(zip(gains, offsets)):
        out = out + ca.repmat(e[k, :], d, 1) * expert_velocity(x, a, c)
    return out * ca.repmat(1 / ca.sum1(e), d, 1)


def piece_weights(xe: Sym, xn: Sym, points: Sequence[tuple[float, float]], length: float) -> tuple[Sym, Sym]:
    """Softmax numerators of pieces at plane ``points`` (metres) with reach ``length`` at plane
    points ``(xe, xn)`` (rows (1, n)): ``e_j = exp(max(q_j - max_i q_i, EXP_FLOOR))`` with
    ``q_j = -|x - p_j|^2 / (2 length^2)`` (the largest is 1), and ``max_i q_i``. The corridor
    :class:`clfgmr.field.Pull` and the no-go :class:`clfgmr.modulation.Modulation`'s corridor reference build their weights
    here, so that the same pieces give the very same expressions and a Function with
    common-subexpression elimination (:data:`FUNCTION_OPTIONS`) computes them once."""
    k = len(points)
    q = ca.vertcat(*[-((xe - p[0]) ** 2 + (xn - p[1]) ** 2) / (2 * length**2) for p in points])
    top = q[0, :]
    for r in range(1, k):
        top = larger(top, q[r, :])
    return ca.exp(larger(q - ca.repmat(top, k, 1), EXP_FLOOR)), top
