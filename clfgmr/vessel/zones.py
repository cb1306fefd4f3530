"""No-go zones in: a GeoJSON file (RFC 7946: lon/lat, Polygon/MultiPolygon with holes, as a bare
geometry, a Feature or a FeatureCollection) or a CSV of lat/lon vertices, projected into a
model's local frame; and the checks of zones against demonstrations.

Errors name the file, the feature (or CSV line and column) and the problem: a ring that is not
closed or has fewer than four positions, a polygon that is empty or not valid (a
self-intersection, with where it is in lat/lon, as GEOS reports it), coordinates out of the
lat/lon ranges or far from the berth (projected coordinates, or lat and lon swapped), geometry
of another type (nothing is skipped in silence). :func:`check_zones` refuses zones that contain
the target or a demonstration's start, and demonstrations that cross a zone (with where).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._typing import FloatArray
from ..demos import Demonstrations
from ..errors import InputFileError
from ..zones import NoGoZones, first_crossing
from .geo import LocalFrame

__all__ = ["read_no_go", "check_zones", "DEFAULT_BEAM_M", "DEFAULT_MARGIN_M", "default_clearance",
           "MAX_ZONE_DISTANCE_M"]

#: The beam of the bundled example's 10 m workboat (m): the clearance is half of it plus a margin.
DEFAULT_BEAM_M = 3.5
#: What the clearance adds to half the beam (m): GNSS error (~1-2 m) and the steering's.
DEFAULT_MARGIN_M = 5.0
#: Zones farther than this from the berth are refused (projected or swapped coordinates).
MAX_ZONE_DISTANCE_M = 50_000.0


def default_clearance(beam: float = DEFAULT_BEAM_M, margin: float = DEFAULT_MARGIN_M) -> float:
    """Half the beam plus a margin (m)."""
    if not (beam >= 0 and margin >= 0 and math.isfinite(beam) and math.isfinite(margin)):
        raise ValueError(f"beam and margin must be finite and >= 0, got {beam!r} and {margin!r}")
    return 0.5 * beam + margin


def read_no_go(path: str | Path, frame: LocalFrame | None, *, clearance: float | None = None) -> NoGoZones:
    """Read no-go zones from ``path`` (``.geojson``/``.json``: GeoJSON; ``.csv``: columns
    ``zone,lat,lon`` and optionally ``ring`` (0 the outline, 1, 2, ... holes), one row per vertex
    in order) into ``frame`` (the model's local frame). ``clearance`` (m) defaults to
    :func:`default_clearance`."""
    p = Path(path)
    if frame is None:
        raise InputFileError(f"{p}: no-go zones are given in lat/lon, and this model has no geodetic frame "
                             "(it was fitted on projected x/y coordinates)")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputFileError(f"{p}: cannot read the no-go zones: {e.strerror or e}") from e
    digest = hashlib.sha256(data).hexdigest()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputFileError(f"{p}: not UTF-8 text (byte {e.start})") from e
    if p.suffix.lower() == ".csv":
        rings = _csv_rings(p, text)
    elif p.suffix.lower() in (".geojson", ".json"):
        rings = _geojson_rings(p, text)
    else:
        raise InputFileError(f"{p}: no-go zones must be a .geojson (or .json) or a .csv file")
    c = default_clearance() if clearance is None else float(clearance)
    if not (math.isfinite(c) and c >= 0):
        raise InputFileError(f"{p}: the clearance must be a finite distance >= 0 m, got {clearance!r}")
    polygons, names = [], []
    for name, where, lonlat_rings in rings:
        local = []
        for k, ring in enumerate(lonlat_rings):
            _check_lonlat(p, f"{where}, ring {k}", ring)
            xy = frame.to_local(ring[:, 1], ring[:, 0])
            far = np.linalg.norm(xy, axis=1)
            if not np.all(np.isfinite(xy)):
                raise InputFileError(f"{p}: {where}, ring {k}: coordinates that {frame.crs} cannot project")
            if float(far.min()) > MAX_ZONE_DISTANCE_M:
                raise InputFileError(f"{p}: {where}, ring {k}: {far.min() / 1000:.0f} km from the berth "
                                     f"({frame.origin_lat:.6f}, {frame.origin_lon:.6f}): are these lon/lat (GeoJSON's "
                                     "order), not lat/lon or projected coordinates?")
            local.append(xy)
        _check_polygon(p, where, local, frame)
        polygons.append((local[0], tuple(local[1:])))
        names.append(name)
    return NoGoZones(tuple(polygons), c, tuple(names), str(p), digest)


def _check_lonlat(p: Path, where: str, ring: FloatArray) -> None:
    lon, lat = ring[:, 0], ring[:, 1]
    bad = np.flatnonzero(~np.isfinite(ring).all(axis=1) | (np.abs(lat) > 90) | (np.abs(lon) > 180))
    if bad.size:
        i = int(bad[0])
        raise InputFileError(f"{p}: {where}, position {i}: ({float(lon[i]):.10g}, {float(lat[i]):.10g}) is not (lon, lat) in degrees "
                             "(longitude within +-180, latitude within +-90): projected coordinates?")


def _check_polygon(p: Path, where: str, rings: list[FloatArray], frame: LocalFrame) -> None:
    from shapely.geometry import Polygon  # deferred: ~0.1 s
    from shapely.validation import explain_validity

    poly = Polygon(rings[0], rings[1:])
    if not poly.is_valid:
        reason = explain_validity(poly)
        text, _, coords = reason.partition("[")
        place = ""
        try:
            x, y = (float(v) for v in coords.rstrip("]").split()[:2])
            lat, lon = frame.to_geodetic(np.array([[x, y]]))
            place = f" at lat {lat[0]:.7f}, lon {lon[0]:.7f}"
        except ValueError:
            pass
        raise InputFileError(f"{p}: {where}: not a valid polygon: {text.strip().lower()}{place}")
    if poly.is_empty or not poly.area > 0:
        raise InputFileError(f"{p}: {where}: the polygon is empty (no area)")


def _ring(p: Path, where: str, value: Any) -> FloatArray:
    if not isinstance(value, list) or not all(isinstance(q, list) and len(q) in (2, 3) for q in value):
        raise InputFileError(f"{p}: {where}: a ring must be a list of [lon, lat] positions")
    try:
        ring = np.array([[float(q[0]), float(q[1])] for q in value])
    except (TypeError, ValueError) as e:
        raise InputFileError(f"{p}: {where}: positions must be numbers") from e
    if len(ring) < 4:
        raise InputFileError(f"{p}: {where}: a ring needs four or more positions (RFC 7946 3.1.6), got {len(ring)}")
    if not np.array_equal(ring[0], ring[-1]):
        raise InputFileError(f"{p}: {where}: the ring is not closed (RFC 7946: the first and last positions must "
                             f"be the same; first {ring[0].tolist()}, last {ring[-1].tolist()})")
    return ring


def _geometry(p: Path, where: str, geom: Any, name: str) -> list[tuple[str, str, list[FloatArray]]]:
    if not isinstance(geom, dict) or "type" not in geom:
        raise InputFileError(f"{p}: {where}: not a GeoJSON geometry")
    kind = geom["type"]
    if kind == "GeometryCollection":
        out = []
        for i, g in enumerate(geom.get("geometries") or []):
            out += _geometry(p, f"{where}, geometry {i}", g, f"{name}.{i}")
        return out
    coords = geom.get("coordinates")
    if kind == "Polygon":
        polys = [coords]
    elif kind == "MultiPolygon":
        polys = coords if isinstance(coords, list) else [None]
    else:
        raise InputFileError(f"{p}: {where}: a {kind} is not an area; no-go zones are Polygons or MultiPolygons")
    out = []
    for j, poly in enumerate(polys):
        at = where if kind == "Polygon" else f"{where}, polygon {j}"
        if not isinstance(poly, list) or not poly:
            raise InputFileError(f"{p}: {at}: a polygon must be a list of rings (the outline, then holes)")
        out.append((name if kind == "Polygon" else f"{name}.{j}", at,
                    [_ring(p, f"{at}, ring {k}", r) for k, r in enumerate(poly)]))
    return out


def _geojson_rings(p: Path, text: str) -> list[tuple[str, str, list[FloatArray]]]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputFileError(f"{p}: line {e.lineno}, column {e.colno}: not JSON: {e.msg}") from e
    if not isinstance(doc, dict) or "type" not in doc:
        raise InputFileError(f"{p}: not a GeoJSON object (no 'type')")
    if doc.get("crs") is not None:
        raise InputFileError(f"{p}: a 'crs' member is not RFC 7946 GeoJSON (positions are WGS 84 lon/lat); "
                             "give the zones in lon/lat without it")
    features: list[tuple[str, str, Any]]
    if doc["type"] == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list) or not feats:
            raise InputFileError(f"{p}: the FeatureCollection has no features")
        features = []
        for i, f in enumerate(feats):
            if not isinstance(f, dict) or f.get("type") != "Feature":
                raise InputFileError(f"{p}: feature {i}: not a Feature")
            props = f.get("properties") or {}
            name = str(props.get("name", f"zone {i}")) if isinstance(props, dict) else f"zone {i}"
            features.append((name, f"feature {i} ({name})", f.get("geometry")))
    elif doc["type"] == "Feature":
        props = doc.get("properties") or {}
        name = str(props.get("name", "zone 0")) if isinstance(props, dict) else "zone 0"
        features = [(name, f"the feature ({name})", doc.get("geometry"))]
    else:
        features = [("zone 0", "the geometry", doc)]
    rings: list[tuple[str, str, list[FloatArray]]] = []
    for name, where, geom in features:
        if geom is None:
            raise InputFileError(f"{p}: {where}: no geometry")
        rings += _geometry(p, where, geom, name)
    return rings


def _csv_rings(p: Path, text: str) -> list[tuple[str, str, list[FloatArray]]]:
    reader = csv.reader(text.splitlines())
    try:
        header = [h.strip().lower() for h in next(reader)]
    except StopIteration:
        raise InputFileError(f"{p}: empty file") from None
    missing = [c for c in ("zone", "lat", "lon") if c not in header]
    if missing:
        raise InputFileError(f"{p}: line 1: no column {', '.join(repr(m) for m in missing)} "
                             "(a no-go CSV has zone,lat,lon and optionally ring)")
    col = {c: header.index(c) for c in ("zone", "lat", "lon", "ring") if c in header}
    zones: dict[str, dict[int, list[tuple[float, float]]]] = {}
    first_line: dict[str, int] = {}
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not v.strip() for v in row):
            continue
        if len(row) < len(header):
            raise InputFileError(f"{p}: line {line_no}: {len(row)} fields, the header has {len(header)}")
        values = {}
        for c in ("lat", "lon"):
            try:
                values[c] = float(row[col[c]])
            except ValueError:
                raise InputFileError(f"{p}: line {line_no}, column {col[c] + 1} ({c}): {row[col[c]]!r} is not a "
                                     "number") from None
        ring = 0
        if "ring" in col:
            try:
                ring = int(row[col["ring"]])
            except ValueError:
                raise InputFileError(f"{p}: line {line_no}, column {col['ring'] + 1} (ring): {row[col['ring']]!r} is "
                                     "not a whole number") from None
            if ring < 0:
                raise InputFileError(f"{p}: line {line_no}, column {col['ring'] + 1} (ring): must be >= 0")
        name = row[col["zone"]].strip()
        first_line.setdefault(name, line_no)
        zones.setdefault(name, {}).setdefault(ring, []).append((values["lon"], values["lat"]))
    if not zones:
        raise InputFileError(f"{p}: no vertices")
    out = []
    for name, by_ring in zones.items():
        where = f"zone {name!r} (from line {first_line[name]})"
        if 0 not in by_ring:
            raise InputFileError(f"{p}: {where}: no outline (ring 0)")
        rings = []
        for k in sorted(by_ring):
            vertices = np.array(by_ring[k])
            if len(vertices) > 1 and np.array_equal(vertices[0], vertices[-1]):
                vertices = vertices[:-1]
            if len(vertices) < 3:
                raise InputFileError(f"{p}: {where}, ring {k}: a polygon needs three or more vertices, got {len(vertices)}")
            rings.append(np.vstack([vertices, vertices[:1]]))
        out.append((name, where, rings))
    return out


def check_zones(zones: NoGoZones, demos: Demonstrations, frame: LocalFrame, plane: Sequence[int] = (0, 1), *,
                strict: bool = True) -> list[str]:
    """Refuse zones that contain the target (:class:`InputFileError`) and, with ``strict`` (the
    demonstrations of a fit), demonstrations that start in a zone or cross one (naming the demo,
    sample, time and lat/lon); return warnings for demonstrations that pass within the clearance
    (outside the berth's disc), and without ``strict`` for those that enter a zone."""
    from shapely.geometry import Point  # deferred: ~0.1 s
    from shapely.ops import unary_union

    src = zones.source or "no-go zones"
    raw = unary_union(list(zones.zones.geoms))
    if raw.intersects(Point(0.0, 0.0)):
        raise InputFileError(f"{src}: a zone contains the berth (the target, lat {frame.origin_lat:.7f}, lon "
                             f"{frame.origin_lon:.7f}); the quay itself is not a no-go zone")
    raw_only = NoGoZones(zones.polygons, 0.0, zones.names, zones.source, zones.sha256)
    warnings = []
    for label, p, t in zip(demos.labels, demos.positions, demos.times):
        xy = np.asarray(p, dtype=float)[:, list(plane)]
        hit = first_crossing(raw_only, xy)
        if hit is not None:
            lat, lon = frame.to_geodetic(np.array([hit.point]))
            what = "starts inside a zone" if hit.segment == 0 and raw.intersects(Point(*xy[0])) else "crosses a zone"
            text = (f"demo {label!r} {what} at sample {hit.segment} (t = {float(t[hit.segment]):.2f} s), "
                    f"lat {lat[0]:.7f}, lon {lon[0]:.7f}")
            if strict:
                raise InputFileError(f"{src}: {text}: the zones or the log are wrong")
            warnings.append(text)
            continue
        inside = zones.inside(xy)
        if inside.any():
            i = int(np.argmax(inside))
            lat, lon = frame.to_geodetic(xy[i:i + 1])
            warnings.append(f"demo {label!r} passes within the {zones.clearance:g} m clearance of a zone from sample "
                            f"{i} (t = {float(t[i]):.2f} s, lat {lat[0]:.7f}, lon {lon[0]:.7f}), "
                            f"{int(inside.sum())} samples in all")
    return warnings
