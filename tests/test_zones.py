"""No-go zones: reading GeoJSON/CSV against planted polygons, the keep-out region against closed
forms (distance to a rectangle), the exact segment test, the checks against demonstrations, and
the random-start crossing count against a path-by-path recount."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clfgmr import InputFileError
from clfgmr.data import example_path
from clfgmr.demos import Demonstrations
from clfgmr.vessel import LocalFrame, PrepOptions, check_zones, default_clearance, prepare_log, read_log, read_no_go
from clfgmr.zones import NoGoZones, crossings_from_random_starts, first_crossing

FRAME = LocalFrame.at("EPSG:25830", 35.8918, -5.3142)
SQUARE = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0], [100.0, 100.0]])


def _lonlat(local):
    lat, lon = FRAME.to_geodetic(np.asarray(local, dtype=float))
    return [[float(a), float(b)] for a, b in zip(lon, lat)]


def _write(tmp_path, doc, name="zones.geojson"):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def _square_zones(clearance=0.0, hole=None):
    return NoGoZones(((SQUARE, () if hole is None else (hole,)),), clearance)


def _rect_distance(p, lo=(100.0, 100.0), hi=(200.0, 200.0)):
    """Distance from points (n, 2) to the filled axis-aligned rectangle (0 inside): closed form."""
    d = np.maximum(np.maximum(np.asarray(lo) - p, p - np.asarray(hi)), 0.0)
    return np.hypot(d[:, 0], d[:, 1])


def test_geojson_polygon_round_trips_into_the_local_frame(tmp_path):
    doc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"name": "mole"}, "geometry": {"type": "Polygon", "coordinates": [_lonlat(SQUARE)]}}]}
    zones = read_no_go(_write(tmp_path, doc), FRAME, clearance=3.0)
    assert zones.names == ("mole",) and zones.clearance == 3.0 and len(zones.sha256) == 64
    ext, holes = zones.polygons[0]
    assert holes == ()
    np.testing.assert_allclose(ext, SQUARE, atol=1e-6)  # pyproj both ways
    assert zones.zones.area == pytest.approx(1e4, rel=1e-9)


def test_multipolygon_with_a_hole_and_a_bare_geometry(tmp_path):
    hole = np.array([[120.0, 120.0], [120.0, 180.0], [180.0, 180.0], [180.0, 120.0], [120.0, 120.0]])
    other = SQUARE + 500.0
    doc = {"type": "MultiPolygon", "coordinates": [[_lonlat(SQUARE), _lonlat(hole)], [_lonlat(other)]]}
    zones = read_no_go(_write(tmp_path, doc), FRAME, clearance=0.0)
    assert len(zones.polygons) == 2 and len(zones.polygons[0][1]) == 1
    assert zones.zones.area == pytest.approx(1e4 - 3600 + 1e4, rel=1e-8)
    # the hole is water: its middle is not kept out, the ring around it is
    assert zones.inside(np.array([[150.0, 150.0], [110.0, 150.0], [650.0, 650.0], [300.0, 300.0]])).tolist() == \
        [False, True, True, False]


def test_keep_out_is_the_zone_inflated_by_the_clearance_against_a_closed_form():
    zones = NoGoZones(((SQUARE + 1000.0, ()),), 10.0)  # far from the berth, whose disc is exempt
    rng = np.random.default_rng(3)
    pts = rng.uniform(1050.0, 1250.0, (4000, 2))
    d = _rect_distance(pts, (1100.0, 1100.0), (1200.0, 1200.0))
    clear = np.abs(d - 10.0) > 0.05  # GEOS buffers with 16 segments a quarter circle: 0.05 m of 10 at the corners
    np.testing.assert_array_equal(zones.inside(pts)[clear], (d <= 10.0)[clear])


def test_near_the_berth_only_the_zone_itself_counts():
    # a quay 4 m south of the berth: the clearance of 10 m would cover the berth
    quay = np.array([[-50.0, -30.0], [50.0, -30.0], [50.0, -4.0], [-50.0, -4.0], [-50.0, -30.0]])
    zones = NoGoZones(((quay, ()),), 10.0)
    assert zones.target_distance() == pytest.approx(4.0)
    assert zones.berth_radius == pytest.approx(14.0)
    inside = zones.inside(np.array([[0.0, 0.0], [0.0, -3.0], [0.0, -5.0], [13.0, -1.0], [20.0, -1.0], [40.0, 5.0]]))
    # the berth and the water between it and the quay are free; beyond r_b = 14 m the clearance holds
    assert inside.tolist() == [False, False, True, False, True, True]


def test_first_crossing_is_exact_on_segments():
    zones = _square_zones(clearance=10.0)
    x = np.arange(0.0, 300.0, 0.7)
    path = np.column_stack([x, np.full_like(x, 150.0)])
    hit = first_crossing(zones, path)
    assert hit is not None and hit.segment == int(90.0 // 0.7)
    assert hit.point == pytest.approx((90.0, 150.0), abs=1e-9)
    # a path whose samples all lie outside but whose segment cuts the corner region of a thin zone
    thin = NoGoZones(((np.array([[0.0, -1.0], [1.0, -1.0], [1.0, 1.0], [0.0, 1.0], [0.0, -1.0]]) + [100.0, 0.0], ()),), 0.0)
    jump = np.array([[90.0, 0.0], [110.0, 0.0]])
    assert not thin.inside(jump).any()
    assert first_crossing(thin, jump) == first_crossing(thin, jump) and first_crossing(thin, jump).segment == 0
    assert first_crossing(zones, np.array([[0.0, 0.0], [50.0, 0.0]])) is None
    start_inside = first_crossing(zones, np.array([[150.0, 150.0], [400.0, 400.0]]))
    assert start_inside is not None and start_inside.point == (150.0, 150.0)


@pytest.mark.parametrize(("doc", "message"), [
    ({"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [1, 0], [0, 1], [0, 0]]]}, "ring"),  # replaced below
    ({"type": "Point", "coordinates": [-5.3, 35.9]}, "not an area"),
    ({"type": "Polygon", "coordinates": [[[500000.0, 3970000.0], [500100.0, 3970000.0], [500100.0, 3970100.0],
                                          [500000.0, 3970000.0]]]}, r"is not \(lon, lat\) in degrees"),
    ({"type": "FeatureCollection", "features": []}, "no features"),
    ({"type": "Polygon", "crs": {"type": "name"}, "coordinates": []}, "'crs' member"),
])
def test_bad_geojson_is_a_clear_error(tmp_path, doc, message):
    if message == "ring":  # near the berth, a ring that is not closed
        doc = {"type": "Polygon", "coordinates": [_lonlat(SQUARE)[:-1]]}
        message = "not closed"
    with pytest.raises(InputFileError, match=message):
        read_no_go(_write(tmp_path, doc), FRAME)


def test_self_intersection_swapped_order_and_short_rings_are_named(tmp_path):
    bowtie = np.array([[100.0, 100.0], [200.0, 200.0], [200.0, 100.0], [120.0, 180.0], [100.0, 100.0]])
    with pytest.raises(InputFileError, match=r"self-intersection at lat 35\.89\d+, lon -5\.31\d+") as e:
        read_no_go(_write(tmp_path, {"type": "Polygon", "coordinates": [_lonlat(bowtie)]}), FRAME)
    assert "zones.geojson" in str(e.value) and "the geometry" in str(e.value)
    swapped = [[b, a] for a, b in _lonlat(SQUARE)]  # lat, lon: valid ranges, thousands of km away
    with pytest.raises(InputFileError, match="km from the berth"):
        read_no_go(_write(tmp_path, {"type": "Polygon", "coordinates": [swapped]}), FRAME)
    tri = _lonlat(SQUARE[[0, 1, 0]])
    with pytest.raises(InputFileError, match="four or more positions"):
        read_no_go(_write(tmp_path, {"type": "Polygon", "coordinates": [tri]}), FRAME)
    with pytest.raises(InputFileError, match="no geodetic frame"):
        read_no_go(_write(tmp_path, {"type": "Polygon", "coordinates": [_lonlat(SQUARE)]}), None)


def test_csv_zones_with_a_hole_and_its_errors(tmp_path):
    hole = np.array([[120.0, 120.0], [120.0, 180.0], [180.0, 180.0], [180.0, 120.0]])
    rows = ["zone,lat,lon,ring"]
    for ring, pts in ((0, SQUARE[:-1]), (1, hole)):
        lat, lon = FRAME.to_geodetic(pts)
        rows += [f"pier,{a:.10f},{b:.10f},{ring}" for a, b in zip(lat, lon)]
    path = tmp_path / "z.csv"
    path.write_text("\n".join(rows) + "\n")
    zones = read_no_go(path, FRAME, clearance=1.0)
    assert zones.names == ("pier",) and zones.zones.area == pytest.approx(1e4 - 3600, rel=1e-7)
    bad = tmp_path / "bad.csv"
    bad.write_text("zone,lat,lon\npier,35.9,-5.3\npier,north,-5.3\n")
    with pytest.raises(InputFileError, match=r"bad\.csv: line 3, column 2 \(lat\): 'north' is not a number"):
        read_no_go(bad, FRAME)
    bad.write_text("name,lat,lon\n")
    with pytest.raises(InputFileError, match="no column 'zone'"):
        read_no_go(bad, FRAME)


def _demos(paths):
    return Demonstrations.from_arrays([np.asarray(p) for p in paths], dt=1.0, labels=[f"d{i}" for i in range(len(paths))])


def test_check_zones_refuses_the_berth_and_crossing_demos_and_warns_on_the_clearance():
    line = np.column_stack([np.linspace(300.0, 0.0, 301), np.full(301, 150.0) * np.linspace(1.0, 0.0, 301)])
    with pytest.raises(InputFileError, match=r"demo 'd0' crosses a zone at sample \d+ \(t = \d+\.00 s\), lat"):
        check_zones(_square_zones(5.0), _demos([line]), FRAME)
    warnings = check_zones(_square_zones(5.0), _demos([line]), FRAME, strict=False)
    assert len(warnings) == 1 and "crosses a zone" in warnings[0]
    near = np.vstack([np.column_stack([np.linspace(300.0, 100.0, 201), np.full(201, 97.0)]),  # 3 m below the square
                      np.column_stack([np.linspace(99.0, 0.0, 100), np.linspace(96.0, 0.0, 100)])])
    assert check_zones(_square_zones(0.0), _demos([near]), FRAME) == []
    (w,) = check_zones(_square_zones(5.0), _demos([near]), FRAME)
    assert "within the 5 m clearance" in w
    start_in = np.column_stack([np.linspace(150.0, 0.0, 151), np.linspace(150.0, 0.0, 151)])
    with pytest.raises(InputFileError, match="starts inside a zone at sample 0"):
        check_zones(_square_zones(0.0), _demos([start_in]), FRAME)
    berth = NoGoZones(((SQUARE - 150.0, ()),), 0.0)
    with pytest.raises(InputFileError, match="contains the berth"):
        check_zones(berth, _demos([near]), FRAME)


def test_the_bundled_harbour_fits_the_bundled_logs():
    """The generator's land: no demo (nor the engine-off drift) touches it or its default
    clearance outside the berth's disc, the berth lies at its quay, a straight run across
    the entrance's land does."""
    for name in ("entry", "engine_off"):
        prep = prepare_log(read_log([example_path(name)]), PrepOptions(state="xy"))
        zones = read_no_go(example_path("harbour"), prep.local_frame)
        assert zones.clearance == default_clearance() == pytest.approx(6.75)
        assert check_zones(zones, prep.demos, prep.local_frame) == []
        assert 5.0 < zones.target_distance() < 15.0
    assert first_crossing(zones, np.array([[900.0, -100.0], [0.0, -100.0]])) is not None


def test_random_start_crossings_match_a_path_by_path_recount():
    from problems import toy

    model = toy.planted_model()
    demos = toy.planted_demos(model)
    x, _ = demos.stacked()
    lo, hi = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    mid, span = (lo + hi) / 2, (hi - lo)
    wall = np.array([[-0.05, -0.5], [0.05, -0.5], [0.05, 0.5], [-0.05, 0.5], [-0.05, -0.5]]) * span + mid
    zones = NoGoZones(((wall, ()),), 0.01 * float(span.max()))
    dt = demos.shortest_period()
    tol = 0.01 * float(span.max())
    report = crossings_from_random_starts(model, demos, zones, n_starts=40, dt=dt, seed=2, tolerance=tol)
    from clfgmr.zones import random_starts_outside

    starts = random_starts_outside(zones, model, demos, 40, seed=2)
    assert not zones.inside(starts[:, :2]).any()
    n = int(np.ceil(report.horizon / dt))
    paths = model.rollout(starts, dt, n)
    recount = [first_crossing(zones, p[:, :2]) is not None for p in paths]
    assert report.fraction_entering == pytest.approx(np.mean(recount))
    assert len(report.entries) == sum(recount)
    assert 0 < report.fraction_entering < 1  # the wall stands across part of the flow, not all of it
    arrived = [not c and np.linalg.norm(p[-1, :2]) <= tol for c, p in zip(recount, paths)]
    assert report.fraction_arriving == pytest.approx(np.mean(arrived))
