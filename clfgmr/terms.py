"""The guidance terms in physical units, and the internal-units settings of the closed loop.

:class:`SpeedEnvelope` (speed limits per group of components) and :class:`DisturbanceMargin`
(robustness to a current) are what a model stores and a user gives; :func:`loop_settings`
turns them, with Sontag's gains and the decay rate, into the :class:`clfgmr.field.LoopSettings`
that both the fit and the fitted model build their field from (so the fitted field is the
model's). :mod:`clfgmr.model` re-exports all three.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ._checks import Interval, index_groups, indices, is_integer, validate
from .demos import Scaling
from .field import LoopSettings, Margin, envelope_for

__all__ = ["SpeedEnvelope", "DisturbanceMargin", "loop_settings"]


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


def loop_settings(rho0: float, decay_rate: float | None, envelope: SpeedEnvelope | None,
                  scaling: Scaling, margin: DisturbanceMargin | None = None,
                  rho0_data: float | None = None) -> LoopSettings:
    """The internal-units :class:`LoopSettings` of physical settings (the fit and the model
    share this, so the fitted field is the model's)."""
    decay = None if decay_rate is None else decay_rate / scaling.time_scale
    internal = None
    if envelope is not None:
        internal = envelope_for(envelope.groups, envelope.limits, scaling.velocity_scale, scaling.n_dims,
                                envelope.sharpness)
    internal_margin = None
    if margin is not None:
        internal_margin = Margin(margin.components, tuple(float(scaling.position_scale[i]) for i in margin.components),
                                 margin.speed / scaling.time_scale, margin.radius)
    return LoopSettings(rho0, decay, internal, internal_margin, rho0_data)
