"""The fitted guidance model: parameters, scaling, provenance, and named CasADi Functions.

Every public method takes and returns *physical* units (the units of the demonstrations); the
internal scaling (:class:`clfgmr.demos.Scaling`) is applied inside the CasADi expressions, so
that the Function returned by :meth:`GuidanceModel.casadi_function` (and the C generated from
it) is in physical units too.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .clf import energy, energy_gradient, sontag_control
from .demos import Scaling
from .gmr import GMMParameters, gmr_field

if TYPE_CHECKING:
    from .fit import FitOptions, FitResult, _Fitted

__all__ = ["GuidanceModel", "load_model"]

FloatArray = NDArray[np.float64]

FUNCTION_NAME = "clfgmr_guidance"
OUTPUT_NAMES = ("v", "v_gmr", "u", "V")


@dataclass(frozen=True, eq=False)
class GuidanceModel:
    """A learned, globally convergent guidance field ``f(x) = v_gmr(x) + u(x)``.

    Attributes (internal units unless said otherwise)
    ----------
    gmm : GMMParameters
        Joint GMM over ``[x, v]`` in internal units.
    p0 : (d, d);  p_asym : (L, d, d);  mu_asym : (L, d)
        WSAQF parameters in internal units.
    scaling : Scaling
        Physical <-> internal units.
    rho0 : float
    metadata : mapping
        Free-form provenance (state names, units, frame, CRS, target, fit options).
    fit_result : FitResult or None
        The fit record (kept in memory and in model files).
    """

    gmm: GMMParameters
    p0: FloatArray
    p_asym: FloatArray
    mu_asym: FloatArray
    scaling: Scaling
    rho0: float
    metadata: Mapping[str, Any] = field(default_factory=dict)
    fit_result: FitResult | None = None

    def __post_init__(self) -> None:
        d = self.gmm.n_dims
        p0 = np.asarray(self.p0, dtype=float)
        p_asym = np.asarray(self.p_asym, dtype=float).reshape(-1, d, d) if np.size(self.p_asym) else np.zeros((0, d, d))
        mu_asym = np.asarray(self.mu_asym, dtype=float).reshape(-1, d) if np.size(self.mu_asym) else np.zeros((0, d))
        if p0.shape != (d, d):
            raise ValueError(f"p0 must have shape ({d}, {d}), got {p0.shape}")
        if p_asym.shape[0] != mu_asym.shape[0]:
            raise ValueError(f"{p_asym.shape[0]} matrices P_l but {mu_asym.shape[0]} centres mu_l")
        if self.scaling.n_dims != d:
            raise ValueError(f"scaling has {self.scaling.n_dims} dimensions, the GMM {d}")
        for name, arr in (("p0", p0), ("p_asym", p_asym), ("mu_asym", mu_asym)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains NaN or inf")
        for name, mat in [("p0", p0)] + [(f"p_asym[{i}]", m) for i, m in enumerate(p_asym)]:
            if not np.allclose(mat, mat.T, rtol=1e-10, atol=1e-14):
                raise ValueError(f"{name} is not symmetric")
            if np.linalg.eigvalsh(mat).min() <= 0:
                raise ValueError(f"{name} is not positive definite")
        if not (isinstance(self.rho0, (int, float)) and 0 < self.rho0 < 1):
            raise ValueError(f"rho0 must be in (0, 1), got {self.rho0!r}")
        object.__setattr__(self, "p0", 0.5 * (p0 + p0.T))
        object.__setattr__(self, "p_asym", 0.5 * (p_asym + np.transpose(p_asym, (0, 2, 1))))
        object.__setattr__(self, "mu_asym", mu_asym)
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @classmethod
    def _from_fit(cls, fitted: _Fitted, result: FitResult, options: FitOptions) -> GuidanceModel:
        meta = {
            "fit_options": {
                "n_gaussians": options.n_gaussians,
                "n_asym": options.n_asym,
                "rho0": options.rho0,
                "random_state": options.random_state,
                "hessian": options.hessian,
                "axis_weights": options.axis_weights,
                "rest_at_target": options.rest_at_target,
            }
        }
        return cls(fitted.gmm, fitted.p0, fitted.p_asym, fitted.mu_asym, fitted.scaling, fitted.rho0, meta, result)

    # -- sizes --------------------------------------------------------------------------------
    @property
    def n_dims(self) -> int:
        return self.gmm.n_dims

    @property
    def n_gaussians(self) -> int:
        return self.gmm.n_components

    @property
    def n_asym(self) -> int:
        return int(self.p_asym.shape[0])

    # -- symbolic -----------------------------------------------------------------------------
    def expressions(self, x: ca.SX | ca.MX) -> dict[str, ca.SX | ca.MX]:
        """Symbolic (v, v_gmr, u, V) for physical states ``x`` of shape (d, n_points)."""
        s = self.scaling
        d, n = x.shape
        inv_pos = ca.DM(1 / s.position_scale)
        vel = ca.DM(s.velocity_scale)
        xi = x * ca.repmat(inv_pos, 1, n)
        reg = self.gmm.to_regression()
        v_hat = gmr_field(
            xi,
            ca.DM(reg.priors),
            [ca.DM(m) for m in reg.mu_x],
            [ca.DM(w) for w in reg.precision_chol],
            [ca.DM(a) for a in reg.gains],
            [ca.DM(c) for c in reg.offsets],
        )
        p0 = ca.DM(self.p0)
        ps = [ca.DM(p) for p in self.p_asym]
        mus = [ca.DM(m) for m in self.mu_asym]
        grad = energy_gradient(xi, p0, ps, mus)
        u = sontag_control(v_hat, grad, self.rho0)
        scale = ca.repmat(vel, 1, n)
        return {
            "v": (v_hat + u) * scale,
            "v_gmr": v_hat * scale,
            "u": u * scale,
            "V": energy(xi, p0, ps, mus),
        }

    @cached_property
    def _function(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_dims)
        e = self.expressions(x)
        return ca.Function(FUNCTION_NAME, [x], [e[k] for k in OUTPUT_NAMES], ["x"], list(OUTPUT_NAMES))

    def casadi_function(self) -> ca.Function:
        """``clfgmr_guidance: x (d,1) -> (v, v_gmr, u, V)`` in physical units.

        A plain CasADi Function with the parameters embedded: call it on numbers, on ``SX`` or
        ``MX`` symbols (e.g. inside your own optimal-control problem), ``map`` it, or generate
        C from it.
        """
        return self._function

    # -- numeric ------------------------------------------------------------------------------
    def _evaluate(self, states: ArrayLike) -> dict[str, FloatArray]:
        x = np.asarray(states, dtype=float)
        single = x.ndim == 1
        x2 = x.reshape(1, -1) if single else x
        if x2.ndim != 2 or x2.shape[1] != self.n_dims:
            raise ValueError(f"states must have shape (n, {self.n_dims}) or ({self.n_dims},), got {x.shape}")
        if x2.shape[0] == 0:
            empty = np.zeros((0, self.n_dims))
            return {"v": empty, "v_gmr": empty, "u": empty, "V": np.zeros(0)}
        fn = self._function.map(x2.shape[0])
        out = fn(ca.DM(np.ascontiguousarray(x2.T)))
        res = {k: np.array(o).T for k, o in zip(OUTPUT_NAMES, out)}
        res["V"] = res["V"].reshape(-1)
        if single:
            res = {k: v[0] for k, v in res.items()}
        return res

    def velocity(self, states: ArrayLike) -> FloatArray:
        """Closed-loop guidance ``f = v_gmr + u``. states (n, d) -> (n, d), physical units."""
        return self._evaluate(states)["v"]

    def gmr_velocity(self, states: ArrayLike) -> FloatArray:
        """The learned GMR field alone, (n, d) -> (n, d)."""
        return self._evaluate(states)["v_gmr"]

    def control(self, states: ArrayLike) -> FloatArray:
        """Sontag's correction ``u``, (n, d) -> (n, d)."""
        return self._evaluate(states)["u"]

    def energy(self, states: ArrayLike) -> FloatArray:
        """Lyapunov function ``V`` (dimensionless), (n, d) -> (n,)."""
        return self._evaluate(states)["V"]

    def gmm_parameters(self) -> GMMParameters:
        """The joint GMM over ``[x, v]`` in *physical* units (e.g. for the ``gmr`` package)."""
        return self.gmm.transformed(self.scaling.position_scale, self.scaling.velocity_scale)

    @cached_property
    def _rk4(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_dims)
        h = ca.SX.sym("h")
        f = self._function
        k1 = f(x)[0]
        k2 = f(x + h / 2 * k1)[0]
        k3 = f(x + h / 2 * k2)[0]
        k4 = f(x + h * k3)[0]
        return ca.Function("clfgmr_rk4", [x, h], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "h"], ["x_next"])

    def rollout(self, x0: ArrayLike, dt: float, n_steps: int, *, field: str = "closed-loop") -> FloatArray:
        """Integrate the guidance field with classical RK4.

        Parameters
        ----------
        x0 : (d,) or (m, d)
            Start state(s), physical units.
        dt : float
            Step in seconds (> 0).
        n_steps : int
        field : {"closed-loop", "gmr"}
            Integrate ``f = v_gmr + u`` (default) or the GMR field alone.

        Returns
        -------
        ndarray, (n_steps + 1, d) or (m, n_steps + 1, d)
        """
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
            raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
        x = np.asarray(x0, dtype=float)
        single = x.ndim == 1
        starts = x.reshape(1, -1) if single else x
        if starts.ndim != 2 or starts.shape[1] != self.n_dims or not np.all(np.isfinite(starts)):
            raise ValueError(f"x0 must be finite with shape ({self.n_dims},) or (m, {self.n_dims}), got {x.shape}")
        if field == "closed-loop":
            step = self._rk4
        elif field == "gmr":
            step = self._rk4_gmr
        else:
            raise ValueError(f"field must be 'closed-loop' or 'gmr', got {field!r}")
        m = starts.shape[0]
        out = np.zeros((m, n_steps + 1, self.n_dims))
        out[:, 0] = starts
        if n_steps:
            many = step.mapaccum(n_steps).map(m)
            traj = np.array(many(ca.DM(np.ascontiguousarray(starts.T)), ca.DM.ones(1, n_steps * m) * dt))
            out[:, 1:] = traj.T.reshape(m, n_steps, self.n_dims)
        return out[0] if single else out

    @cached_property
    def _rk4_gmr(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_dims)
        h = ca.SX.sym("h")
        g = ca.Function("g", [x], [self.expressions(x)["v_gmr"]])
        k1 = g(x)
        k2 = g(x + h / 2 * k1)
        k3 = g(x + h / 2 * k2)
        k4 = g(x + h * k3)
        return ca.Function("clfgmr_rk4_gmr", [x, h], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "h"], ["x_next"])

    # -- persistence --------------------------------------------------------------------------
    def save(self, path: str, *, force: bool = False) -> None:
        """Write the model as JSON (schema-versioned, content-hashed). Refuses to overwrite
        an existing file unless ``force=True``."""
        from .io import save_model

        save_model(self, path, force=force)

    @property
    def content_hash(self) -> str:
        """sha256 of the model's canonical content (the hash stored in model files)."""
        from .io import model_hash

        return model_hash(self)


def load_model(path: str) -> GuidanceModel:
    """Read a model file written by :meth:`GuidanceModel.save` (validated; see :mod:`clfgmr.io`)."""
    from .io import load_model as _load

    return _load(path)
