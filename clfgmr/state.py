"""What the components of a model's state are: names, units, angles, position, frame, target.

A :class:`StateSpace` travels with every model (and its file) so that metrics, rollouts,
figures and the C export ask *it* which components are the east/north position, which one is a
distance or an angle, and where the origin (the target) lies on Earth, instead of branching on
a string. The three layouts of vessel models are :data:`STATE_KINDS`:

=======  ===============================  ==========  =========================
kind     components                       units       notes
=======  ===============================  ==========  =========================
xy       east, north                      m, m        position (0, 1)
xyh      east, north, heading             m, m, rad   heading relative to target
polar    distance, heading                m, rad      distance to the target
=======  ===============================  ==========  =========================

Models fitted on plain arrays get :meth:`StateSpace.generic`: nothing is known beyond the
dimension (for 2-D and 3-D states the first two components are taken as the plane, as the
figures and distances have always done).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Target", "Frame", "StateSpace", "STATE_KINDS"]


@dataclass(frozen=True)
class Target:
    """Where the origin of the state lies: projected (or log x/y) metres, and lat/lon degrees
    when the model was fitted on a geodetic log; the target's true heading for heading states."""

    east: float
    north: float
    lat: float | None = None
    lon: float | None = None
    heading_deg: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The model-file form (lat/lon first when known; the key order is part of the format)."""
        out: dict[str, Any] = {}
        if self.lat is not None and self.lon is not None:
            out["lat"], out["lon"] = self.lat, self.lon
        out["east"], out["north"], out["heading_deg"] = self.east, self.north, self.heading_deg
        return out

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Target:
        def opt(key: str) -> float | None:
            value = doc.get(key)
            return None if value is None else float(value)

        return cls(float(doc["east"]), float(doc["north"]), opt("lat"), opt("lon"), opt("heading_deg"))


@dataclass(frozen=True)
class Frame:
    """The local frame of a model: projected CRS (None for a log already in x/y metres), the
    target, and what the heading component means (free text)."""

    crs: str | None
    target: Target
    heading: str | None = None

    @property
    def geodetic(self) -> bool:
        """Whether positions can be turned into lat/lon (a CRS and the target's lat/lon)."""
        return bool(self.crs) and self.target.lat is not None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"crs": self.crs, "target": self.target.to_dict()}
        if self.heading is not None:
            out["heading"] = self.heading
        return out

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Frame:
        crs = doc.get("crs")
        heading = doc.get("heading")
        return cls(None if not crs else str(crs), Target.from_dict(doc["target"]),
                   None if heading is None else str(heading))


@dataclass(frozen=True)
class StateSpace:
    """The meaning of each state component (all indices are 0-based).

    Attributes
    ----------
    n_dims : int
    kind : str or None
        One of :data:`STATE_KINDS`, or None for a generic state.
    names, units : tuple of str, or None when unknown
    angles : tuple of int
        Components that are angles in radians.
    position : tuple of int
        The east/north (plane) position components; empty if the state has none.
    radial : int or None
        A component that is the distance to the target (``polar``).
    frame : Frame or None
    """

    n_dims: int
    kind: str | None = None
    names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None
    angles: tuple[int, ...] = ()
    position: tuple[int, ...] = ()
    radial: int | None = None
    frame: Frame | None = field(default=None)

    def __post_init__(self) -> None:
        for label, seq in (("names", self.names), ("units", self.units)):
            if seq is not None and len(seq) != self.n_dims:
                raise ValueError(f"state {label} {list(seq)!r} do not match the {self.n_dims} dimensions")
        bad = [i for i in (*self.angles, *self.position, *([] if self.radial is None else [self.radial]))
               if not 0 <= i < self.n_dims]
        if bad:
            raise ValueError(f"state component index {bad[0]} out of range for {self.n_dims} dimensions")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def generic(cls, n_dims: int) -> StateSpace:
        """A state about which nothing is known but its size (2-D/3-D: the plane is (0, 1))."""
        return cls(n_dims, position=(0, 1) if n_dims in (2, 3) else ())

    @classmethod
    def of_kind(cls, kind: str, frame: Frame | None = None) -> StateSpace:
        """One of the vessel layouts of :data:`STATE_KINDS`."""
        if kind not in STATE_KINDS:
            raise ValueError(f"state must be one of {', '.join(STATE_KINDS)}, got {kind!r}")
        spec = _KINDS[kind]
        return cls(len(spec["names"]), kind, tuple(spec["names"]), tuple(spec["units"]), tuple(spec["angles"]),
                   tuple(spec["position"]), spec["radial"], frame)

    # -- questions ----------------------------------------------------------------------------
    @property
    def described(self) -> bool:
        """Whether the components have names (a vessel state, or one described by the user)."""
        return self.names is not None

    @property
    def plane(self) -> tuple[int, int] | None:
        """The two components of the east/north plane (SEA, figures, currents), if any."""
        return (self.position[0], self.position[1]) if len(self.position) == 2 else None

    @property
    def heading(self) -> int | None:
        """The heading component (the first angle), if any."""
        return self.angles[0] if self.angles else None

    def name(self, i: int) -> str:
        return self.names[i] if self.names is not None else f"x{i}"

    def unit(self, i: int) -> str | None:
        return self.units[i] if self.units is not None else None


_KINDS: dict[str, dict[str, Any]] = {
    "xy": {"names": ("east", "north"), "units": ("m", "m"), "angles": (), "position": (0, 1), "radial": None},
    "xyh": {"names": ("east", "north", "heading"), "units": ("m", "m", "rad"), "angles": (2,), "position": (0, 1),
            "radial": None},
    "polar": {"names": ("distance", "heading"), "units": ("m", "rad"), "angles": (1,), "position": (), "radial": 0},
}
#: The vessel state layouts (see the module docstring).
STATE_KINDS: tuple[str, ...] = tuple(_KINDS)
