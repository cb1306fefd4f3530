"""No-go zones: reading GeoJSON/CSV against planted polygons, the keep-out region against closed
forms (distance to a rectangle), the exact segment test, the checks against demonstrations, and
the random-start crossing count against a path-by-path recount."""

from __future__ import annotations

import dataclasses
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


# -- the field keeps out of the zones ------------------------------------------------------------

def _barrier_fn(term):
    import casadi as ca

    from clfgmr.modulation import barrier

    pe, pn = ca.SX.sym("e"), ca.SX.sym("n")
    return ca.Function("h", [pe, pn], list(barrier(pe, pn, term.segments, term.clearance, term.berth_radius, term.ramp,
                                                     term.sigma, term.margin, term.influence)))


def test_barrier_is_a_soft_distance_below_the_exact_one():
    """``h = softmin_i d_i - c - margin`` against the closed-form distance to a rectangle: at
    least ``d - c - margin - sigma ln 5`` (four edges and the floor) everywhere, at most ``d - c -
    margin`` within ``r_1``, at least the influence beyond it, with a unit gradient away from the
    zone outside its corners' reach."""
    from clfgmr.modulation import barrier_cutoff

    zones = NoGoZones(((SQUARE + 1000.0, ()),), 5.0)
    term = zones.modulation(sigma=0.5, influence=30.0)
    h_fn = _barrier_fn(term)
    pts = np.random.default_rng(0).uniform(1000.0, 1300.0, (500, 2))
    d = _rect_distance(pts, (1100.0, 1100.0), (1200.0, 1200.0))
    pts, d = pts[d > 1.0], d[d > 1.0]
    h = np.array([float(h_fn(p[0], p[1])[0]) for p in pts])
    m = term.margin
    assert m == pytest.approx(0.5)  # max(sigma, c / 20)
    r1, _ = barrier_cutoff(term.influence, term.clearance, term.margin, term.sigma, len(term.segments))
    inner = d <= r1
    assert inner.sum() > 50 and (~inner).sum() > 50
    assert np.all(h[inner] <= d[inner] - 5.0 - m + 1e-9) and np.all(h >= d - 5.0 - m - 0.5 * np.log(len(term.segments) + 1) - 1e-9)
    assert np.all(h[~inner] >= term.influence - 1e-9)
    assert np.any(h[inner] > d[inner] - 5.0 - m - 0.5 * np.log(4))  # the bounds are not loose
    # straight out of the middle of an edge: the gradient is the edge's outward normal
    _, he, hn = (float(v) for v in h_fn(1150.0, 1210.0))
    assert (he, hn) == pytest.approx((0.0, 1.0), abs=1e-9)
    # the stated gradient is h's (CasADi's derivative of the expression), also where edges fade out
    import casadi as ca

    e, n = ca.SX.sym("e"), ca.SX.sym("n")
    h_sym, he_sym, hn_sym = h_fn(e, n)
    check = ca.Function("g", [e, n], [ca.jacobian(h_sym, ca.vertcat(e, n)), ca.horzcat(he_sym, hn_sym)])
    _, r2 = barrier_cutoff(term.influence, term.clearance, term.margin, term.sigma, len(term.segments))
    fading = 0
    for p, dp in zip(pts, d):
        ad, stated = (np.array(v).ravel() for v in check(p[0], p[1]))
        np.testing.assert_allclose(stated, ad, rtol=1e-9, atol=1e-12)
        fading += r1 < dp < r2
    assert fading > 10


def _planted_with_wall(**kwargs):
    from problems import toy

    model = toy.planted_model()
    demos = toy.planted_demos(model)
    wall = np.array([[-0.66, 0.05], [-0.55, 0.05], [-0.55, 0.6], [-0.66, 0.6], [-0.66, 0.05]])
    zones = NoGoZones(((wall, ()),), 0.08)
    return model, demos, zones, dataclasses.replace(model, no_go=zones.modulation(influence=0.2, **kwargs))


def test_modulation_never_speeds_up_leaves_the_field_alone_away_from_the_zones_and_meets_the_barrier_bound():
    model, _, zones, mz = _planted_with_wall()
    term = mz.no_go
    h_fn = _barrier_fn(term)
    pts = np.random.default_rng(1).uniform([-1.2, -0.3], [0.2, 1.0], (3000, 2))
    f, fm = model.velocity(pts), mz.velocity(pts)
    assert np.all(np.linalg.norm(fm, axis=1) <= np.linalg.norm(f, axis=1) * (1 + 1e-12))
    hs = np.array([[float(v) for v in h_fn(p[0], p[1])] for p in pts])
    h, grad = hs[:, 0], hs[:, 1:]
    far = h >= term.influence
    assert far.sum() > 1000 and np.array_equal(fm[far], f[far])  # exactly: the term is not evaluated there
    band = (h >= 0) & (h < term.influence)
    assert band.sum() > 50
    normal_speed = np.sum(grad * fm, axis=1)
    bound = -(h / term.influence) * np.linalg.norm(f, axis=1) * np.linalg.norm(grad, axis=1)
    assert np.all(normal_speed[band] >= bound[band] - 1e-12)
    # where the field points away from the wall it is not changed
    away = band & (np.sum(grad * f, axis=1) > 0)
    assert away.any() and np.array_equal(fm[away], f[away])
    assert np.array_equal(mz.velocity(np.zeros(2)), model.velocity(np.zeros(2)))  # the target is far from the wall


def test_the_edge_grid_is_shapelys_distance_and_each_cells_edges_give_the_whole_barrier():
    """The grid the C switches over: in a cell of case 0 every point is farther than ``r_1``
    from every edge (shapely's distance) and the modulation returns ``f`` bit for bit; in a
    near cell the edges it leaves out are farther than ``r_2`` and the barrier of its edges
    alone is the whole barrier, bit for bit. Not vacuous: without one of a cell's edges the
    barrier changes."""
    import casadi as ca
    import shapely

    from clfgmr.zones import edge_grid

    model, _, zones, mz = _planted_with_wall()
    loop = mz.loop_settings().modulation
    r1, r2 = loop.cutoff()
    assert r1 == pytest.approx(loop.influence + loop.clearance + loop.margin + loop.sigma * np.log(len(loop.segments) + 1))
    grid = edge_grid(loop.segments, (r1, r2), cells=16)
    pts = np.random.default_rng(5).uniform([-1.2, -0.3], [0.2, 1.0], (4000, 2))
    case = grid.case_of(pts)
    lines = shapely.linestrings(np.asarray(loop.segments).reshape(-1, 2, 2))
    dist = shapely.distance(shapely.points(pts)[:, None], lines[None, :])  # (points, edges)
    far = case == 0
    assert far.sum() > 1000 and (~far).sum() > 300 and len(set(case[~far])) >= 2
    assert np.all(dist[far].min(axis=1) >= r1)
    f, fm = model.velocity(pts), mz.velocity(pts)
    assert np.array_equal(fm[far], f[far])
    assert not np.array_equal(fm[~far], f[~far])  # and it does act near the wall
    x = ca.SX.sym("x", 2)
    xi = x / ca.DM(mz.scaling.position_scale)
    whole = ca.Function("b", [x], list(loop.barrier_at(xi)))
    dropped = 0
    for k, edges in enumerate(grid.subsets, start=1):
        here = pts[case == k]
        if not len(here):
            continue
        left_out = [e for e in range(len(loop.segments)) if e not in edges]
        assert np.all(dist[case == k][:, left_out] >= r2)
        part = ca.Function("p", [x], list(loop.barrier_at(xi, edges)))
        want = np.vstack([np.array(v) for v in whole.map(len(here))(here.T)])  # (3, points)
        got = np.vstack([np.array(v) for v in part.map(len(here))(here.T)])
        near = dist[case == k][:, list(edges)].min(axis=1) < r2
        np.testing.assert_array_equal(got[:, near], want[:, near])
        assert np.all(got[0, ~near] >= loop.influence) and np.all(want[0, ~near] >= loop.influence)  # w = 0 both
        if len(edges) > 1 and near.any():  # a cell without its nearest edges is another barrier
            fewer = ca.Function("q", [x], list(loop.barrier_at(xi, edges[1:])))
            dropped += not np.array_equal(np.vstack([np.array(v) for v in fewer.map(len(here))(here.T)]), want)
    assert dropped >= 1


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_rollouts_of_the_modulated_field_keep_out_of_the_zones(method):
    """Random starts outside the keep-out region: the planted field runs a fifth of them into a
    wall across its flow; with the zones in the field none meets it (exact segment test), at the
    demos' period and twice it."""
    model, demos, zones, mz = _planted_with_wall()
    dt = demos.shortest_period()
    before = crossings_from_random_starts(model, demos, zones, n_starts=200, dt=dt, method=method, tolerance=0.01)
    assert before.fraction_entering > 0.05
    for step in (dt, 2 * dt):
        after = crossings_from_random_starts(mz, demos, zones, n_starts=200, dt=step, method=method, tolerance=0.01)
        assert after.fraction_entering == 0.0, (step, after.entries[:3])
        assert after.fraction_arriving >= 0.95


def test_no_go_term_round_trips_through_the_model_file(tmp_path):
    from clfgmr import load_model, save_model
    from clfgmr.modelfile import model_document

    _, _, zones, mz = _planted_with_wall()
    path = save_model(mz, tmp_path / "m.json")
    assert model_document(mz)["schema_version"] == 5
    back = load_model(path)
    assert back.no_go == mz.no_go
    x = np.random.default_rng(2).uniform(-1, 1, (50, 2))
    np.testing.assert_array_equal(back.velocity(x), mz.velocity(x))
    got = NoGoZones.of_model(back)
    assert got is not None and got.clearance == zones.clearance and got.zones.equals(zones.zones)
    doc = json.loads(path.read_text())
    doc["schema_version"] = 4
    (tmp_path / "old.json").write_text(json.dumps(doc))
    with pytest.raises(Exception, match="version 4 file cannot hold no_go|sha256|hash"):
        load_model(tmp_path / "old.json")


def test_certificate_checks_the_modulation():
    from clfgmr.certify import certify

    _, _, _, mz = _planted_with_wall()
    cert = certify(mz, n_points=5000)
    names = {c.name: c for c in cert.checks}
    assert cert.passed, [c for c in cert.checks if not c.passed]
    assert names["no_go_barrier"].passed and "states within h_i" in names["no_go_barrier"].note
    assert "before the no-go modulation" in names["decrease"].formula
    assert cert.facts["no_go"]["segments"] == 4
