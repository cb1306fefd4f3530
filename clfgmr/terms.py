"""The guidance terms in physical units, and the internal-units settings of the closed loop.

:class:`SpeedEnvelope` (speed limits per group of components), :class:`DisturbanceMargin`
(robustness to a current), :class:`CorridorPull` (back to the demonstrated corridor) and
:class:`ControlStep` (the fixed step the law will be run at) are what
a model stores and a user gives; :func:`loop_settings` turns them, with Sontag's gains and the
decay rate, into the :class:`clfgmr.field.LoopSettings` that both the fit and the fitted model
build their field from (so the fitted field is the model's). :mod:`clfgmr.model` re-exports them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ._checks import Interval, index_groups, indices, is_integer, validate
from .demos import Scaling
from .field import LoopSettings, Margin, Pull, StepGuard, envelope_for

__all__ = ["SpeedEnvelope", "DisturbanceMargin", "CorridorPull", "ControlStep", "loop_settings"]


@dataclass(frozen=True)
class SpeedEnvelope:
    """Speed limits of the guidance, physical units: ``groups`` of state components (e.g. the
    east/north position, the heading) and one ``limit`` per group (units of the components per
    second). The guidance is ``f = s(x) (v_gmr + u)`` with the smooth factor ``s`` of
    :class:`clfgmr.field.Envelope` in ``(0, 1]``, so each group's speed stays below its limit
    everywhere and ``dV/dt`` keeps its sign."""

    groups: tuple[tuple[int, ...], ...]
    limits: tuple[float, ...]
    sharpness: int = 8

    def __post_init__(self) -> None:
        groups = index_groups("envelope groups", self.groups)
        limits = tuple(float(v) for v in self.limits)
        if len(groups) != len(limits):
            raise ValueError(f"a speed envelope needs one limit per group, got {self.groups!r}, {self.limits!r}")
        for v in limits:
            validate("envelope limit", v, Interval(float, 0, None, closed="neither"))
        if not is_integer(self.sharpness) or self.sharpness < 2 or self.sharpness % 2:
            raise ValueError(f"envelope sharpness must be an even integer >= 2, got {self.sharpness!r}")
        object.__setattr__(self, "groups", groups)
        object.__setattr__(self, "limits", limits)

    def to_dict(self) -> dict[str, Any]:
        """The model-file (and C manifest) form."""
        return {"groups": [list(g) for g in self.groups], "limits": list(self.limits), "sharpness": self.sharpness}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> SpeedEnvelope:
        return cls(tuple(tuple(g) for g in doc["groups"]), tuple(doc["limits"]), int(doc.get("sharpness", 8)))


@dataclass(frozen=True)
class DisturbanceMargin:
    """Robustness to a bounded disturbance (a current) on some components, physical units: the
    closed loop decreases V at least as if it had to beat a disturbance of ``speed`` (units/s)
    on ``components``, except within about ``radius`` of the target where the margin fades
    (``sigma = |x|^2 / (|x|^2 + radius^2)``): a current ``|c| < speed * sigma(x)`` cannot stop V
    from decreasing (see :class:`clfgmr.field.Margin`)."""

    components: tuple[int, ...]
    speed: float
    radius: float = 5.0

    def __post_init__(self) -> None:
        comps = indices("margin components", self.components)
        validate("margin speed", self.speed, Interval(float, 0, None, closed="neither"))
        validate("margin radius", self.radius, Interval(float, 0, None, closed="neither"))
        object.__setattr__(self, "components", comps)
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "radius", float(self.radius))

    def to_dict(self) -> dict[str, Any]:
        """The model-file (and C manifest) form."""
        return {"components": list(self.components), "speed": self.speed, "radius": self.radius}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> DisturbanceMargin:
        return cls(tuple(doc["components"]), float(doc["speed"]), float(doc["radius"]))


@dataclass(frozen=True)
class ControlStep:
    """The fixed step the law will be run at, physical units: ``period`` seconds of explicit
    Euler (a controller's sample period; RK4 at the same step adds less). The closed loop then
    asks for the extra decrease ``e_h`` of :class:`clfgmr.field.StepGuard` (``gain`` times the
    second-order growth of V over one step along the nominal field, capped so that ``u`` stays
    continuous at the target), so that the discrete iteration goes down V where the continuous
    one barely does. ``dV/dt`` only gets more negative: every structural property holds with or
    without it."""

    period: float
    gain: float = 4.0

    def __post_init__(self) -> None:
        validate("control period", self.period, Interval(float, 0, None, closed="neither"))
        validate("control gain", self.gain, Interval(float, 0, None, closed="neither"))
        object.__setattr__(self, "period", float(self.period))
        object.__setattr__(self, "gain", float(self.gain))

    def to_dict(self) -> dict[str, Any]:
        """The model-file (and C manifest) form."""
        return {"period": self.period, "gain": self.gain}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ControlStep:
        return cls(float(doc["period"]), float(doc["gain"]))


@dataclass(frozen=True)
class CorridorPull:
    """A pull back to the demonstrated corridor on the plane of two ``components`` (the
    east/north position), physical units. Piece ``j`` is a point ``points[j]`` on a
    demonstration, the unit normal ``normals[j]`` of its course there and the demonstrated speed
    ``caps[j]``; the pull is (:class:`clfgmr.field.Pull`)::

        c(x) = sigma(x) chi(x) sum_j w_j(x) cap_j tanh(n_j . (p_j - x) / (cap_j time)) n_j,
        g_j(x) = exp(-|x - p_j|^2 / (2 length^2)),   w_j = g_j / sum_i g_i,
        chi(x) = 1 - prod_j (1 - g_j(x)),   sigma(x) = |x|^2 / (|x|^2 + radius^2):

    a return across the nearest pieces' course at the rate ``1 / time`` (seconds) for small
    offsets, never faster than the demonstrated speed there; ``chi`` in [0, 1] (1 on a piece,
    0.011 three lengths from the nearest) keeps it near the demonstrations, where "back to the
    corridor" means something, and ``sigma`` fades it within ``radius`` of the target (``c =
    O(|x|^2)``: the rest at the target is kept). It is added to the GMR before Sontag's formula,
    so the decrease of V does not depend on it.
    """

    components: tuple[int, ...]
    points: tuple[tuple[float, float], ...]
    normals: tuple[tuple[float, float], ...]
    caps: tuple[float, ...]
    length: float
    time: float
    radius: float = 5.0

    def __post_init__(self) -> None:
        comps = indices("pull components", self.components)
        if len(comps) != 2:
            raise ValueError(f"a corridor pull needs a plane of two components, got {self.components!r}")
        points, normals = _pairs("pull points", self.points), _pairs("pull normals", self.normals)
        caps = tuple(float(c) for c in self.caps)
        if not points or len(normals) != len(points) or len(caps) != len(points):
            raise ValueError(f"a corridor pull needs as many normals and caps as points (at least one), got "
                             f"{len(points)} points, {len(normals)} normals, {len(caps)} caps")
        for k, (nx, ny) in enumerate(normals):
            if abs(math.hypot(nx, ny) - 1.0) > 1e-6:
                raise ValueError(f"pull normal {k} is not a unit vector: {normals[k]!r}")
        for c in caps:
            validate("pull cap", c, Interval(float, 0, None, closed="neither"))
        for name in ("length", "time", "radius"):
            validate(f"pull {name}", getattr(self, name), Interval(float, 0, None, closed="neither"))
        object.__setattr__(self, "components", comps)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "caps", caps)
        for name in ("length", "time", "radius"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def summary(self) -> dict[str, Any]:
        """The C manifest's and the certificate's form: everything but the pieces themselves."""
        return {"components": list(self.components), "pieces": len(self.points), "length": self.length,
                "time": self.time, "radius": self.radius, "largest_cap": max(self.caps)}

    def to_dict(self) -> dict[str, Any]:
        """The model-file form."""
        return {"components": list(self.components), "points": [list(p) for p in self.points],
                "normals": [list(n) for n in self.normals], "caps": list(self.caps), "length": self.length,
                "time": self.time, "radius": self.radius}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> CorridorPull:
        return cls(tuple(doc["components"]), tuple(tuple(p) for p in doc["points"]),
                   tuple(tuple(n) for n in doc["normals"]), tuple(doc["caps"]), float(doc["length"]),
                   float(doc["time"]), float(doc["radius"]))


def _pairs(name: str, rows: Any) -> tuple[tuple[float, float], ...]:
    """Finite (x, y) pairs, or a ValueError naming the first bad row."""
    out = []
    for k, row in enumerate(rows):
        try:
            pair = tuple(float(v) for v in row)
        except (TypeError, ValueError):
            pair = ()
        if len(pair) != 2 or not all(math.isfinite(v) for v in pair):
            raise ValueError(f"{name}[{k}] must be two finite numbers, got {row!r}")
        out.append((pair[0], pair[1]))
    return tuple(out)


def loop_settings(rho0: float, decay_rate: float | None, envelope: SpeedEnvelope | None,
                  scaling: Scaling, margin: DisturbanceMargin | None = None,
                  rho0_data: float | None = None, pull: CorridorPull | None = None, *,
                  rho0_data_rule: str = "climb", step: ControlStep | None = None) -> LoopSettings:
    """The internal-units :class:`LoopSettings` of physical settings (the fit and the model
    share this, so the fitted field is the model's). ``rho0_data_rule`` and ``step`` are
    keyword-only: given by position they were once mistaken for each other, and the fit's field
    silently lost the step while the model kept it."""
    decay = None if decay_rate is None else decay_rate / scaling.time_scale
    internal = None
    if envelope is not None:
        internal = envelope_for(envelope.groups, envelope.limits, scaling.velocity_scale, scaling.n_dims,
                                envelope.sharpness)
    internal_margin = None
    if margin is not None:
        internal_margin = Margin(margin.components, tuple(float(scaling.position_scale[i]) for i in margin.components),
                                 margin.speed / scaling.time_scale, margin.radius)
    internal_pull = None
    if pull is not None:
        i, j = pull.components
        vs = scaling.velocity_scale
        internal_pull = Pull((i, j), pull.points, pull.normals, pull.caps, pull.length, pull.time, pull.radius,
                             (float(scaling.position_scale[i]), float(scaling.position_scale[j])),
                             (float(vs[i]), float(vs[j])))
    guard = None if step is None else StepGuard(step.period * scaling.time_scale, step.gain)
    return LoopSettings(rho0, decay, internal, internal_margin, rho0_data, internal_pull, rho0_data_rule, guard)
