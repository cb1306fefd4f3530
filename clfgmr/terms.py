"""The guidance terms in physical units, and the internal-units settings of the closed loop.

:class:`SpeedEnvelope` (speed limits per group of components), :class:`DisturbanceMargin`
(robustness to a current), :class:`CorridorPull` (back to the demonstrated corridor),
:class:`ControlStep` (the fixed step the law will be run at) and :class:`NoGoModulation` (no-go
zones the field keeps out of) are what
a model stores and a user gives; :func:`loop_settings` turns them, with Sontag's gains and the
decay rate, into the :class:`clfgmr.field.LoopSettings` that both the fit and the fitted model
build their field from (so the fitted field is the model's). :mod:`clfgmr.model` re-exports them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ._checks import Interval, Options, index_groups, indices, is_integer, validate
from .demos import Scaling
from .field import SATURATIONS, LoopSettings, Margin, Pull, StepGuard, envelope_for
from .modulation import Modulation

__all__ = ["SpeedEnvelope", "DisturbanceMargin", "CorridorPull", "ControlStep", "NoGoModulation", "loop_settings"]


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
    without it. With ``slow`` the guidance is also slowed by the step's
    :meth:`clfgmr.field.StepGuard.slowdown` ``s_h`` in (0, 1] (the sign of ``dV/dt`` kept), so
    that the second-order growth of a step along the guidance itself, Sontag's correction
    included, is below its first-order decrease."""

    period: float
    gain: float = 4.0
    slow: bool = False

    def __post_init__(self) -> None:
        validate("control period", self.period, Interval(float, 0, None, closed="neither"))
        validate("control gain", self.gain, Interval(float, 0, None, closed="neither"))
        if not isinstance(self.slow, bool):
            raise ValueError(f"control step 'slow' must be true or false, got {self.slow!r}")
        object.__setattr__(self, "period", float(self.period))
        object.__setattr__(self, "gain", float(self.gain))

    def to_dict(self) -> dict[str, Any]:
        """The model-file (and C manifest) form (``"slow"`` only when on: what files before
        schema 9 hold)."""
        return {"period": self.period, "gain": self.gain, **({"slow": True} if self.slow else {})}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ControlStep:
        unknown = sorted(set(doc) - {"period", "gain", "slow"})
        if unknown:  # a term this clfgmr does not know would otherwise be dropped and another field evaluated
            raise ValueError(f"control step: unknown key(s) {', '.join(map(repr, unknown))}")
        return cls(float(doc["period"]), float(doc["gain"]), doc.get("slow", False))


@dataclass(frozen=True)
class CorridorPull:
    """A pull back to the demonstrated corridor on the plane of two ``components`` (the
    east/north position), physical units. Piece ``j`` is a point ``points[j]`` on a
    demonstration, the unit normal ``normals[j]`` of its course there and the demonstrated speed
    ``caps[j]``; the pull is (:class:`clfgmr.field.Pull`)::

        c(x) = sigma(x) chi(x) sum_j w_j(x) cap_j s(n_j . (p_j - x) / (cap_j time)) n_j,
        g_j(x) = exp(-|x - p_j|^2 / (2 length^2)),   w_j = g_j / sum_i g_i,
        chi(x) = 1 - prod_j (1 - g_j(x)),   sigma(x) = |x|^2 / (|x|^2 + radius^2):

    a return across the nearest pieces' course at the rate ``1 / time`` (seconds) for small
    offsets, never faster than the demonstrated speed there; ``chi`` in [0, 1] (1 on a piece,
    0.011 three lengths from the nearest) keeps it near the demonstrations, where "back to the
    corridor" means something, and ``sigma`` fades it within ``radius`` of the target (``c =
    O(|x|^2)``: the rest at the target is kept). It is added to the GMR before Sontag's formula,
    so the decrease of V does not depend on it. ``s`` is ``saturation``: ``"tanh"`` (the default,
    and what model files before version 6 hold) or ``"rational"``, the Pade form ``y (27 + y^2) /
    (27 + 9 y^2)`` of ``tanh`` clamped at ``|y| = 3`` (:attr:`FitOptions.pull_saturation`): odd,
    increasing, slope 1 at 0, 1 with slope 0 from 3 on, within 0.024 of ``tanh``, ~40 % cheaper
    in the exported C of a pull with 100 pieces.
    """

    components: tuple[int, ...]
    points: tuple[tuple[float, float], ...]
    normals: tuple[tuple[float, float], ...]
    caps: tuple[float, ...]
    length: float
    time: float
    radius: float = 5.0
    saturation: str = "tanh"

    def __post_init__(self) -> None:
        validate("pull saturation", self.saturation, Options(SATURATIONS))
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
                "time": self.time, "radius": self.radius, "largest_cap": max(self.caps), "saturation": self.saturation}

    def to_dict(self) -> dict[str, Any]:
        """The model-file form (``"saturation"`` only when not ``"tanh"``, which files before
        version 6 mean: their hashes stay what they were)."""
        doc: dict[str, Any] = {"components": list(self.components), "points": [list(p) for p in self.points],
                               "normals": [list(n) for n in self.normals], "caps": list(self.caps),
                               "length": self.length, "time": self.time, "radius": self.radius}
        if self.saturation != "tanh":
            doc["saturation"] = self.saturation
        return doc

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> CorridorPull:
        unknown = sorted(set(doc) - {"components", "points", "normals", "caps", "length", "time", "radius", "saturation"})
        if unknown:
            raise ValueError(f"unknown corridor_pull key {unknown[0]!r}")
        return cls(tuple(doc["components"]), tuple(tuple(p) for p in doc["points"]),
                   tuple(tuple(n) for n in doc["normals"]), tuple(doc["caps"]), float(doc["length"]),
                   float(doc["time"]), float(doc["radius"]), doc.get("saturation", "tanh"))


Ring = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class NoGoModulation:
    """No-go zones the guidance keeps out of, on the plane of two ``components`` (east, north),
    physical units (metres, seconds). ``polygons`` are the zones as ``(outline, holes)`` rings of
    ``(east, north)`` vertices; with the barrier ``h`` of :func:`clfgmr.modulation.barrier` over their
    edges (``clearance``, the berth's ``berth_radius`` and ``ramp``, the soft minimum's length
    ``sigma``), ``n = grad h / |grad h|`` and, on the plane part ``f_p`` of the guidance,
    ``f_n = f_p . n``, ``f_t = f_p - f_n n``::

        w = clip(1 - h / influence, 0, 1),     f_n' = f_n - w min(f_n, 0),
        M f_p = f_n' n + g f_t,   g = sqrt((|f_t|^2 + e^2 + beta (f_n^2 - f_n'^2)) / (|f_t|^2 + e^2)),

    ``e^2 = 1e-4 |f_p|^2`` and ``beta`` a smooth step from 0 within ``boost_radius`` of the target
    to 1 beyond twice it. So: away from the zones (``h >= influence``) and wherever ``f`` points
    away from them, ``M f = f``; towards them the normal speed falls linearly to 0 at ``h = 0``
    (so ``dh/dt >= 0`` there: the continuous flow cannot cross ``h = 0``), and away from the berth
    the speed taken from the normal is given to the tangent (``|M f_p| <= |f_p|`` always, so a
    speed envelope still holds); near the berth the approach is only slowed, not turned. Other
    components (a heading) are not changed. ``source`` and ``sha256`` name the zones' file.
    """

    components: tuple[int, ...]
    polygons: tuple[tuple[Ring, tuple[Ring, ...]], ...]
    clearance: float
    berth_radius: float
    ramp: float
    sigma: float
    influence: float
    boost_radius: float
    source: str = ""
    sha256: str = ""
    reference_points: tuple[tuple[float, float], ...] = ()
    reference_courses: tuple[tuple[float, float], ...] = ()
    reference_length: float = 1.0
    margin: float = 0.0

    def __post_init__(self) -> None:
        comps = indices("no-go components", self.components)
        validate("no-go margin", self.margin, Interval(float, 0, None))
        object.__setattr__(self, "margin", float(self.margin))
        ref_p = _pairs("no-go reference points", self.reference_points)
        ref_c = _pairs("no-go reference courses", self.reference_courses)
        if len(ref_p) != len(ref_c):
            raise ValueError(f"{len(ref_p)} reference points but {len(ref_c)} courses")
        validate("no-go reference length", self.reference_length, Interval(float, 0, None, closed="neither"))
        object.__setattr__(self, "reference_points", ref_p)
        object.__setattr__(self, "reference_courses", ref_c)
        object.__setattr__(self, "reference_length", float(self.reference_length))
        if len(comps) != 2:
            raise ValueError(f"no-go zones need a plane of two components, got {self.components!r}")
        polys = []
        for k, poly in enumerate(self.polygons):
            try:
                outline, holes = poly
            except (TypeError, ValueError):
                raise ValueError(f"no-go polygon {k} must be (outline, holes)") from None
            rings = [_pairs(f"no-go polygon {k} ring {r}", ring) for r, ring in enumerate([outline, *holes])]
            for r, ring in enumerate(rings):
                if len(set(ring)) < 3:
                    raise ValueError(f"no-go polygon {k} ring {r} needs three or more distinct vertices")
            polys.append((rings[0], tuple(rings[1:])))
        if not polys:
            raise ValueError("no-go zones need at least one polygon")
        validate("no-go clearance", self.clearance, Interval(float, 0, None))
        validate("no-go berth radius", self.berth_radius, Interval(float, 0, None))
        for name in ("ramp", "sigma", "influence", "boost_radius"):
            validate(f"no-go {name}", getattr(self, name), Interval(float, 0, None, closed="neither"))
        if self.berth_radius > 0 and self.ramp > self.berth_radius:
            raise ValueError(f"no-go ramp {self.ramp!r} must not exceed the berth radius {self.berth_radius!r}")
        object.__setattr__(self, "components", comps)
        object.__setattr__(self, "polygons", tuple(polys))
        for name in ("clearance", "berth_radius", "ramp", "sigma", "influence", "boost_radius"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def segments(self) -> tuple[tuple[float, float, float, float], ...]:
        """The zones' boundary edges ``(a_e, a_n, b_e, b_n)`` (each ring closed, zero-length edges left out)."""
        out = []
        for outline, holes in self.polygons:
            for ring in (outline, *holes):
                closed = ring if ring[0] == ring[-1] else (*ring, ring[0])
                out += [(a[0], a[1], b[0], b[1]) for a, b in zip(closed[:-1], closed[1:]) if a != b]
        return tuple(out)

    def summary(self) -> dict[str, Any]:
        """The C manifest's and the certificate's form: everything but the vertices."""
        return {"components": list(self.components), "polygons": len(self.polygons), "segments": len(self.segments),
                "clearance": self.clearance, "berth_radius": self.berth_radius, "ramp": self.ramp, "sigma": self.sigma,
                "influence": self.influence, "boost_radius": self.boost_radius, "source": self.source,
                "sha256": self.sha256, "reference_pieces": len(self.reference_points),
                "reference_length": self.reference_length, "margin": self.margin}

    def to_dict(self) -> dict[str, Any]:
        """The model-file form."""
        doc = self.summary()
        del doc["segments"], doc["reference_pieces"]
        doc["reference_points"] = [list(p) for p in self.reference_points]
        doc["reference_courses"] = [list(c) for c in self.reference_courses]
        doc["polygons"] = [{"outline": [list(p) for p in outline], "holes": [[list(p) for p in h] for h in holes]}
                           for outline, holes in self.polygons]
        return doc

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> NoGoModulation:
        polys = tuple((tuple(tuple(p) for p in poly["outline"]), tuple(tuple(tuple(p) for p in h) for h in poly["holes"]))
                      for poly in doc["polygons"])
        return cls(tuple(doc["components"]), polys, float(doc["clearance"]), float(doc["berth_radius"]),
                   float(doc["ramp"]), float(doc["sigma"]), float(doc["influence"]), float(doc["boost_radius"]),
                   str(doc.get("source", "")), str(doc.get("sha256", "")),
                   tuple(tuple(p) for p in doc.get("reference_points", ())),
                   tuple(tuple(c) for c in doc.get("reference_courses", ())), float(doc.get("reference_length", 1.0)),
                   float(doc.get("margin", 0.0)))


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
                  rho0_data_rule: str = "climb", step: ControlStep | None = None,
                  no_go: NoGoModulation | None = None) -> LoopSettings:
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
                             (float(vs[i]), float(vs[j])), pull.saturation)
    guard = None if step is None else StepGuard(step.period * scaling.time_scale, step.gain, step.slow)
    modulation = None
    if no_go is not None:
        i, j = no_go.components
        modulation = Modulation((i, j), no_go.segments, no_go.clearance, no_go.berth_radius, no_go.ramp, no_go.sigma,
                                no_go.influence, no_go.boost_radius,
                                (float(scaling.position_scale[i]), float(scaling.position_scale[j])),
                                (float(scaling.velocity_scale[i]), float(scaling.velocity_scale[j])),
                                no_go.reference_points, no_go.reference_courses, no_go.reference_length, no_go.margin)
    return LoopSettings(rho0, decay, internal, internal_margin, rho0_data, internal_pull, rho0_data_rule, guard,
                        modulation)
