"""Geodesy: CRS choice, round trips, and the grid heading against an independent computation."""

from __future__ import annotations

import numpy as np
import pytest

from clfgmr.vessel.geo import GeoError, LocalFrame, utm_crs_for


@pytest.mark.parametrize("lat, lon, crs", [
    (35.8918, -5.3142, "EPSG:25830"),   # Ceuta: ETRS89 / UTM 30N (the paper's frame)
    (43.36, -8.41, "EPSG:25829"),       # A Coruna
    (59.91, 10.75, "EPSG:25832"),       # Oslo
    (-33.92, 18.42, "EPSG:32734"),      # Cape Town: WGS 84 / UTM 34S
    (40.70, -74.01, "EPSG:32618"),      # New York: WGS 84 / UTM 18N
])
def test_crs_choice(lat, lon, crs):
    assert utm_crs_for([lat, lat + 0.01], [lon, lon + 0.01]) == crs


def test_local_frame_round_trip_and_origin():
    frame = LocalFrame.at("EPSG:25830", 35.8918, -5.3142)
    lat = 35.8918 + np.linspace(-0.01, 0.01, 7)
    lon = -5.3142 + np.linspace(0.01, -0.01, 7)
    xy = frame.to_local(lat, lon)
    back_lat, back_lon = frame.to_geodetic(xy)
    np.testing.assert_allclose(back_lat, lat, atol=1e-10)
    np.testing.assert_allclose(back_lon, lon, atol=1e-10)
    np.testing.assert_allclose(frame.to_local([35.8918], [-5.3142]), [[0.0, 0.0]], atol=1e-6)
    # 0.01 deg of latitude is about 1109 m north
    assert abs(frame.to_local([35.9018], [-5.3142])[0, 1] - 1109.2) < 1.0
    again = LocalFrame.from_frame(frame.to_frame())
    assert again == frame


def test_grid_heading_matches_the_projected_track():
    """Move 50 m along a true heading with pyproj.Geod (geodesic), project both points: the
    bearing of the projected segment is the grid heading."""
    from pyproj import Geod

    frame = LocalFrame.at("EPSG:25830", 35.8918, -5.3142)
    geod = Geod(ellps="GRS80")
    rng = np.random.default_rng(0)
    lats = 35.8918 + rng.uniform(-0.05, 0.05, 20)
    lons = -5.3142 + rng.uniform(-0.05, 0.05, 20)
    true = rng.uniform(0, 360, 20)
    lon2, lat2, _ = geod.fwd(lons, lats, true, np.full(20, 50.0))
    a = frame.to_local(lats, lons)
    b = frame.to_local(lat2, lon2)
    bearing = np.degrees(np.arctan2(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]))
    grid = frame.grid_heading_deg(true, lats, lons)
    diff = (grid - bearing + 180) % 360 - 180
    assert np.max(np.abs(diff)) < 2e-3
    # west of the zone's central meridian (3 W) grid north is west of true north: grid > true
    assert np.all(grid - true > 1.0)
    np.testing.assert_allclose(frame.true_heading_deg(grid, lats, lons), true % 360, atol=1e-9)


def test_bad_crs():
    with pytest.raises(GeoError, match="unknown CRS"):
        LocalFrame.at("EPSG:99999999", 35.0, -5.0)
    with pytest.raises(GeoError, match="not a projected"):
        LocalFrame.at("EPSG:4326", 35.0, -5.0)


def test_a_track_across_the_antimeridian_gets_its_own_utm_zone():
    """Fiji-like data at +-180 deg: the arithmetic mean longitude (0 deg) would pick zone 31,
    10 000 km away; the circular mean picks zone 60 (or 1), where the projection is sane."""
    lat = np.full(4, -17.0)
    crs = utm_crs_for(lat, [179.99, 179.995, -179.995, -179.99])
    assert crs in ("EPSG:32760", "EPSG:32701")
    frame = LocalFrame.at(crs, -17.0, 179.999)
    e, n = frame.project(lat, np.array([179.99, 179.995, -179.995, -179.99]))
    assert np.all(np.abs(np.diff(e)) < 1100) and np.ptp(e) < 2500  # 530 m and 1070 m apart, not a zone away
