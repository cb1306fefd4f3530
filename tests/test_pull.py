"""The corridor pull and the floor on P0's eigenvalues.

Known answers:

* the pieces of a straight demonstration at constant speed lie on it, their normals are the
  unit normals of its course and their caps its speed;
* the pull equals an independent numpy implementation of its formula
  (:class:`clfgmr.CorridorPull`) at random states; along a single straight corridor it is the
  closed form ``sigma(x) chi(x) cap s(-delta / (cap T)) n`` of the offset ``delta``, for both
  saturations ``s`` (``tanh`` and its clamped Pade form);
* on random models with a pull, ``dV/dt < 0`` off the target and ``b . (v_gmr + u) =
  min(b . (v_gmr + c), -rho)`` (Sontag's switch acts on the pulled field), ``f(0) = 0`` and the
  pull is ``O(|x|^2)`` at the target;
* model files carry the pull (schema 3; 6 with the rational saturation) and refuse what an older
  or newer reader would misread;
* a fit with ``p0_floor`` has every eigenvalue of ``P0`` at least the floor and trace ``d``.
"""

from __future__ import annotations

import dataclasses
import json
import math

import casadi as ca
import numpy as np
import pytest

from clfgmr import CorridorPull, Demonstrations, FitOptions, ModelFileError, fit, load_model, save_model
from clfgmr.fit._corridor import pull_pieces
from clfgmr.fit._layout import Layout
from problems import toy

from helpers import quick_options, rehash


def _numpy_pull(pull: CorridorPull, x: np.ndarray) -> np.ndarray:
    """The pull's formula, written again in numpy (physical units), (n, d) -> (n, d)."""
    i, j = pull.components
    p, nrm, cap = np.array(pull.points), np.array(pull.normals), np.array(pull.caps)
    xy = x[:, [i, j]]
    q = -np.sum((xy[:, None, :] - p[None]) ** 2, axis=2) / (2 * pull.length**2)
    w = np.exp(q - q.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    reach = 1 - np.prod(1 - np.exp(q), axis=1)
    cross = np.sum(nrm[None] * (p[None] - xy[:, None, :]), axis=2)
    y = cross / (cap * pull.time)
    yc = np.clip(y, -3.0, 3.0)
    mag = w * cap * (np.tanh(y) if pull.saturation == "tanh" else yc * (27 + yc**2) / (27 + 9 * yc**2))
    r2 = np.sum(xy**2, axis=1)
    c = (r2 / (r2 + pull.radius**2) * reach)[:, None] * np.einsum("nk,kc->nc", mag, nrm)
    out = np.zeros_like(x)
    out[:, i], out[:, j] = c[:, 0], c[:, 1]
    return out


def _pull_of(model, x):
    """The model's pull at physical states x (n, d), physical units, through its internal term."""
    s = model.scaling
    term = model.loop_settings().pull.term(ca.DM(np.ascontiguousarray((x / s.position_scale).T)))
    return np.array(term).T * s.velocity_scale


def _random_pull(rng, scale, n_pieces=7, saturation="tanh"):
    points = tuple(tuple(v) for v in rng.uniform(-1, 1, (n_pieces, 2)) * scale[:2])
    angles = rng.uniform(0, 2 * np.pi, n_pieces)
    normals = tuple((math.cos(a), math.sin(a)) for a in angles)
    caps = tuple(rng.uniform(0.2, 2.0, n_pieces) * float(np.mean(scale[:2])))
    return CorridorPull((0, 1), points, normals, caps, length=0.4 * float(np.mean(scale[:2])), time=0.7,
                        radius=0.1 * float(np.mean(scale[:2])), saturation=saturation)


def _states(model, n=3000, seed=0):
    rng = np.random.default_rng(seed)
    scale = model.scaling.position_scale
    return np.vstack([rng.uniform(-1.5, 1.5, (n // 2, model.n_dims)) * scale,
                      rng.uniform(-20, 20, (n - n // 2, model.n_dims)) * scale])


def test_pieces_of_a_straight_demo_lie_on_it():
    t = np.arange(0, 100.0, 0.5)
    course = np.array([3.0, -4.0]) / 5.0
    x = np.outer(t[-1] - t, -2.0 * course)  # along the course at 2 units/s, ends at the origin
    demos = Demonstrations.from_arrays([x], times=[t])
    points, normals, speeds = pull_pieces(demos, (0, 1), 25.0)
    assert len(points) == 7  # 199 units of path: 7 pieces of at least 25, centred in their stretch
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), (np.arange(7)[::-1] + 0.5) * 199.0 / 7, rtol=1e-9)
    for p, n in zip(points, normals):
        assert abs(course[0] * p[1] - course[1] * p[0]) < 1e-9  # on the line through the origin along the course
        assert abs(np.dot(n, course)) < 1e-12 and math.isclose(math.hypot(*n), 1.0)
    np.testing.assert_allclose(speeds, 2.0, rtol=1e-9)


@pytest.mark.parametrize("seed, saturation", [(0, "tanh"), (1, "tanh"), (0, "rational"), (1, "rational")])
def test_the_pull_is_its_formula(seed, saturation):
    rng = np.random.default_rng(seed)
    base = toy.random_model(3, 5, 1, seed=seed)
    model = dataclasses.replace(base, pull=_random_pull(rng, base.scaling.position_scale, saturation=saturation))
    x = _states(model, seed=seed)
    np.testing.assert_allclose(_pull_of(model, x), _numpy_pull(model.pull, x), rtol=1e-10, atol=1e-12)


def test_the_rational_saturation_is_a_bounded_odd_increasing_c1_tanh():
    """The clamped Pade form: odd, increasing, slope 1 at 0, exactly 1 with slope 0 from 3 on
    (so continuously differentiable there), within 0.024 of tanh."""
    from clfgmr.field import saturate

    y = ca.SX.sym("y")
    s = saturate(y, "rational")
    f = ca.Function("s", [y], [s, ca.jacobian(s, y)])
    half = np.linspace(0, 8, 8001)
    grid = np.concatenate([-half[::-1], half])
    value, slope = (np.array(out).ravel() for out in f.map(grid.size)(grid))
    np.testing.assert_array_equal(value, -value[::-1])
    assert np.all(np.diff(value) >= 0) and np.all(np.abs(value) <= 1.0)
    assert np.all(value[grid >= 3] == 1.0) and np.all(slope[np.abs(grid) >= 3] == 0.0)
    assert abs(float(f(0.0)[1]) - 1.0) < 1e-15 and abs(float(f(3 - 1e-6)[1])) < 1e-10
    assert np.max(np.abs(value - np.tanh(grid))) < 0.024


@pytest.mark.parametrize("saturation, s", [("tanh", np.tanh), ("rational", lambda y: np.clip(y, -3, 3) * (27 + np.clip(y, -3, 3) ** 2)
                                                                     / (27 + 9 * np.clip(y, -3, 3) ** 2))])
def test_along_a_straight_corridor_the_pull_is_the_closed_form(saturation, s):
    n = 12
    points = tuple((-100.0 * k - 50.0, 0.0) for k in range(n))  # the east axis, course towards +east
    pull = CorridorPull((0, 1), points, ((0.0, 1.0),) * n, (2.0,) * n, length=100.0, time=10.0, radius=5.0,
                        saturation=saturation)
    model = dataclasses.replace(toy.random_model(2, 3, 1, seed=5), pull=pull)
    delta = np.array([-30.0, -3.0, 0.0, 0.5, 3.0, 30.0])
    x = np.column_stack([np.full(delta.size, -600.0), delta])  # 30 m north is pulled south, at most 2 m/s
    sigma = (600.0**2 + delta**2) / (600.0**2 + delta**2 + 25.0)
    along = np.array([p[0] for p in points]) + 600.0  # each piece's distance along the corridor
    chi = 1 - np.prod(1 - np.exp(-(along[None, :] ** 2 + delta[:, None] ** 2) / (2 * 100.0**2)), axis=1)
    expected = sigma * chi * 2.0 * s(-delta / 20.0)
    got = _pull_of(model, x)
    np.testing.assert_allclose(got[:, 1], expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got[:, 0], 0.0, atol=1e-15)
    assert abs(got[4, 1] + 3.0 / 10.0) < 0.01  # small offsets return at the rate 1 / T
    far = _pull_of(model, np.array([[-600.0, 500.0]]))  # five lengths off the corridor: no pull
    assert np.all(np.abs(far) < 1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_pulled_loop_keeps_the_decrease_and_the_rest(seed):
    rng = np.random.default_rng(seed)
    base = toy.random_model(2, 6, 1, seed=seed)
    model = dataclasses.replace(base, pull=_random_pull(rng, base.scaling.position_scale), rest_at_target=True)
    x = _states(model, seed=seed + 3)
    xs = ca.SX.sym("x", model.n_dims)
    e = model.expressions(xs)
    grad = ca.jacobian(e["V"], xs)
    fn = ca.Function("f", [xs], [ca.mtimes(grad, e["v"]), ca.mtimes(grad, e["v_gmr"]), e["V"]]).map(len(x))
    vdot, a_gmr, _ = (np.array(r).ravel() for r in fn(ca.DM(np.ascontiguousarray(x.T))))
    assert np.all(vdot < 0)
    pull = _pull_of(model, x)
    b = np.array(ca.Function("g", [xs], [grad]).map(len(x))(ca.DM(np.ascontiguousarray(x.T)))).reshape(len(x), -1)
    a_pulled = a_gmr + np.sum(b * pull, axis=1)
    # the switch acts on the pulled field: where it already decreases V fast, f is exactly v_gmr + c
    np.testing.assert_array_less(vdot, np.minimum(a_pulled, 0) + 1e-12 * np.abs(a_pulled) + 1e-300)
    big = np.linalg.norm(pull, axis=1) > 0.3 * np.linalg.norm(model.gmr_velocity(x), axis=1)
    assert big.sum() > 50  # the pull is not negligible next to the GMR on many of these states
    # rest at the target: f(0) = 0 and the pull is O(|x|^2) there
    assert np.all(np.abs(model.velocity(np.zeros((1, 2)))) < 1e-12)  # the GMR's rest, to rounding; the pull is 0
    r = model.pull.radius
    small = np.array([[1e-3 * r, 0.0], [0.0, 1e-4 * r]])
    np.testing.assert_array_less(np.linalg.norm(_pull_of(model, small), axis=1),
                                 np.sum(small**2, axis=1) / r**2 * max(model.pull.caps) * 1.0001)


def _pulled_model(seed=0):
    rng = np.random.default_rng(seed)
    base = toy.random_model(2, 4, 1, seed=seed)
    return dataclasses.replace(base, pull=_random_pull(rng, base.scaling.position_scale))


def test_model_files_carry_the_pull_in_version_3(tmp_path):
    model = _pulled_model()
    path = save_model(model, tmp_path / "m.json")
    doc = json.loads(path.read_text())
    assert doc["schema_version"] == 3 and len(doc["model"]["corridor_pull"]["points"]) == 7
    again = load_model(path)
    assert again.pull == model.pull
    x = _states(model, 200)
    np.testing.assert_array_equal(again.velocity(x), model.velocity(x))
    # without a pull the file stays readable by older clfgmr
    plain = save_model(dataclasses.replace(model, pull=None), tmp_path / "plain.json")
    assert json.loads(plain.read_text())["schema_version"] == 1


def test_the_rational_saturation_is_a_version_6_file_and_tanh_files_keep_their_hash(tmp_path):
    tanh_model = _pulled_model()
    rational = dataclasses.replace(tanh_model, pull=dataclasses.replace(tanh_model.pull, saturation="rational"))
    path = save_model(rational, tmp_path / "a.json")
    doc = json.loads(path.read_text())
    assert doc["schema_version"] == 6 and doc["model"]["corridor_pull"]["saturation"] == "rational"
    again = load_model(path)
    assert again.pull.saturation == "rational"
    x = _states(rational, 200)
    np.testing.assert_array_equal(again.velocity(x), rational.velocity(x))
    assert not np.allclose(rational.velocity(x), tanh_model.velocity(x))  # another field
    # a tanh pull writes no saturation key: its file is the version 3 file of before, hash included
    old = json.loads(save_model(tanh_model, tmp_path / "t.json").read_text())
    assert old["schema_version"] == 3 and "saturation" not in old["model"]["corridor_pull"]
    assert old["sha256"] == json.loads(save_model(load_model(tmp_path / "t.json"), tmp_path / "t2.json").read_text())["sha256"]
    # an older reader would evaluate tanh: a version 3-5 file cannot name the saturation
    doc["schema_version"] = 5
    rehash(doc)
    (tmp_path / "b.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="version 5 file cannot hold corridor_pull.saturation"):
        load_model(tmp_path / "b.json")


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.__setitem__("schema_version", 2), "version 2 file cannot hold corridor_pull"),
    (lambda d: d["model"].__setitem__("obstacles", []), "unknown model key 'obstacles'"),
    (lambda d: d["model"]["corridor_pull"]["normals"].__setitem__(0, [1.0, 1.0]), "not a unit vector"),
    (lambda d: d["model"]["corridor_pull"]["caps"].pop(), "as many normals and caps as points"),
    (lambda d: d["model"]["corridor_pull"].__setitem__("time", -1), "pull time"),
    (lambda d: d["model"]["corridor_pull"]["points"].__setitem__(2, [1.0, "x"]), r"pull points\[2\] must be two finite numbers"),
    (lambda d: d["model"].__setitem__("corridor_pull", [1]), "'corridor_pull' must be an object"),
    (lambda d: d["model"]["corridor_pull"].__setitem__("saturaton", "tanh"), "unknown corridor_pull key 'saturaton'"),
    (lambda d: (d.__setitem__("schema_version", 6), d["model"]["corridor_pull"].__setitem__("saturation", "erf")),
     "pull saturation"),
])
def test_bad_pulls_in_model_files_are_refused(tmp_path, edit, match):
    path = save_model(_pulled_model(), tmp_path / "m.json")
    doc = json.loads(path.read_text())
    edit(doc)
    rehash(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=match):
        load_model(path)


def test_invalid_pulls_are_refused():
    ok = dict(components=(0, 1), points=((1.0, 2.0),), normals=((0.0, 1.0),), caps=(1.0,), length=5.0, time=2.0)
    CorridorPull(**ok)
    for change, match in [({"components": (0,)}, "plane of two"), ({"normals": ((0.6, 0.6),)}, "unit vector"),
                          ({"points": ((1.0, math.nan),)}, "finite"), ({"caps": (0.0,)}, "pull cap"),
                          ({"length": 0.0}, "pull length"), ({"points": ()}, "at least one")]:
        with pytest.raises(ValueError, match=match):
            CorridorPull(**{**ok, **change})
    with pytest.raises(ValueError, match="beyond the 2 dimensions"):
        dataclasses.replace(toy.random_model(2, 3, 1), pull=CorridorPull(**{**ok, "components": (1, 2)}))


def test_p0_of_the_layout_has_its_floor():
    rng = np.random.default_rng(0)
    layout = Layout(3, 2, 1, p0_floor=0.25)
    r0 = np.tril(rng.normal(size=(3, 3)))
    r0 *= math.sqrt(3) / np.linalg.norm(r0)  # the fit's |R0|_F^2 = d
    p0 = layout.p0(r0)
    np.testing.assert_allclose(np.array(layout.p0(ca.DM(r0))), p0, rtol=1e-14)
    assert math.isclose(np.trace(p0), 3.0) and np.linalg.eigvalsh(p0).min() >= 0.25 - 1e-12
    np.testing.assert_array_equal(Layout(3, 2, 1).p0(r0), r0 @ r0.T)  # no floor: the paper's P0


def test_a_fit_with_a_pull_and_a_floor():
    demos, _ = toy.linear_spiral(n_samples=150)
    scale = float(np.max(np.abs(demos.stacked()[0])))
    model = fit(demos, quick_options(corridor_pull=0.5, p0_floor=0.3, rest_at_target=True, max_iter=60))
    assert model.pull is not None and model.pull.time == 0.5 and len(model.pull.points) >= 3
    assert model.pull.saturation == "tanh"  # fit()'s default
    cheap = fit(demos, quick_options(corridor_pull=0.5, pull_saturation="rational", max_iter=5))
    assert cheap.pull.saturation == "rational" and cheap.pull.points == model.pull.points
    eig = np.linalg.eigvalsh(model.p0)
    assert eig.min() >= 0.3 - 1e-9 and math.isclose(eig.sum(), 2.0, rel_tol=1e-9)
    # J the fit reports (the pull precomputed at the data) is the model's field on the data
    x, v = demos.stacked()
    s = model.scaling
    r = (v - model.velocity(x)) / s.velocity_scale
    assert math.isclose(float(np.sum(r**2) / (2 * len(x))), model.fit_result.objective, rel_tol=1e-6)
    assert np.all(np.abs(model.velocity(np.zeros((1, 2)))) < 1e-12 * scale)
    with pytest.raises(ValueError, match="more than 1000; give a longer corridor_pull"):
        fit(demos, quick_options(corridor_pull=0.5, pull_spacing=1e-4, max_iter=5))
    with pytest.raises(ValueError, match="plane"):
        fit(Demonstrations.from_arrays([np.linspace([1.0], [0.0], 50)], dt=0.1), FitOptions(n_gaussians=1, corridor_pull=1.0))
