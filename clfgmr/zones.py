"""No-go zones on the east/north plane of a model: land, breakwaters, anything a boat must keep
out of, with a clearance; which paths enter them, and how often rollouts from random starts do.

A :class:`NoGoZones` holds the zones in the model's local metric frame (metres from the target,
east/north), as read from a lat/lon file by :func:`clfgmr.vessel.read_no_go`. The *keep-out
region* is the zones inflated by the clearance, except near the berth: the berth may lie at a
quay, next to land, within about the clearance of it. Then within ``r_b = d_0 + c`` of the
target (``d_0`` the target's distance to the zones, ``c`` the clearance) only the zones
themselves count:

    K = Z  ∪  ((Z ⊕ B_c) \\ B(0, r_b)),   r_b = d_0 + c if d_0 < 2 c, else 0

(``Z`` the zones, ``⊕ B_c`` the buffer by ``c``). The target is then ``d_0`` from ``K`` when
``d_0 < 2 c`` (a boat that arrives alongside the quay does not enter it), and ``d_0 - c >= c``
from it otherwise: a berth farther than ``2 c`` from every zone needs no exemption, and gets
none. Geometry is shapely's
(GEOS): buffering, containment, and the exact test of whether a segment of a path meets ``K``
(``intersects``, boundary included).

What is here is measurement: the learned field does not know the zones yet (the modulation that
keeps it out of them is the rest of issue 13), so :func:`crossings_from_random_starts` reports
how often its rollouts enter the keep-out region (docs/guide.md, "No-go zones").
shapely is imported only when a function needs it (about 0.1 s).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import TYPE_CHECKING, Any

import numpy as np

from ._typing import FloatArray
from .demos import Demonstrations
from .metrics import MAX_STARTS, settled_level
from .model import GuidanceModel
from .terms import CorridorPull, NoGoModulation

if TYPE_CHECKING:
    from shapely.geometry import MultiPolygon

__all__ = ["NoGoZones", "Crossing", "CrossingReport", "first_crossing", "crossings_from_random_starts",
           "DEFAULT_INFLUENCE_M"]

#: How far from the barrier the field starts to turn away from the zones (m): 5 s at the bundled
#: log's median speed of ~2 m/s (measured on both port scenes: docs/benchmarks.md, "No-go zones").
DEFAULT_INFLUENCE_M = 10.0


@dataclass(frozen=True)
class NoGoZones:
    """Zones as polygons on the east/north plane (metres from the target), with holes.

    ``polygons`` are ``(exterior, holes)`` pairs of ``(n, 2)`` vertex arrays (closed or not);
    ``clearance`` the margin (m) they are inflated by; ``source`` and ``sha256`` name the file
    they came from (for reports and model files); ``names`` one label per polygon.
    """

    polygons: tuple[tuple[FloatArray, tuple[FloatArray, ...]], ...]
    clearance: float
    names: tuple[str, ...] = ()
    source: str = ""
    sha256: str = ""
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.polygons:
            raise ValueError("no-go zones need at least one polygon")
        if not (math.isfinite(self.clearance) and self.clearance >= 0):
            raise ValueError(f"clearance must be a finite distance >= 0 (m), got {self.clearance!r}")
        if self.names and len(self.names) != len(self.polygons):
            raise ValueError(f"{len(self.names)} names for {len(self.polygons)} polygons")

    @property
    def zones(self) -> MultiPolygon:
        """The zones themselves (a shapely MultiPolygon; their union is not taken)."""
        if "zones" not in self._cache:
            from shapely.geometry import MultiPolygon, Polygon  # deferred: ~0.1 s

            self._cache["zones"] = MultiPolygon([Polygon(ext, list(holes)) for ext, holes in self.polygons])
        return self._cache["zones"]  # type: ignore[no-any-return]

    @property
    def berth_radius(self) -> float:
        """``r_b``: within it of the target the clearance does not apply (``d_0 + c`` when the
        berth is closer than ``2 c`` to a zone, else 0)."""
        d0 = self.target_distance()
        return d0 + self.clearance if d0 < 2 * self.clearance else 0.0

    @property
    def keep_out(self) -> Any:
        """The keep-out region ``K`` of the module's text (a shapely geometry)."""
        if "keep_out" not in self._cache:
            from shapely.geometry import Point  # deferred: ~0.1 s
            from shapely.ops import unary_union

            zones = unary_union(list(self.zones.geoms))
            region: Any = zones
            if self.clearance > 0:
                margin: Any = zones.buffer(self.clearance, quad_segs=16)
                if self.berth_radius > 0:
                    margin = margin.difference(Point(0.0, 0.0).buffer(self.berth_radius, quad_segs=32))
                region = unary_union([zones, margin])
            self._cache["keep_out"] = region
        return self._cache["keep_out"]

    def target_distance(self) -> float:
        """Distance (m) from the target to the zones (``d_0``)."""
        from shapely.geometry import Point  # deferred: ~0.1 s

        return float(self.zones.distance(Point(0.0, 0.0)))

    def target_clearance(self) -> float:
        """Distance (m) from the target to the keep-out region: ``d_0`` or ``d_0 - c``."""
        from shapely.geometry import Point  # deferred: ~0.1 s

        return float(self.keep_out.distance(Point(0.0, 0.0)))

    def inside(self, points: FloatArray) -> np.ndarray:
        """Whether each of ``points`` (n, 2) lies in the keep-out region (boundary included)."""
        import shapely  # deferred: ~0.1 s

        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        region = self.keep_out
        shapely.prepare(region)
        return np.asarray(shapely.intersects_xy(region, pts[:, 0], pts[:, 1]), dtype=bool)

    def modulation(self, components: tuple[int, int] = (0, 1), *, influence: float = DEFAULT_INFLUENCE_M,
                   sigma: float | None = None, boost_radius: float | None = None,
                   corridor: CorridorPull | None = None) -> NoGoModulation:
        """The field term that keeps a model out of these zones (:class:`clfgmr.terms.NoGoModulation`):
        the barrier of the zones' edges with this clearance and berth exemption (ramped over the
        clearance, from ``d_0`` to ``r_b``), acting within ``influence`` metres of it. ``sigma``,
        the soft minimum's length, defaults to ``min(0.25, d_0 / (4 ln(m + 1)))`` m (``m``
        edges: the barrier at the target is then positive by at least ``3/4`` of ``d_0`` or of
        ``c``); ``boost_radius`` (no turning along a zone within it of the berth) to ``d_0 + c``.
        The term names the zones' file by its name (not its folder: the model's identity does
        not depend on where the file was) and sha256. The barrier keeps ``max(sigma, c / 20)`` more room (the chord of a fixed step along a
        corner of radius ``c`` cuts in by ``s^2 / (8 c)``: up to steps of ``0.63 c``)."""
        polys = tuple((tuple((float(a), float(b)) for a, b in np.asarray(ext)),
                       tuple(tuple((float(a), float(b)) for a, b in np.asarray(h)) for h in holes))
                      for ext, holes in self.polygons)
        n_edges = sum(len(ext) + sum(len(h) for h in holes) for ext, holes in self.polygons)
        d0 = self.target_distance()
        if not d0 > 0:
            raise ValueError("the target lies on a zone: no-go zones must leave the berth outside them")
        log_m = math.log(n_edges + 1.0)
        s = min(0.25, d0 / (4 * log_m)) if sigma is None else float(sigma)
        if self.clearance > 0:
            s = min(s, self.clearance / (4 * log_m)) if sigma is None else s
        rb = self.berth_radius
        points: tuple[tuple[float, float], ...] = ()
        courses: tuple[tuple[float, float], ...] = ()
        length = 1.0
        if corridor is not None:  # the course at each piece: its normal turned -90 degrees
            points = corridor.points
            courses = tuple((float(n[1]), float(-n[0])) for n in corridor.normals)
            length = corridor.length
        return NoGoModulation(components, polys, self.clearance, rb, self.clearance if rb > 0 else 1.0, s,
                              float(influence), d0 + self.clearance if boost_radius is None else float(boost_radius),
                              PurePath(self.source).name, self.sha256, points, courses, length, max(s, 0.05 * self.clearance))

    @classmethod
    def of_model(cls, model: GuidanceModel) -> NoGoZones | None:
        """The zones a model keeps out of (its :class:`clfgmr.terms.NoGoModulation`), or None."""
        term = model.no_go
        if term is None:
            return None
        return cls(tuple((np.asarray(outline, dtype=float), tuple(np.asarray(h, dtype=float) for h in holes))
                         for outline, holes in term.polygons), term.clearance, source=term.source, sha256=term.sha256)

    def bounds(self) -> tuple[float, float, float, float]:
        """(min east, min north, max east, max north) of the zones (m)."""
        b = self.zones.bounds
        return float(b[0]), float(b[1]), float(b[2]), float(b[3])


@dataclass(frozen=True)
class Crossing:
    """Where a path first meets the keep-out region: the index of the segment's first point and
    the first point of contact on it (east, north, m)."""

    segment: int
    point: tuple[float, float]


def first_crossing(zones: NoGoZones, path: FloatArray) -> Crossing | None:
    """The first segment of ``path`` ((n, 2) east/north, m) that meets the keep-out region
    (exactly: GEOS segment-polygon intersection), or None. A path that starts inside meets it at
    segment 0, at its start."""
    import shapely  # deferred: ~0.1 s
    from shapely.geometry import LineString, Point

    p = np.asarray(path, dtype=float)[:, :2]
    region = zones.keep_out
    shapely.prepare(region)
    if p.shape[0] == 0:
        return None
    if bool(shapely.intersects_xy(region, p[0, 0], p[0, 1])):
        return Crossing(0, (float(p[0, 0]), float(p[0, 1])))
    if p.shape[0] < 2 or not region.intersects(LineString(p)):
        return None
    segments = shapely.linestrings(np.stack([p[:-1], p[1:]], axis=1))
    hit = np.flatnonzero(shapely.intersects(region, segments))
    i = int(hit[0])
    contact = region.intersection(LineString(p[i:i + 2]))
    start = Point(p[i])
    # the point of the contact set nearest the segment's start: where the path first meets K
    nearest = shapely.ops.nearest_points(contact, start)[0] if not contact.is_empty else start
    return Crossing(i, (float(nearest.x), float(nearest.y)))


@dataclass(frozen=True)
class CrossingReport:
    """Rollouts from random starts outside the keep-out region, and how many enter it.

    ``n_starts`` starts, uniform in the demonstrations' box enlarged by 20 % on each side (every
    component, a heading too) and outside ``K`` (drawn by rejection); integrated with ``method``
    at step ``dt`` for ``horizon`` s. ``fraction_entering`` of them meet ``K`` (exact segment test);
    ``fraction_arriving`` end within ``tolerance`` m of the target without meeting it.
    ``entries`` holds the first contact point of each entering run (east, north, m).
    """

    n_starts: int
    dt: float
    method: str
    horizon: float
    tolerance: float
    fraction_entering: float
    fraction_arriving: float
    entries: tuple[tuple[float, float], ...]
    wall_time: float


def _plane(model: GuidanceModel) -> list[int]:
    plane = model.state.plane
    if plane is None:
        raise ValueError(f"no-go zones need a model with an east/north plane; a {model.state.kind!r} state has none")
    return list(plane)


def random_starts_outside(zones: NoGoZones, model: GuidanceModel, demos: Demonstrations, n_starts: int, *,
                          enlarge: float = 0.2, seed: int = 0) -> FloatArray:
    """``n_starts`` states uniform in the demos' box (enlarged by ``enlarge`` on each side) whose
    east/north point lies outside the keep-out region (rejection sampling)."""
    plane = _plane(model)
    x, _ = demos.stacked()
    lo, hi = x.min(axis=0), x.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * (1 + enlarge)
    half = np.where(half > 0, half, 1.0)
    rng = np.random.default_rng(seed)
    kept: list[FloatArray] = []
    count, drawn = 0, 0
    while count < n_starts:
        batch = centre + rng.uniform(-1, 1, (max(2 * n_starts, 256), x.shape[1])) * half
        drawn += batch.shape[0]
        ok = batch[~zones.inside(batch[:, plane])]
        kept.append(ok)
        count += ok.shape[0]
        if drawn > 1000 * max(n_starts, 1) and count == 0:
            raise ValueError("the keep-out region covers the whole box of the demonstrations: no start outside it")
    return np.vstack(kept)[:n_starts]


def crossings_from_random_starts(model: GuidanceModel, demos: Demonstrations, zones: NoGoZones, *,
                                 n_starts: int = 1000, dt: float | None = None, method: str = "rk4",
                                 horizon_factor: float = 3.0, tolerance: float = 5.0, seed: int = 0,
                                 progress: Callable[[int, int], None] | None = None) -> CrossingReport:
    """Roll the closed loop out from ``n_starts`` random starts outside the keep-out region (see
    :func:`random_starts_outside`) for ``horizon_factor`` x the longest demo's duration at step
    ``dt`` (default: the demos' shortest sample period) and test every segment of every path
    against the keep-out region, 256 steps at a time. A run stops when it enters the region, when
    its state stops being finite, or once its energy is below :func:`clfgmr.metrics.settled_level`
    of ``min(tolerance, t_K)`` (``t_K`` the target's distance to the keep-out region): it is
    then within ``tolerance`` of the berth in a sublevel set the continuous closed loop never
    leaves, and that disc holds no part of the region. ``progress(steps_done,
    n_steps)`` after each segment."""
    if not 1 <= n_starts <= MAX_STARTS:
        raise ValueError(f"n_starts must be within 1..{MAX_STARTS}, got {n_starts!r}")
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a distance > 0, got {tolerance!r}")
    import shapely  # deferred: ~0.1 s

    t0 = time.perf_counter()
    plane = _plane(model)
    states = random_starts_outside(zones, model, demos, n_starts, seed=seed)
    step = float(dt) if dt is not None else demos.shortest_period()
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"dt must be > 0, got {dt!r}")
    horizon = horizon_factor * max(float(t[-1] - t[0]) for t in demos.times)
    n_steps = max(1, int(math.ceil(horizon / step)))
    level = settled_level(model, min(tolerance, zones.target_clearance()))
    region = zones.keep_out
    shapely.prepare(region)
    entries: list[tuple[float, float]] = []
    entered = np.zeros(n_starts, dtype=bool)
    active = np.arange(n_starts)
    done = 0
    with np.errstate(all="ignore"):
        while done < n_steps and active.size:
            k = min(256, n_steps - done)
            paths = model.rollout(states[active], step, k, method=method)  # (m, k + 1, d)
            done += k
            finite = np.all(np.isfinite(paths), axis=(1, 2))
            planar = np.where(finite[:, None, None], paths[:, :, plane], 0.0)
            hit = finite & np.asarray(shapely.intersects(region, shapely.linestrings(planar)), dtype=bool)
            for i in np.flatnonzero(hit):
                c = first_crossing(zones, planar[i])
                entries.append(c.point if c is not None else (float(planar[i, 0, 0]), float(planar[i, 0, 1])))
            entered[active[hit]] = True
            states[active] = paths[:, -1]
            keep = finite & ~hit
            if level > 0:
                keep &= ~(model.energy(np.where(keep[:, None], paths[:, -1], 0.0)) < level)
            active = active[keep]
            if progress is not None:
                progress(done if active.size else n_steps, n_steps)
    dist = np.linalg.norm(states[:, plane], axis=1)
    arrived = ~entered & np.isfinite(dist) & (dist <= tolerance)
    return CrossingReport(n_starts, step, method, horizon, tolerance, float(np.mean(entered)), float(np.mean(arrived)),
                          tuple(entries), time.perf_counter() - t0)


def polygon_arrays(geometry: Any) -> list[tuple[FloatArray, tuple[FloatArray, ...]]]:
    """``(exterior, holes)`` vertex arrays of a shapely Polygon or MultiPolygon (for drawing)."""
    polys: Sequence[Any] = list(geometry.geoms) if hasattr(geometry, "geoms") else [geometry]
    out = []
    for poly in polys:
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        out.append((np.asarray(poly.exterior.coords), tuple(np.asarray(r.coords) for r in poly.interiors)))
    return out


@dataclass(frozen=True)
class EdgeGrid:
    """Which edges of a no-go modulation matter where: a grid of ``shape = (nx, ny)`` square cells
    of side ``size`` (metres) from ``origin`` (the corner of least east and north), ``cases[ix *
    ny + iy]`` the case of cell ``(ix, iy)``: 0 where every point is farther than the barrier's
    ``r_1`` from every edge (the modulation returns ``f`` itself there), else ``k >= 1``, whose
    edges ``subsets[k - 1]`` are all that lie within ``r_2`` of the cell (the others add exactly 0
    to the barrier there). Outside the grid every point is farther than ``r_1`` from every edge.
    Built by :func:`edge_grid` from shapely's exact distances between cells and edges."""

    origin: tuple[float, float]
    size: float
    shape: tuple[int, int]
    cases: tuple[int, ...]
    subsets: tuple[tuple[int, ...], ...]

    def case_of(self, points: FloatArray) -> np.ndarray:
        """The case of plane points (n, 2), metres (0 outside the grid)."""
        p = np.asarray(points, dtype=float)
        ix = np.floor((p[:, 0] - self.origin[0]) * (1.0 / self.size))
        iy = np.floor((p[:, 1] - self.origin[1]) * (1.0 / self.size))
        nx, ny = self.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        cell = np.where(inside, ix * ny + iy, 0).astype(int)
        return np.where(inside, np.asarray(self.cases)[cell], 0)


def edge_grid(segments: Sequence[tuple[float, float, float, float]], cutoff: tuple[float, float], *,
              cells: int = 64) -> EdgeGrid:
    """The :class:`EdgeGrid` of the edges ``segments`` (metres) for the barrier's ``cutoff = (r_1,
    r_2)`` (:meth:`clfgmr.modulation.Modulation.cutoff`): at most ``cells`` cells along the longer side
    of the edges' box grown by ``r_1``, none smaller than ``r_2 / 4``. Distances carry a pad of a
    micrometre per kilometre of the box for the roundings of the points' cell and of ``d_i``."""
    import shapely  # deferred: ~0.1 s

    r1, r2 = cutoff
    seg = np.asarray(segments, dtype=float).reshape(-1, 4)
    lo = np.minimum(seg[:, :2], seg[:, 2:]).min(axis=0) - r1
    hi = np.maximum(seg[:, :2], seg[:, 2:]).max(axis=0) + r1
    pad = 1e-9 * (1.0 + float(np.max(np.abs(np.concatenate([lo, hi])))) + float(np.max(hi - lo)))
    lo, hi = lo - 2 * pad, hi + 2 * pad
    size = max(float(np.max(hi - lo)) / cells, r2 / 4)
    nx, ny = (int(math.ceil(float(v) / size)) for v in (hi - lo))
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    x0, y0 = lo[0] + ix.ravel() * size, lo[1] + iy.ravel() * size
    boxes = shapely.box(x0, y0, x0 + size, y0 + size)
    lines = np.asarray(shapely.linestrings(seg.reshape(-1, 2, 2)))
    dist = shapely.distance(boxes[:, None], lines[None, :])  # (cells, edges), exact
    near = dist < r2 + pad
    far = dist.min(axis=1) >= r1 + pad
    subsets: dict[tuple[int, ...], int] = {}
    cases = []
    for k in range(len(boxes)):
        if far[k]:
            cases.append(0)
            continue
        subset = tuple(int(e) for e in np.flatnonzero(near[k]))
        cases.append(subsets.setdefault(subset, len(subsets) + 1))
    return EdgeGrid((float(lo[0]), float(lo[1])), size, (nx, ny), tuple(cases), tuple(subsets))
