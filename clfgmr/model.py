"""The fitted guidance model: parameters, scaling, state description, fit record, CasADi Functions.

Every public method takes and returns *physical* units (the units of the demonstrations); the
internal scaling (:class:`clfgmr.demos.Scaling`) is applied inside the CasADi expressions, so
that the Function returned by :meth:`GuidanceModel.casadi_function` (and the C generated from
it) is in physical units too. Model files: :mod:`clfgmr.modelfile`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ._checks import Interval, Options, check_spd, is_integer, validate
from ._sym import FUNCTION_OPTIONS, Sym
from ._typing import FloatArray
from .demos import Scaling
from .field import RHO0_DATA_RULES, FieldParameters, LoopSettings, closed_loop
from .gmr import GMMParameters, responsibilities
from .integrate import METHODS, advance, compiled, rollout, step_function
from .result import FitResult, StageResult
from .state import StateSpace
from .terms import ControlStep, CorridorPull, DisturbanceMargin, NoGoModulation, SpeedEnvelope, loop_settings
from .warp import EnergyWarp

__all__ = ["GuidanceModel", "SpeedEnvelope", "DisturbanceMargin", "CorridorPull", "ControlStep", "NoGoModulation", "FitResult",
           "StageResult", "FIELDS", "STATE_KEYS", "loop_settings"]

FUNCTION_NAME = "clfgmr_guidance"
OUTPUT_NAMES = ("v", "v_gmr", "u", "V")
#: The fields a model can integrate: the closed loop ``f = v_gmr + u`` or the GMR alone.
FIELDS = ("closed-loop", "gmr")
#: Metadata keys that model files use for the state description (give it as ``state=``).
STATE_KEYS = ("state", "state_names", "state_units", "frame")


#: Most numbers one :meth:`GuidanceModel.rollout` call returns (8 bytes each).
MAX_ROLLOUT_VALUES = 250_000_000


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
        Free-form provenance (fit options, preprocessing, source files).
    fit_result : FitResult or None
        The fit record (kept in memory and in model files).
    state : StateSpace
        What each state component is (default: :meth:`StateSpace.generic`).
    decay_rate : float or None
        ``lambda`` (1/s): the closed loop guarantees ``dV/dt < -lambda V`` (None: the sign only).
    envelope : SpeedEnvelope or None
        Speed limits per component group, met everywhere by a smooth positive factor.
    margin : DisturbanceMargin or None
        Robustness to a current on some components.
    pull : CorridorPull or None
        A pull back to the demonstrated corridor, added to the GMR before Sontag's formula.
    rest_at_target : bool
        The field rests at the target: the regression offsets the model evaluates are the
        minimum-norm correction of the stored ones for the gating at the target (the fit's
        ``rest_at_target`` parametrisation, applied again to the numbers), so ``v_gmr(0) = 0`` to
        rounding however ill-conditioned the stored covariances are (the joint form's round trip
        to regression form alone loses up to ~1e-6 of the field there).
    rest_radius : float or None
        The local rest's radius ``r`` (internal units; None: none): the closed loop starts from
        ``v_gmr(x) - exp(-|x|^2 / (2 r^2)) v_gmr(0)`` (:func:`clfgmr.field.local_rest`), offsets uncorrected.
    rho0_data : float or None
        Sontag's gain on the data, ``0 < rho0_data <= rho0``: the gain is ``rho0 - (rho0 -
        rho0_data) psi(x) w(x)``, ``psi`` the coverage of the Gaussians (:func:`clfgmr.gmr.coverage`)
        and ``w`` the :func:`clfgmr.field.descent_weight` of the nominal field, so the
        correction is weaker where the GMR is the demonstrations' field and goes down V (None:
        ``rho0`` everywhere, the paper's).
    rho0_data_rule : {"climb", "coverage"}
        ``"climb"`` (default): as above; ``"coverage"``: ``w = 1``, the rule of model files
        written before ``"climb"`` (they load with it and evaluate as they were fitted).
    control_step : ControlStep or None
        The fixed step the law will be run at: the decrease also beats that step's second-order
        growth of V along the nominal field (:class:`clfgmr.field.StepGuard`; None: no such term).
    no_go : NoGoModulation or None
        No-go zones the guidance keeps out of: near them the plane part of ``f`` is turned away
        from them (:class:`clfgmr.terms.NoGoModulation`; there ``dV/dt < 0`` is not guaranteed).
    warp : EnergyWarp or None
        The warp ``tau`` of the energy, ``V = W(tau(x))`` with ``W`` the WSAQF of ``p0, p_asym,
        mu_asym`` (:mod:`clfgmr.warp`; None: ``V = W``).
    """

    gmm: GMMParameters
    p0: FloatArray
    p_asym: FloatArray
    mu_asym: FloatArray
    scaling: Scaling
    rho0: float
    metadata: Mapping[str, Any] = field(default_factory=dict)
    fit_result: FitResult | None = None
    state: StateSpace = field(default=None, kw_only=True)  # type: ignore[assignment]
    #: decay rate lambda of V in 1/s (dV/dt < -lambda V; None: the sign only)
    decay_rate: float | None = field(default=None, kw_only=True)
    envelope: SpeedEnvelope | None = field(default=None, kw_only=True)
    margin: DisturbanceMargin | None = field(default=None, kw_only=True)
    rest_at_target: bool = field(default=False, kw_only=True)
    rest_radius: float | None = field(default=None, kw_only=True)
    #: Sontag's gain on the data (rho0 away from it; None: rho0 everywhere), see clfgmr.field
    rho0_data: float | None = field(default=None, kw_only=True)
    rho0_data_rule: str = field(default="climb", kw_only=True)
    #: the pull back to the demonstrated corridor (None: none), see clfgmr.terms.CorridorPull
    pull: CorridorPull | None = field(default=None, kw_only=True)
    #: the step the law will be run at (None: none), see clfgmr.terms.ControlStep
    control_step: ControlStep | None = field(default=None, kw_only=True)
    #: no-go zones the field keeps out of (None: none), see clfgmr.terms.NoGoModulation
    no_go: NoGoModulation | None = field(default=None, kw_only=True)
    #: the warp of the energy, V = W(tau(x)) (None: V = W), see clfgmr.warp
    warp: EnergyWarp | None = field(default=None, kw_only=True)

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
        if not np.all(np.isfinite(mu_asym)):
            raise ValueError("mu_asym contains NaN or inf")
        p0 = check_spd("p0", p0)
        p_asym = np.array([check_spd(f"p_asym[{i}]", m) for i, m in enumerate(p_asym)]).reshape(-1, d, d)
        validate("rho0", self.rho0, Interval(float, 0, 1, closed="neither"))
        validate("decay_rate", self.decay_rate, Interval(float, 0, None, closed="neither"), None)
        validate("rho0_data", self.rho0_data, Interval(float, 0, self.rho0, closed="right"), None)
        validate("rho0_data_rule", self.rho0_data_rule, Options(RHO0_DATA_RULES))
        validate("rest_radius", self.rest_radius, Interval(float, 0, None, closed="neither"), None)
        if self.rest_radius is not None and self.rest_at_target:
            raise ValueError("a model rests at the target by its offsets (rest_at_target) or by a local rest "
                             "(rest_radius), not both")
        if self.envelope is not None and max(i for g in self.envelope.groups for i in g) >= d:
            raise ValueError(f"envelope groups {self.envelope.groups!r} name components beyond the {d} dimensions")
        if self.pull is not None and max(self.pull.components) >= d:
            raise ValueError(f"pull components {self.pull.components!r} name components beyond the {d} dimensions")
        if self.no_go is not None and max(self.no_go.components) >= d:
            raise ValueError(f"no-go components {self.no_go.components!r} name components beyond the {d} dimensions")
        if self.warp is not None and self.warp.centres.shape[1] != d:
            raise ValueError(f"the warp's centres have {self.warp.centres.shape[1]} dimensions, the model {d}")
        if self.margin is not None and max(self.margin.components) >= d:
            raise ValueError(f"margin components {self.margin.components!r} name components beyond the {d} dimensions")
        clash = [k for k in STATE_KEYS if k in self.metadata]
        if clash:
            raise ValueError(f"metadata key {clash[0]!r} is reserved for the state description: pass state=StateSpace(...)")
        state = self.state if self.state is not None else StateSpace.generic(d)
        if state.n_dims != d:
            raise ValueError(f"the state description has {state.n_dims} dimensions, the model {d}")
        object.__setattr__(self, "p0", p0)
        object.__setattr__(self, "p_asym", p_asym)
        object.__setattr__(self, "mu_asym", mu_asym)
        object.__setattr__(self, "state", state)
        if self.rest_radius is not None:
            object.__setattr__(self, "rest_radius", float(self.rest_radius))
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    def __repr__(self) -> str:
        """One line: sizes, state, the guidance terms and the fit (not the parameters)."""
        state = self.state.kind or f"generic {self.n_dims}-D"
        if self.state.frame is not None and self.state.frame.crs:
            state += f" in {self.state.frame.crs}"
        terms = ["rests at the target" if self.rest_at_target else "",
                 f"rests at the target (local, radius {self.rest_radius:g})" if self.rest_radius is not None else "",
                 f"rate {self.decay_rate:.3g}/s" if self.decay_rate is not None else "",
                 (f"rho0 {self.rho0_data:g} on the data" + (" (coverage rule)" if self.rho0_data_rule == "coverage" else ""))
                 if self.rho0_data is not None else "",
                 "speed envelope" if self.envelope is not None else "",
                 f"margin {self.margin.speed:g}" if self.margin is not None else "",
                 f"corridor pull {self.pull.time:g} s" if self.pull is not None else "",
                 (f"control step {self.control_step.period:g} s" + (" (slowed to it)" if self.control_step.slow else ""))
                 if self.control_step is not None else "",
                 f"no-go zones ({len(self.no_go.segments)} edges)" if self.no_go is not None else "",
                 f"warped V ({self.warp.n_layers}x{self.warp.centres.shape[0]})" if self.warp is not None else ""]
        fit = ""
        if self.fit_result is not None:
            fit = f", fit J={self.fit_result.objective:.4g} ({self.fit_result.status}, {self.fit_result.iterations} it)"
        extra = "".join(f", {t}" for t in terms if t)
        return (f"GuidanceModel(d={self.n_dims}, K={self.n_gaussians}, L={self.n_asym}, rho0={self.rho0:g}, "
                f"state={state}{extra}{fit})")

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
    def field_parameters(self) -> FieldParameters:
        """The parameters as CasADi numbers, internal units (for :func:`clfgmr.field.closed_loop`)."""
        reg = self.gmm.to_regression()
        offsets = reg.offsets
        if self.rest_at_target:
            gamma = np.array(responsibilities(ca.DM.zeros(self.n_dims, 1), ca.DM(reg.priors),
                                              [ca.DM(m) for m in reg.mu_x], [ca.DM(w) for w in reg.precision_chol]))
            gamma = gamma.reshape(-1, 1)  # (K, 1)
            offsets = offsets - gamma @ (gamma.T @ offsets) / float(np.sum(gamma**2))
        return FieldParameters(
            ca.DM(reg.priors),
            [ca.DM(m) for m in reg.mu_x],
            [ca.DM(w) for w in reg.precision_chol],
            [ca.DM(a) for a in reg.gains],
            [ca.DM(c) for c in offsets],
            ca.DM(self.p0),
            [ca.DM(p) for p in self.p_asym],
            [ca.DM(m) for m in self.mu_asym],
            rest_radius=self.rest_radius,
            warp=None if self.warp is None else self.warp.symbolic(),
        )

    def loop_settings(self) -> LoopSettings:
        """How the closed loop is formed, internal units (rho0, decay rate, envelope, margin, pull, step)."""
        return loop_settings(self.rho0, self.decay_rate, self.envelope, self.scaling, self.margin, self.rho0_data,
                             self.pull, rho0_data_rule=self.rho0_data_rule, step=self.control_step, no_go=self.no_go)

    def expressions(self, x: Sym) -> dict[str, Sym]:
        """Symbolic (v, v_gmr, u, V) for physical states ``x`` of shape (d, n_points).

        ``v = s(x) (v_gmr + u)`` (``s = 1`` without an envelope); ``u`` is the correction: Sontag's term (with the
        margin's), plus the corridor pull if the model has one."""
        s = self.scaling
        n = x.shape[1]
        xi = x * ca.repmat(ca.DM(1 / s.position_scale), 1, n)
        loop = closed_loop(xi, self.field_parameters(), self.loop_settings())
        scale = ca.repmat(ca.DM(s.velocity_scale), 1, n)
        return {
            "v": loop.f * scale,
            "v_gmr": loop.v_gmr * scale,
            "u": loop.u * scale,
            "V": loop.energy,
        }

    @cached_property
    def _function(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_dims)
        e = self.expressions(x)
        return ca.Function(FUNCTION_NAME, [x], [e[k] for k in OUTPUT_NAMES], ["x"], list(OUTPUT_NAMES), dict(FUNCTION_OPTIONS))

    def casadi_function(self) -> ca.Function:
        """``clfgmr_guidance: x (d,1) -> (v, v_gmr, u, V)`` in physical units.

        A plain CasADi Function with the parameters embedded: call it on numbers, on ``SX`` or
        ``MX`` symbols (e.g. inside your own optimal-control problem), ``map`` it, or generate
        C from it.
        """
        return self._function

    # -- numeric ------------------------------------------------------------------------------
    def evaluate(self, states: ArrayLike) -> dict[str, FloatArray]:
        """All four outputs at once: ``{"v", "v_gmr", "u": (n, d), "V": (n,)}`` for states
        (n, d) (or one state (d,), giving (d,) and a scalar)."""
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
        return self.evaluate(states)["v"]

    def velocity_one(self, state: ArrayLike) -> FloatArray:
        """The guidance at one state, (d,) -> (d,): the same doubles as :meth:`velocity` (the same
        expression), through a CasADi buffer bound once instead of a batch call and four DM
        conversions (for a stepping simulator: :func:`clfgmr.simulate.simulate`)."""
        x = np.asarray(state, dtype=float).reshape(-1)
        if x.size != self.n_dims:
            raise ValueError(f"state must have {self.n_dims} entries, got shape {np.shape(state)}")
        slot = self.__dict__.get("_one")
        if slot is None:
            fn = self._function  # its first output is v
            arg, res = np.zeros(self.n_dims), np.zeros(self.n_dims)
            buffer, trigger = fn.buffer()
            # CasADi's stubs want a size argument that its Python binding takes from the memoryview
            buffer.set_arg(0, memoryview(arg))  # type: ignore[call-arg, arg-type]
            buffer.set_res(0, memoryview(res))  # type: ignore[call-arg, arg-type]
            slot = self.__dict__["_one"] = (buffer, trigger, arg, res, threading.Lock())
        _, trigger, arg, res, lock = slot
        with lock:  # one buffer per model: calls from several threads take turns
            arg[:] = x
            trigger()
            return res.copy()

    def gmr_velocity(self, states: ArrayLike) -> FloatArray:
        """The learned GMR field alone, (n, d) -> (n, d)."""
        return self.evaluate(states)["v_gmr"]

    def control(self, states: ArrayLike) -> FloatArray:
        """The correction ``u`` (Sontag's, with the margin's and the corridor pull if any), (n, d) -> (n, d)."""
        return self.evaluate(states)["u"]

    def energy(self, states: ArrayLike) -> FloatArray:
        """Lyapunov function ``V`` (dimensionless), (n, d) -> (n,)."""
        return self.evaluate(states)["V"]

    def gmm_parameters(self) -> GMMParameters:
        """The joint GMM over ``[x, v]`` in *physical* units (e.g. for the ``gmr`` package)."""
        return self.gmm.transformed(self.scaling.position_scale, self.scaling.velocity_scale)

    @cached_property
    def _gmr_function(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_dims)
        return ca.Function("g", [x], [self.expressions(x)["v_gmr"]], dict(FUNCTION_OPTIONS))

    def _step(self, field: str, method: str) -> ca.Function:
        key = (field, method)
        cache: dict[tuple[str, str], ca.Function] = self.__dict__.setdefault("_steps", {})
        if key not in cache:
            f, g = self._function, self._gmr_function
            rhs = (lambda x: f(x)[0]) if field == "closed-loop" else g
            suffix = "" if field == "closed-loop" else "_gmr"
            cache[key] = step_function(rhs, self.n_dims, f"clfgmr_{method}{suffix}", method)
        return cache[key]

    def _compiled_step(self, field: str, method: str, compile: bool = True) -> ca.Function | None:
        """:meth:`_step` compiled to machine code (:func:`clfgmr.integrate.compiled`), once per model;
        with ``compile=False`` only if that was done already (else None)."""
        key = (field, method)
        cache: dict[tuple[str, str], ca.Function] = self.__dict__.setdefault("_compiled_steps", {})
        if key not in cache and compile:
            cache[key] = compiled(self._step(field, method))
        return cache.get(key)

    def rollout(self, x0: ArrayLike, dt: float, n_steps: int, *, field: str = "closed-loop",
                method: str = "rk4") -> FloatArray:
        """Integrate the guidance field at a fixed step (classical RK4 by default).

        Parameters
        ----------
        x0 : (d,) or (m, d)
            Start state(s), physical units.
        dt : float
            Step in seconds (> 0).
        n_steps : int
        field : {"closed-loop", "gmr"}
            Integrate ``f = v_gmr + u`` (default) or the GMR field alone.
        method : {"rk4", "euler"}
            Classical Runge-Kutta (default) or explicit Euler (what a simple on-board loop does).

        Returns
        -------
        ndarray, (n_steps + 1, d) or (m, n_steps + 1, d)
        """
        starts, single = self._starts(x0, dt, n_steps, field, method)
        size = starts.shape[0] * (int(n_steps) + 1) * self.n_dims
        if size > MAX_ROLLOUT_VALUES:
            raise ValueError(f"{starts.shape[0]} rollouts of {int(n_steps)} steps hold {size:.3g} numbers, more than "
                             f"{MAX_ROLLOUT_VALUES:.0e} ({MAX_ROLLOUT_VALUES * 8 / 2**30:.0f} GiB): fewer starts, "
                             f"fewer steps or a larger dt (or advance(), which keeps only the end)")
        out = rollout(self._step(field, method), starts, dt, int(n_steps), lambda now: self._compiled_step(field, method, now))
        return out[0] if single else out

    def advance(self, x0: ArrayLike, dt: float, n_steps: int, *, field: str = "closed-loop",
                method: str = "rk4") -> FloatArray:
        """The end of :meth:`rollout` (equal to its last sample bit for bit) without storing the
        path: (d,) -> (d,) or (m, d) -> (m, d). Use it for many starts or long horizons."""
        starts, single = self._starts(x0, dt, n_steps, field, method)
        end = advance(self._step(field, method), starts, dt, int(n_steps), lambda now: self._compiled_step(field, method, now))
        return end[0] if single else end

    def _starts(self, x0: ArrayLike, dt: float, n_steps: int, field: str, method: str) -> tuple[FloatArray, bool]:
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        if not is_integer(n_steps) or n_steps < 0:
            raise ValueError(f"n_steps must be an integer >= 0, got {n_steps!r}")
        x = np.asarray(x0, dtype=float)
        single = x.ndim == 1
        starts = x.reshape(1, -1) if single else x
        if starts.ndim != 2 or starts.shape[1] != self.n_dims or not np.all(np.isfinite(starts)):
            raise ValueError(f"x0 must be finite with shape ({self.n_dims},) or (m, {self.n_dims}), got {x.shape}")
        if field not in FIELDS:
            raise ValueError(f"field must be 'closed-loop' or 'gmr', got {field!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        return starts, single
