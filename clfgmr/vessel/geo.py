"""Latitude/longitude <-> a local metric frame (pyproj, UTM on ETRS89), and heading conventions.

The local frame of a vessel model is a projected CRS (UTM on ETRS89, EPSG:258zz, inside the
ETRS89 area; WGS 84 / UTM, EPSG:326zz or 327zz, elsewhere) with the origin moved to the target:
``x`` = east, ``y`` = north in metres. Latitudes and longitudes are read in the projected CRS's own
geodetic datum (ETRS89 or WGS 84; GNSS fixes in WGS 84 differ from ETRS89 by well under a metre
in Europe, less than the GNSS noise).

Headings: a log gives the *true* heading (degrees, clockwise from true north). UTM's grid north
differs from true north by the meridian convergence (about 1.35 degrees at Ceuta), so the heading
is turned into the *grid* heading (clockwise from grid north), the one that agrees with the
projected track: ``grid = true - convergence`` with PROJ's sign convention for the convergence.
The model's heading state is the grid heading in radians, unwrapped, relative to the target's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._typing import FloatArray
from ..errors import GeoError
from ..state import Frame, Target

__all__ = ["LocalFrame", "utm_crs_for", "GeoError", "GRID_HEADING"]

#: What the heading component of a model fitted on a lat/lon log means.
GRID_HEADING = "grid heading, radians, clockwise from grid north, relative to the target heading"


def _utm_zone(lon: float) -> int:
    return int(min(60, max(1, math.floor((lon + 180.0) / 6.0) + 1)))


def utm_crs_for(lat: ArrayLike, lon: ArrayLike) -> str:
    """The projected CRS for data at these latitudes/longitudes (degrees), as ``"EPSG:nnnnn"``.

    UTM zone of the mean longitude (on the circle: a track across +-180 deg is handled);
    ETRS89 / UTM (EPSG:258zz) when the data lie inside that CRS's
    area of use (Europe, including Ceuta and Melilla), else WGS 84 / UTM north or south.
    """
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    lat_a = np.asarray(lat, dtype=float).ravel()
    lon_a = np.asarray(lon, dtype=float).ravel()
    if lat_a.size == 0:
        raise GeoError("no coordinates to choose a CRS from")
    # the mean longitude on the circle: a track across +-180 deg has its centre there, not at 0
    centre = float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(lon_a))))))
    rel = (lon_a - centre + 180.0) % 360.0 - 180.0
    zone = _utm_zone(centre)
    north = float(np.mean(lat_a)) >= 0
    west, east = ((centre + float(rel.min()) + 180.0) % 360.0 - 180.0, (centre + float(rel.max()) + 180.0) % 360.0 - 180.0)
    aoi = AreaOfInterest(west, float(lat_a.min()), east, float(lat_a.max()))
    if north:
        etrs = {c.code for c in query_utm_crs_info(datum_name="ETRS89", area_of_interest=aoi, contains=True)}
        if str(25800 + zone) in etrs:
            return f"EPSG:{25800 + zone}"
    return f"EPSG:{(32600 if north else 32700) + zone}"


@dataclass(frozen=True)
class LocalFrame:
    """A projected CRS with its origin at the target (and the target heading, if any).

    Attributes
    ----------
    crs : str
        e.g. ``"EPSG:25830"``.
    origin_east, origin_north : float
        Target position in the projected CRS (metres).
    origin_lat, origin_lon : float
        The same point in degrees.
    heading_deg : float or None
        Target *true* heading (degrees clockwise from true north), for ``xyh``/``polar`` models.
    """

    crs: str
    origin_east: float
    origin_north: float
    origin_lat: float
    origin_lon: float
    heading_deg: float | None = None

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def at(cls, crs: str, lat: float, lon: float, heading_deg: float | None = None) -> LocalFrame:
        """Frame in ``crs`` with its origin at (lat, lon)."""
        east, north = _forward(crs, np.array([lat]), np.array([lon]))
        return cls(crs, float(east[0]), float(north[0]), float(lat), float(lon), heading_deg)

    @classmethod
    def at_xy(cls, crs: str, east: float, north: float, heading_deg: float | None = None) -> LocalFrame:
        """Frame in ``crs`` with its origin at the projected point (east, north)."""
        lat, lon = _inverse(crs, np.array([east]), np.array([north]))
        return cls(crs, float(east), float(north), float(lat[0]), float(lon[0]), heading_deg)

    # -- positions ----------------------------------------------------------------------------
    def project(self, lat: ArrayLike, lon: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Absolute projected coordinates (east, north) in metres."""
        return _forward(self.crs, np.asarray(lat, dtype=float), np.asarray(lon, dtype=float))

    def to_local(self, lat: ArrayLike, lon: ArrayLike) -> FloatArray:
        """(n,) lat/lon in degrees -> (n, 2) east/north metres relative to the target."""
        east, north = self.project(lat, lon)
        return np.column_stack([east - self.origin_east, north - self.origin_north])

    def to_geodetic(self, local: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(n, 2) local east/north metres -> (lat, lon) in degrees."""
        xy = np.atleast_2d(np.asarray(local, dtype=float))
        return _inverse(self.crs, xy[:, 0] + self.origin_east, xy[:, 1] + self.origin_north)

    # -- headings -----------------------------------------------------------------------------
    def convergence_deg(self, lat: ArrayLike, lon: ArrayLike) -> FloatArray:
        """PROJ's meridian convergence (degrees) at each point; ``grid = true - convergence``."""
        from pyproj import Proj  # deferred: pyproj's import is slow and only lat/lon logs need it

        factors = Proj(self.crs).get_factors(np.asarray(lon, dtype=float), np.asarray(lat, dtype=float))
        return np.asarray(factors.meridian_convergence, dtype=float)

    def grid_heading_deg(self, true_heading_deg: ArrayLike, lat: ArrayLike, lon: ArrayLike) -> FloatArray:
        """True heading (degrees clockwise from true north) -> grid heading (from grid north)."""
        return np.asarray(true_heading_deg, dtype=float) - self.convergence_deg(lat, lon)

    def true_heading_deg(self, grid_heading_deg: ArrayLike, lat: ArrayLike, lon: ArrayLike) -> FloatArray:
        """Grid heading (degrees) -> true heading in [0, 360)."""
        return np.mod(np.asarray(grid_heading_deg, dtype=float) + self.convergence_deg(lat, lon), 360.0)

    @property
    def target_grid_heading_deg(self) -> float | None:
        if self.heading_deg is None:
            return None
        return float(self.grid_heading_deg(self.heading_deg, self.origin_lat, self.origin_lon))

    # -- the model's frame description ---------------------------------------------------------
    def to_frame(self) -> Frame:
        """The plain description a model stores (:class:`clfgmr.state.Frame`)."""
        target = Target(self.origin_east, self.origin_north, self.origin_lat, self.origin_lon, self.heading_deg)
        return Frame(self.crs, target, GRID_HEADING)

    @classmethod
    def from_frame(cls, frame: Frame) -> LocalFrame:
        """The projection of a model's frame (it needs a CRS and the target's lat/lon)."""
        t = frame.target
        if not frame.crs or t.lat is None or t.lon is None:
            raise GeoError("the model's frame has no projected CRS and geodetic target (it was fitted on an x/y log)")
        return cls(frame.crs, t.east, t.north, t.lat, t.lon, t.heading_deg)


def _transformer(crs: str, inverse: bool) -> Any:
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    try:
        projected = CRS.from_user_input(crs)
    except CRSError as err:
        raise GeoError(f"unknown CRS {crs!r}: {err}") from err
    if not projected.is_projected:
        raise GeoError(f"{crs} is not a projected (metric) CRS")
    geodetic = projected.geodetic_crs
    if inverse:
        return Transformer.from_crs(projected, geodetic, always_xy=True)
    return Transformer.from_crs(geodetic, projected, always_xy=True)


def _forward(crs: str, lat: FloatArray, lon: FloatArray) -> tuple[FloatArray, FloatArray]:
    east, north = _transformer(crs, False).transform(lon, lat)
    east, north = np.asarray(east, dtype=float), np.asarray(north, dtype=float)
    bad = ~(np.isfinite(east) & np.isfinite(north))
    if np.any(bad):
        i = int(np.argmax(bad.reshape(-1)))
        raise GeoError(f"coordinates (lat {float(np.ravel(lat)[i]):g}, lon {float(np.ravel(lon)[i]):g}) cannot be "
                       f"projected to {crs} (outside its domain?)")
    return east, north


def _inverse(crs: str, east: FloatArray, north: FloatArray) -> tuple[FloatArray, FloatArray]:
    lon, lat = _transformer(crs, True).transform(east, north)
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
