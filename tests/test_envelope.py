"""Structural guarantees added to Sontag's formula: a speed envelope and an exponential rate.

Known answers, checked on random valid models (not fitted ones, so that nothing but the
structure can make them hold): with ``f = s(x) (v_gmr + u)``,

* ``|f_g(x)| < limit_g`` for every group ``g`` and every ``x`` (far from the data too; to
  rounding: ``<= limit_g (1 + 1e-12)`` where the factor's ``(1 + q^8)^(1/8)`` rounds to ``q``);
* ``dV/dt = grad V . f < 0`` off the target (``s > 0`` keeps the sign);
* with a decay rate ``lambda`` and no envelope, ``dV/dt <= -lambda V`` (Sontag's switch on
  ``a + lambda V``), and ``f(0) = 0`` still.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from clfgmr import FitOptions, SpeedEnvelope, fit, load_model, save_model
from clfgmr.field import Envelope
from problems import toy

from helpers import quick_options, rehash


def _vdot(model, x):
    """dV/dt = grad V(x) . f(x) for physical states x (n, d), by CasADi's exact Jacobian."""
    xs = ca.SX.sym("x", model.n_dims)
    e = model.expressions(xs)
    fn = ca.Function("vdot", [xs], [ca.mtimes(ca.jacobian(e["V"], xs), e["v"]), e["V"]]).map(len(x))
    vdot, v = fn(ca.DM(np.ascontiguousarray(x.T)))
    return np.array(vdot).ravel(), np.array(v).ravel()


def _states(model, n=6000, seed=0):
    rng = np.random.default_rng(seed)
    scale = model.scaling.position_scale
    near = rng.uniform(-1.5, 1.5, (n // 2, model.n_dims)) * scale
    far = rng.uniform(-40, 40, (n - n // 2, model.n_dims)) * scale
    return np.vstack([near, far])


def test_the_envelope_factor_is_the_smooth_cap():
    env = Envelope(((0, 1),), (0.5, 0.5), sharpness=8)
    f = ca.DM([[0.0, 1.0, 2.0, 100.0], [0.0, 0.0, 0.0, 0.0]])  # speeds over the limit: 0, 0.5, 1, 50
    s = np.array(env.scale(f)).ravel()
    np.testing.assert_allclose(s, (1 + np.array([0.0, 0.5, 1.0, 50.0]) ** 8) ** (-1 / 8), rtol=1e-14)
    assert s[1] > 0.997 and np.all(np.array([0.0, 1.0, 2.0, 100.0]) * s < 2.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_envelope_bounds_every_group_and_keeps_the_sign(seed):
    base = toy.random_model(3, 6, 1, seed=seed)
    speed = np.linalg.norm(base.velocity(_states(base))[:, :2], axis=1)
    limits = (0.05 * float(np.max(speed)), 0.2)  # far below what the field does off the data
    model = dataclasses.replace(base, envelope=SpeedEnvelope(((0, 1), (2,)), limits))
    x = _states(model, seed=seed + 10)
    f = model.velocity(x)
    # strictly below in exact arithmetic; far out (1 + q^8)^(1/8) rounds to q, so the cap is
    # met to the last bit there
    assert np.max(np.linalg.norm(f[:, :2], axis=1)) <= limits[0] * (1 + 1e-12)
    assert np.max(np.abs(f[:, 2])) <= limits[1] * (1 + 1e-12)
    vdot, v = _vdot(model, x)
    assert np.all(vdot < 0) and np.all(v > 0)
    # where the guidance is slow the envelope leaves it (almost) alone: s >= 0.99 below 50 % of a limit
    slow = np.linalg.norm(base.velocity(x)[:, :2], axis=1) < 0.5 * limits[0]
    slow &= np.abs(base.velocity(x)[:, 2]) < 0.5 * limits[1]
    assert slow.any()
    np.testing.assert_allclose(f[slow], base.velocity(x[slow]), rtol=1e-2)


@pytest.mark.parametrize("seed", [0, 3])
def test_the_decay_rate_is_a_lower_bound_on_the_decrease(seed):
    rate = 0.3
    model = dataclasses.replace(toy.random_model(2, 5, 1, seed=seed), decay_rate=rate)
    x = _states(model, seed=seed)
    vdot, v = _vdot(model, x)
    assert np.all(vdot <= -rate * v * (1 - 1e-9))
    # without the rate the same model decreases V more slowly somewhere: the bound is not vacuous
    plain, _ = _vdot(dataclasses.replace(model, decay_rate=None), x)
    assert np.any(plain > -rate * v)
    np.testing.assert_array_equal(model.velocity(np.zeros(2)), model.gmr_velocity(np.zeros(2)))  # u(0) = 0


def test_model_files_carry_rate_and_envelope_in_version_2(tmp_path):
    import json

    model = dataclasses.replace(toy.random_model(3, 4, 1, seed=5), decay_rate=0.1,
                                envelope=SpeedEnvelope(((0, 1), (2,)), (2.5, 0.4), sharpness=6))
    save_model(model, tmp_path / "m.json")
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["schema_version"] == 2 and doc["model"]["envelope"]["limits"] == [2.5, 0.4]
    back = load_model(tmp_path / "m.json")
    assert back.decay_rate == 0.1 and back.envelope == model.envelope
    x = _states(model, n=200)
    np.testing.assert_array_equal(back.velocity(x), model.velocity(x))
    save_model(toy.planted_model(), tmp_path / "plain.json")
    assert json.loads((tmp_path / "plain.json").read_text())["schema_version"] == 1  # readable by older clfgmr


def test_fit_sets_limits_from_the_demonstrations():
    demos = toy.planted_demos()
    opts = quick_options(n_gaussians=3, speed_envelope=1.25, decay_rate="auto", rest_at_target=True)
    model = fit(demos, opts)
    _, v = demos.stacked()
    assert model.envelope.groups == ((0, 1),)
    assert model.envelope.limits[0] == pytest.approx(1.25 * np.max(np.linalg.norm(v, axis=1)), rel=1e-12)
    duration = max(t[-1] - t[0] for t in demos.times)
    assert model.decay_rate == pytest.approx(1 / duration, rel=1e-12)
    grid = _states(model)
    assert np.max(np.linalg.norm(model.velocity(grid), axis=1)) <= model.envelope.limits[0] * (1 + 1e-12)
    assert np.max(np.abs(model.velocity(np.zeros(2)))) < 1e-12  # rest at the target


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"speed_envelope": 0.9}, "speed_envelope"),
    ({"decay_rate": -1.0}, "decay_rate"),
    ({"decay_rate": "fast"}, "decay_rate"),
    ({"speed_groups": ((0, 1), (1,))}, "speed_groups"),
    ({"speed_groups": ((),)}, "speed_groups"),
    ({"speed_groups": ((0, 2.9),)}, "speed_groups"),  # not silently read as component 2
    ({"margin_components": (0, 0)}, "margin_components"),
])
def test_invalid_rate_and_envelope_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FitOptions(**kwargs)


def test_the_fit_derivatives_are_finite_at_the_target_with_rate_and_envelope():
    """Vessel demos end exactly at the target; the residual Jacobian there must be finite."""
    from clfgmr.field import LoopSettings
    from clfgmr.fit import Layout
    from clfgmr.fit._nlp import residual_jacobian

    layout = Layout(2, 3, 1, rest_at_target=True)
    rng = np.random.default_rng(0)
    theta = rng.normal(size=layout.size)
    theta[layout.diagonal_mask()] = np.abs(theta[layout.diagonal_mask()]) + 0.5
    theta[layout.slices()["priors"]] = np.abs(theta[layout.slices()["priors"]]) + 0.1
    x = np.vstack([np.zeros((1, 2)), rng.normal(size=(4, 2))])
    v = rng.normal(size=(5, 2))
    settings = LoopSettings(0.1, decay=0.5, envelope=Envelope(((0, 1),), (2.0, 2.0)))
    factors = residual_jacobian(layout, x, v, settings, None)
    jac, chain = factors.stacked(theta), np.array(factors.chain(theta))
    assert np.all(np.isfinite(jac)) and np.abs(jac).max() > 0
    assert np.all(np.isfinite(chain))


def _vdot_parts(model, x):
    """(grad V . f, grad V) for physical states x (n, d), by CasADi's exact Jacobian."""
    xs = ca.SX.sym("x", model.n_dims)
    e = model.expressions(xs)
    grad = ca.jacobian(e["V"], xs)
    fn = ca.Function("parts", [xs], [ca.mtimes(grad, e["v"]), grad.T]).map(len(x))
    vdot, g = fn(ca.DM(np.ascontiguousarray(x.T)))
    return np.array(vdot).ravel(), np.array(g).T


@pytest.mark.parametrize("seed", [0, 1])
def test_a_current_below_the_margin_cannot_stop_the_decrease(seed):
    """dV/dt = grad V . (f + c) < 0 for every disturbance |c| < delta sigma(x) on the position:
    the worst c points along grad_P V, so grad V . f + delta sigma |grad_P V| must be < 0."""
    from clfgmr import DisturbanceMargin

    base = toy.random_model(3, 6, 1, seed=seed)
    near = _states(base, n=400, seed=seed)[:200]
    delta, radius = 2.0 * float(np.max(np.linalg.norm(base.velocity(near)[:, :2], axis=1))), 2.0  # beyond its own speed
    model = dataclasses.replace(base, margin=DisturbanceMargin((0, 1), delta, radius))
    x = _states(model, seed=seed + 20)
    vdot, grad = _vdot_parts(model, x)
    dist2 = np.sum(x[:, :2] ** 2, axis=1)
    sigma = dist2 / (dist2 + radius**2)
    worst = vdot + delta * sigma * np.linalg.norm(grad[:, :2], axis=1)
    assert np.all(worst <= 1e-9 * np.abs(vdot))
    plain, _ = _vdot_parts(base, x)
    assert np.any(plain + delta * sigma * np.linalg.norm(grad[:, :2], axis=1) > 0)  # not vacuous
    # the margin is met by moving, never by turning: the heading component is Sontag's alone
    change = model.velocity(x) - base.velocity(x)
    assert np.all(change[:, 2] == 0) and np.max(np.abs(change[:, :2])) > 0
    np.testing.assert_array_equal(model.velocity(np.zeros(3)), base.velocity(np.zeros(3)))  # m(0) = 0
    # near the target the margin changes u by (m/|b|) b_unit, i.e. at most
    # delta sigma(x) max(ps)/min(ps) in physical units: O(|x|^2), continuous
    ps = model.scaling.position_scale
    for r in (1e-2, 1e-4):
        close = np.array([[r, -2 * r, 0.0]])
        sig = 5 * r**2 / (5 * r**2 + radius**2)
        change = np.linalg.norm(model.velocity(close) - base.velocity(close))
        assert change <= delta * sig * ps.max() / ps.min() * (1 + 1e-9)


def test_margin_travels_in_the_model_file(tmp_path):
    import json

    from clfgmr import DisturbanceMargin

    model = dataclasses.replace(toy.random_model(2, 3, 1, seed=6), margin=DisturbanceMargin((0, 1), 0.4, 5.0))
    save_model(model, tmp_path / "m.json")
    assert json.loads((tmp_path / "m.json").read_text())["model"]["margin"] == {"components": [0, 1], "speed": 0.4,
                                                                                 "radius": 5.0}
    assert load_model(tmp_path / "m.json").margin == model.margin


def _coverage_numpy(model, x):
    """psi(x) of clfgmr.gmr.coverage in numpy, at physical states x (n, d)."""
    reg = model.gmm.to_regression()
    xi = x / model.scaling.position_scale
    miss = np.ones(len(x))
    for mu, w in zip(reg.mu_x, reg.precision_chol):
        z = (xi - np.ravel(mu)) @ np.asarray(w).T
        miss *= 1 - np.exp(-0.5 * np.sum(z * z, axis=1))
    return 1 - miss


def _descent_weight_numpy(model, x):
    """w(x) of clfgmr.field.descent_weight in numpy, internal units, for a model without a pull:
    1 / (1 + (max(b . v_gmr, 0) / (|b| c))^2) with b = grad V (CasADi's exact gradient), c = 0.1."""
    xs = ca.SX.sym("x", model.n_dims)
    grad = ca.Function("g", [xs], [ca.jacobian(model.expressions(xs)["V"], xs)]).map(len(x))
    jac = np.array(grad(ca.DM(np.ascontiguousarray(x.T))))  # (1, n d): the rows of every point side by side
    b = jac.reshape(len(x), model.n_dims) * model.scaling.position_scale  # d V / d x_internal
    v = model.gmr_velocity(x) / model.scaling.velocity_scale
    climb = np.maximum(np.sum(b * v, axis=1), 0.0) / np.linalg.norm(b, axis=1) / 0.1
    return 1 / (1 + climb**2)


@pytest.mark.parametrize("seed", [0, 2])
def test_the_gain_on_the_data_is_sontag_with_the_gain_of_each_state(seed):
    """f(x) with rho0_data equals, point by point, the paper's field with the constant gain
    rho0 - (rho0 - rho0_data) psi(x) w(x) (psi, w from numpy; w = 1 for the coverage rule of
    older files): the composition is what it says, and where the GMR climbs V the gain is back to
    rho0 (w -> 0)."""
    base = toy.random_model(2, 5, 1, seed=seed, rho0=0.4)
    model = dataclasses.replace(base, rho0_data=0.04)
    assert model.rho0_data_rule == "climb"
    rng = np.random.default_rng(seed)
    reg = model.gmm.to_regression()
    centres = np.array([np.ravel(m) for m in reg.mu_x]) * model.scaling.position_scale
    x = np.vstack([centres + rng.normal(scale=0.3, size=centres.shape) * model.scaling.position_scale,
                   rng.uniform(-3, 3, (20, 2)) * model.scaling.position_scale,
                   rng.uniform(-0.1, 0.1, (60, 2)) * model.scaling.position_scale])  # near the target v_gmr climbs V
    psi, w = _coverage_numpy(model, x), _descent_weight_numpy(model, x)
    assert w.min() < 0.2 and np.sum(w > 0.999) > 5  # climbing and descending states are sampled
    for rule, gain in (("climb", 0.4 - (0.4 - 0.04) * psi * w), ("coverage", 0.4 - (0.4 - 0.04) * psi)):
        assert gain.min() < 0.2 and gain.max() > 0.39  # both regimes are sampled
        f = dataclasses.replace(model, rho0_data_rule=rule).velocity(x)
        for xi, fi, g in zip(x, f, gain):
            np.testing.assert_allclose(fi, dataclasses.replace(base, rho0=float(g)).velocity(xi), rtol=1e-8, atol=1e-12)
    climbing = x[(psi > 0.5) & (w < 0.25)]  # on the data and climbing: (nearly) the full gain
    assert len(climbing)
    full = dataclasses.replace(base, rho0=0.4).velocity(climbing)
    off_descent = np.linalg.norm(model.velocity(climbing) - full, axis=1)
    off_coverage = np.linalg.norm(dataclasses.replace(model, rho0_data_rule="coverage").velocity(climbing) - full, axis=1)
    assert np.all(off_descent < 0.4 * off_coverage)
    # the gain on the data equal to rho0 is the paper's field, bit for bit
    np.testing.assert_array_equal(dataclasses.replace(base, rho0_data=0.4).velocity(x), base.velocity(x))


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_a_weaker_gain_on_the_data_keeps_the_decrease_and_the_rest(seed):
    model = dataclasses.replace(toy.random_model(3, 6, 1, seed=seed, rho0=0.3), rho0_data=0.01, decay_rate=0.2)
    x = _states(model, seed=seed)
    vdot, v = _vdot(model, x)
    assert np.all(vdot < 0) and np.all(v > 0)
    assert np.all(vdot <= -0.2 * v * (1 - 1e-9))  # the rate is untouched by the gain
    np.testing.assert_array_equal(model.velocity(np.zeros(3)), model.gmr_velocity(np.zeros(3)))  # u(0) = 0
    # and it does bend the GMR less on the data than the full gain everywhere (not vacuous)
    reg = model.gmm.to_regression()
    centres = np.array([np.ravel(m) for m in reg.mu_x]) * model.scaling.position_scale
    full = dataclasses.replace(model, rho0_data=None)
    weak_u = np.linalg.norm(model.velocity(centres) - model.gmr_velocity(centres), axis=1)
    full_u = np.linalg.norm(full.velocity(centres) - full.gmr_velocity(centres), axis=1)
    assert np.all(weak_u <= full_u + 1e-15) and np.any(weak_u < 0.9 * full_u)


def test_the_gain_on_the_data_travels_in_the_model_file_and_is_refused_above_rho0(tmp_path):
    import json

    from clfgmr.errors import ModelFileError

    model = dataclasses.replace(toy.random_model(2, 4, 1, seed=3, rho0=0.3), rho0_data=0.03)
    save_model(model, tmp_path / "m.json")
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["schema_version"] == 4 and doc["model"]["rho0_data"] == 0.03
    assert doc["model"]["rho0_data_rule"] == "climb"
    back = load_model(tmp_path / "m.json")
    x = _states(model, n=200)
    assert back.rho0_data == 0.03 and back.rho0_data_rule == "climb"
    np.testing.assert_array_equal(back.velocity(x), model.velocity(x))
    assert "0.03 on the data" in repr(back)
    # a file of the earlier rule (version 2, no rule key) loads with it and evaluates as it was fitted
    old = dataclasses.replace(model, rho0_data_rule="coverage")
    save_model(old, tmp_path / "old.json")
    old_doc = json.loads((tmp_path / "old.json").read_text())
    assert old_doc["schema_version"] == 2 and "rho0_data_rule" not in old_doc["model"]
    old_back = load_model(tmp_path / "old.json")
    assert old_back.rho0_data_rule == "coverage" and "coverage rule" in repr(old_back)
    np.testing.assert_array_equal(old_back.velocity(x), old.velocity(x))
    assert not np.allclose(old_back.velocity(x), model.velocity(x))  # the two rules are two fields
    for version, rule, message in ((3, "climb", "a version 3 file cannot hold"),
                                   (4, "sideways", "'rho0_data_rule' must be one of climb, coverage")):
        bad_doc = json.loads(json.dumps(doc))
        bad_doc["schema_version"], bad_doc["model"]["rho0_data_rule"] = version, rule
        (tmp_path / "bad_rule.json").write_text(json.dumps(rehash(bad_doc)))
        with pytest.raises(ModelFileError, match=message):
            load_model(tmp_path / "bad_rule.json")
    orphan = json.loads(json.dumps(doc))
    del orphan["model"]["rho0_data"]
    (tmp_path / "orphan.json").write_text(json.dumps(rehash(orphan)))
    with pytest.raises(ModelFileError, match="'rho0_data_rule' without 'rho0_data'"):
        load_model(tmp_path / "orphan.json")
    with pytest.raises(ValueError, match="rho0_data"):
        dataclasses.replace(model, rho0_data=0.5)
    with pytest.raises(ValueError, match="rho0_data must be at most rho0"):
        FitOptions(rho0=0.1, rho0_data=0.2)
    doc["model"]["rho0_data"] = "0.03"
    (tmp_path / "bad.json").write_text(json.dumps(rehash(doc)))
    with pytest.raises(ModelFileError, match="'rho0_data' must be a number"):
        load_model(tmp_path / "bad.json")
    doc["model"]["rho0_data"] = 0.9  # above rho0 = 0.3
    (tmp_path / "above.json").write_text(json.dumps(rehash(doc)))
    with pytest.raises(ModelFileError, match="rho0_data"):
        load_model(tmp_path / "above.json")


def test_fit_with_a_gain_on_the_data():
    demos = toy.planted_demos()
    model = fit(demos, quick_options(rho0=0.3, rho0_data=0.03))
    assert model.rho0_data == 0.03 and model.metadata["fit_options"]["rho0_data"] == 0.03
    x = _states(model, n=2000)
    vdot, _ = _vdot(model, x)
    assert np.all(vdot < 0)


# -- the control step (clfgmr.ControlStep, clfgmr.field.StepGuard) ------------------------------------------------

def test_the_curvature_bound_is_the_exact_second_derivative_where_every_term_is_active():
    """energy_curvature against CasADi's exact Hessian: equal where every sigma_l > 0 (and for
    L = 0), never below it elsewhere (the indicator it drops is at most 1)."""
    from clfgmr.clf import energy, energy_curvature

    model = toy.random_model(3, 4, 2, seed=2)
    params = model.field_parameters()
    xs, vs = ca.SX.sym("x", 3), ca.SX.sym("v", 3)
    v_expr = energy(xs, params.p0, params.p_asym, params.mu_asym)
    exact = ca.Function("exact", [xs, vs], [ca.mtimes([vs.T, ca.hessian(v_expr, xs)[0], vs])])
    bound = ca.Function("bound", [xs, vs], [energy_curvature(xs, vs, params.p0, params.p_asym, params.mu_asym)])
    sigma = ca.Function("sigma", [xs], [ca.vertcat(*[ca.mtimes([xs.T, p, xs - m]) for p, m in
                                                     zip(params.p_asym, params.mu_asym)])])
    rng = np.random.default_rng(0)
    n_active = 0
    for _ in range(400):
        x, v = rng.normal(size=3) * 0.1, rng.normal(size=3)
        e, b = float(exact(x, v)), float(bound(x, v))
        if np.all(np.array(sigma(x)) > 0):
            n_active += 1
            assert b == pytest.approx(e, rel=1e-12, abs=1e-12)
        else:
            assert b >= e - 1e-12
    assert 50 < n_active < 400  # both cases were met
    quadratic = toy.random_model(2, 3, 0, seed=1).field_parameters()
    x, v = rng.normal(size=(2, 5)), rng.normal(size=(2, 5))
    np.testing.assert_allclose(np.array(energy_curvature(ca.DM(x), ca.DM(v), quadratic.p0, [], [])).ravel(),
                               2 * np.einsum("in,ij,jn->n", v, np.array(quadratic.p0), v), rtol=1e-13)


def test_the_control_step_makes_euler_go_down_a_circling_field():
    """Known answer: the GMR a pure rotation v = w J x, V = |x|^2, gain rho0 (internal = physical
    units). Sontag gives f = (w J - 2 rho0 I) x, whose Euler step at h multiplies |x|^2 by
    (1 - 2 h rho0)^2 + h^2 w^2 > 1 when h w^2 > 4 rho0 (it spirals outward although dV/dt < 0).
    The step's term: e = g (h/2) 2 w^2 |x|^2, q = |b| |x| / h = 2 |x|^2 / h, e_h = e q / (e + q),
    adds e_h / (|b| |x|) = g h w^2 / (g h^2 w^2 + 2) to the contraction: |x| falls every step."""
    from clfgmr import ControlStep

    w, rho0, h, g = 2.0, 0.1, 0.2, 4.0
    plain = toy.linear_spiral_model(np.array([[0.0, -w], [w, 0.0]]), rho0=rho0)
    guarded = dataclasses.replace(plain, control_step=ControlStep(h, g))
    x = np.array([[0.6, -0.8], [3.0, 1.0], [-0.02, 0.05], [1e-7, 3e-8]])
    rot = x @ np.array([[0.0, -w], [w, 0.0]]).T
    extra = g * h * w**2 / (g * h**2 * w**2 + 2)
    np.testing.assert_allclose(plain.velocity(x), rot - 2 * rho0 * x, rtol=1e-12)
    np.testing.assert_allclose(guarded.velocity(x), rot - (2 * rho0 + extra) * x, rtol=1e-12)
    np.testing.assert_array_equal(guarded.velocity(np.zeros(2)), np.zeros(2))

    def euler(model, n=100):
        s = np.array([[1.0, 0.0]])
        radii = [1.0]
        for _ in range(n):
            s = s + h * model.velocity(s)
            radii.append(float(np.linalg.norm(s)))
        return np.array(radii)

    assert np.all(np.diff(euler(plain)) > 0)  # the plain law spirals outward at this step
    radii = euler(guarded)
    ratio = np.sqrt((1 - h * (2 * rho0 + extra)) ** 2 + (h * w) ** 2)
    np.testing.assert_allclose(radii[1:] / radii[:-1], ratio, rtol=1e-9)
    assert ratio < 0.85 and radii[-1] < 1e-7


def test_the_slowdown_shortens_the_circling_fields_step_in_closed_form():
    """Known answer, the rotation of the test above: with the term ``f = (w J - k I) x``, ``k = 2 rho0
    + extra``; then ``D = -grad V . f = 2 k |x|^2`` and ``f^T hess V f = 2 (w^2 + k^2) |x|^2``, so the
    slowdown is ``s = 1 / (1 + h (w^2 + k^2) / (2 k))`` at every state, and an Euler step multiplies
    ``|x|^2`` by ``(1 - h s k)^2 + (h s w)^2``. At a step where the term alone still lets |x| grow
    (h = 1: ratio 1.55) the slowed law contracts."""
    from clfgmr import ControlStep

    w, rho0, h, g = 2.0, 0.1, 1.0, 4.0
    plain = toy.linear_spiral_model(np.array([[0.0, -w], [w, 0.0]]), rho0=rho0)
    guarded = dataclasses.replace(plain, control_step=ControlStep(h, g))
    slowed = dataclasses.replace(plain, control_step=ControlStep(h, g, slow=True))
    x = np.array([[0.6, -0.8], [3.0, 1.0], [-0.02, 0.05], [1e-7, 3e-8]])
    k = 2 * rho0 + g * h * w**2 / (g * h**2 * w**2 + 2)
    s = 1 / (1 + h * (w**2 + k**2) / (2 * k))
    np.testing.assert_allclose(slowed.velocity(x), s * guarded.velocity(x), rtol=1e-12)
    np.testing.assert_array_equal(slowed.velocity(np.zeros(2)), np.zeros(2))
    assert np.sqrt((1 - h * k) ** 2 + (h * w) ** 2) > 1.5  # the term alone: |x| grows at this step
    ratio = np.sqrt((1 - h * s * k) ** 2 + (h * s * w) ** 2)
    state = np.array([[1.0, 0.0]])
    for _ in range(50):
        after = state + h * slowed.velocity(state)
        np.testing.assert_allclose(np.linalg.norm(after) / np.linalg.norm(state), ratio, rtol=1e-9)
        state = after
    assert ratio < 0.99


@pytest.mark.parametrize("warped", [False, True])
def test_the_slowdown_bounds_a_steps_growth_along_the_guidance(warped):
    """On random models (with a warped V too): the slowed guidance is the guidance
    times ``s`` in (0, 1] (same direction), ``dV/dt`` keeps its sign, and along it a step's
    second-order growth ``(h s)^2 f^T hess V f / 2``, the second derivative from finite differences
    of V (independent of the bound's formulas), is below its first-order decrease ``h s D``, by the
    factor ``r / (1 + r)``. Not vacuous: without the slowdown the growth beats the decrease somewhere."""
    from clfgmr import ControlStep

    from helpers import random_warp

    h, g = 0.05, 4.0
    base = toy.random_model(2, 5, 1, seed=6, rho0=0.2)
    if warped:
        base = dataclasses.replace(base, warp=random_warp(2, n_layers=2, n_centres=6, seed=6))
    guarded = dataclasses.replace(base, control_step=ControlStep(h, g))
    slowed = dataclasses.replace(base, control_step=ControlStep(h, g, slow=True))
    x = _states(base, n=3000, seed=6)
    f, fs = guarded.velocity(x), slowed.velocity(x)
    ratio = np.linalg.norm(fs, axis=1) / np.linalg.norm(f, axis=1)
    assert np.all((ratio > 0) & (ratio <= 1 + 1e-12))
    np.testing.assert_allclose(fs, ratio[:, None] * f, rtol=1e-9, atol=1e-300)
    assert np.all(_vdot(slowed, x)[0] < 0)
    ps, vs, ts = base.scaling.position_scale, base.scaling.velocity_scale, base.scaling.time_scale
    xi, step = x / ps, h * ts

    def growth_and_decrease(model):
        """A step's second-order growth and first-order decrease along ``model``'s guidance, internal units."""
        fi = model.velocity(x) / vs
        eps = 1e-4 / np.maximum(np.linalg.norm(fi, axis=1, keepdims=True), 1e-12)
        v0 = base.energy(xi * ps)
        curv = (base.energy((xi + eps * fi) * ps) - 2 * v0 + base.energy((xi - eps * fi) * ps)) / eps[:, 0] ** 2
        decrease = -_vdot(model, x)[0] / ts
        return step**2 * curv / 2, step * decrease

    grow, down = growth_and_decrease(slowed)
    assert np.all(grow <= down * (1 + 1e-6) + 1e-12)
    assert np.any(grow > 0.5 * down)  # and not far below it: the factor is r / (1 + r), near 1 where slowed
    grow_plain, down_plain = growth_and_decrease(guarded)
    assert np.any(grow_plain > down_plain)  # without it a step climbs V somewhere (to second order)
    assert np.any(ratio < 0.1) and np.any(ratio > 0.9)  # slowed where it must, nearly untouched elsewhere


@pytest.mark.parametrize("seed", [0, 1])
def test_the_control_step_only_adds_decrease_and_keeps_the_rest(seed):
    """dV/dt <= -e_h(x) - lambda V on random models, e_h from finite differences of V (its
    second derivative along v_gmr, which the term's bound is at least, and its gradient):
    independent of the term's formulas; f(0) untouched; and not vacuous: the plain law
    decreases V more slowly than e_h somewhere."""
    from clfgmr import ControlStep

    h, g, rate = 0.5, 4.0, 0.1
    base = dataclasses.replace(toy.random_model(2, 5, 1, seed=seed, rho0=0.2), decay_rate=rate)
    model = dataclasses.replace(base, control_step=ControlStep(h, g))
    x = _states(model, n=3000, seed=seed)
    vdot, v = _vdot(model, x)
    ps, ts = model.scaling.position_scale, model.scaling.time_scale
    xi = x / ps
    vi = model.gmr_velocity(x) / model.scaling.velocity_scale

    def energy(internal):
        return model.energy(internal * ps)

    eps = 1e-4
    curv = (energy(xi + eps * vi) - 2 * energy(xi) + energy(xi - eps * vi)) / eps**2
    grad = np.stack([(energy(xi + eps * np.eye(2)[i]) - energy(xi - eps * np.eye(2)[i])) / (2 * eps) for i in range(2)], 1)
    e = g * (h * ts) / 2 * curv
    q = np.linalg.norm(grad, axis=1) * np.linalg.norm(xi, axis=1) / (h * ts)
    e_h = e * q / (e + q)
    vdot_internal = vdot / ts  # dV/dtau, tau = time_scale * t
    slack = 1e-5 * np.abs(vdot_internal) + 1e-9
    assert np.all(vdot_internal <= -e_h - rate / ts * v + slack)
    np.testing.assert_array_equal(model.velocity(np.zeros(2)), model.gmr_velocity(np.zeros(2)))
    plain, _ = _vdot(base, x)
    assert np.any(plain / ts > -e_h - rate / ts * v + slack)


def test_the_control_step_travels_in_the_model_file_and_the_fit(tmp_path):
    import json

    from clfgmr import ControlStep
    from clfgmr.errors import ModelFileError

    model = dataclasses.replace(toy.random_model(2, 4, 1, seed=3, rho0=0.3), pull=None,
                                control_step=ControlStep(0.05, 3.0))
    save_model(model, tmp_path / "m.json")
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["schema_version"] == 4 and doc["model"]["control_step"] == {"period": 0.05, "gain": 3.0}
    back = load_model(tmp_path / "m.json")
    assert back.control_step == model.control_step and "control step 0.05 s" in repr(back)
    x = _states(model, n=200)
    np.testing.assert_array_equal(back.velocity(x), model.velocity(x))
    assert not np.array_equal(back.velocity(x), dataclasses.replace(model, control_step=None).velocity(x))
    doc["schema_version"] = 3  # a version 3 reader would not know the term: such a file is refused
    (tmp_path / "v3.json").write_text(json.dumps(rehash(doc)))
    with pytest.raises(ModelFileError, match="version 3 file cannot hold .*control_step"):
        load_model(tmp_path / "v3.json")
    doc["schema_version"] = 4
    doc["model"]["control_step"]["period"] = -1.0
    (tmp_path / "neg.json").write_text(json.dumps(rehash(doc)))
    with pytest.raises(ModelFileError, match="control period"):
        load_model(tmp_path / "neg.json")
    with pytest.raises(ValueError, match="control_period"):
        FitOptions(control_period="sometimes")
    with pytest.raises(ValueError, match="control_gain=2.0 applies to the control step: give control_period"):
        FitOptions(control_period=None, control_gain=2.0)  # a gain alone would be ignored silently
    assert FitOptions(control_period=0.1, control_gain=2.0).control_gain == 2.0
    with pytest.raises(ValueError, match="control_slowdown=True slows the guidance for the control step"):
        FitOptions(control_period=None, control_slowdown=True)
    demos = toy.planted_demos()
    fitted = fit(demos, quick_options(n_gaussians=3, control_period="auto"))
    assert fitted.control_step is not None and fitted.control_step.gain == 4.0
    assert fitted.control_step.period == pytest.approx(2 * 0.04, rel=1e-9)  # twice the demos' period
    assert fitted.metadata["fit_options"]["control_period"] == "auto"
    vdot, _ = _vdot(fitted, _states(fitted, n=2000))
    assert np.all(vdot < 0)


def test_the_slowdown_travels_in_the_model_file_and_the_fit(tmp_path):
    """A slowed step is schema 9 (``"slow": true``; a step without it stays schema 4); a version 8
    file cannot hold it, a key the step does not know or a ``slow`` that is not a boolean is
    refused; the fit records it (only when on) and returns the slowed field."""
    import json

    from clfgmr import ControlStep
    from clfgmr.errors import ModelFileError

    model = dataclasses.replace(toy.random_model(2, 4, 1, seed=3, rho0=0.3), pull=None,
                                control_step=ControlStep(0.05, 3.0, slow=True))
    save_model(model, tmp_path / "m.json")
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["schema_version"] == 9 and doc["model"]["control_step"] == {"period": 0.05, "gain": 3.0, "slow": True}
    back = load_model(tmp_path / "m.json")
    assert back.control_step == model.control_step and "control step 0.05 s (slowed to it)" in repr(back)
    x = _states(model, n=200)
    np.testing.assert_array_equal(back.velocity(x), model.velocity(x))
    assert not np.array_equal(back.velocity(x), dataclasses.replace(model, control_step=ControlStep(0.05, 3.0)).velocity(x))
    for change, message in ((lambda d: d.update(schema_version=8), "version 8 file cannot hold control_step.slow"),
                            (lambda d: d["model"]["control_step"].update(slow="yes"), "'slow' must be true or false"),
                            (lambda d: d["model"]["control_step"].update(fast=True), "unknown key.*'fast'")):
        bad = json.loads(json.dumps(doc))
        change(bad)
        (tmp_path / "bad.json").write_text(json.dumps(rehash(bad)))
        with pytest.raises(ModelFileError, match=message):
            load_model(tmp_path / "bad.json")
    demos = toy.planted_demos()
    fitted = fit(demos, quick_options(n_gaussians=3, control_period="auto", control_slowdown=True, max_iter=30))
    assert fitted.control_step is not None and fitted.control_step.slow
    assert fitted.metadata["fit_options"]["control_slowdown"] is True
    xs, v = demos.stacked()
    vs = fitted.scaling.velocity_scale
    j_model = 0.5 * float(np.mean(np.sum(((v - fitted.velocity(xs)) / vs) ** 2, axis=1)))
    assert fitted.fit_result.objective == pytest.approx(j_model, rel=1e-9)  # the fit's field is the model's
    plain = fit(demos, quick_options(n_gaussians=3, control_period="auto", max_iter=30))
    assert "control_slowdown" not in plain.metadata["fit_options"]  # records without it are as they were


def test_the_fitted_field_is_the_models_with_the_step_and_the_gain_on_the_data():
    """The J the fit reports is the model's own velocity error on the samples, recomputed from
    model.velocity: the fit's objective was built with the same terms (the control step, the
    climb rule of the gain on the data) as the model it returns."""
    from clfgmr import ControlStep

    demos = toy.planted_demos()
    model = fit(demos, quick_options(n_gaussians=3, rho0=0.3, rho0_data=0.03, control_period=0.5, max_iter=30))
    assert model.control_step == ControlStep(0.5) and model.rho0_data_rule == "climb"
    x, v = demos.stacked()
    vs = model.scaling.velocity_scale
    j_model = 0.5 * float(np.mean(np.sum(((v - model.velocity(x)) / vs) ** 2, axis=1)))
    assert model.fit_result.objective == pytest.approx(j_model, rel=1e-9)
    without = dataclasses.replace(model, control_step=None)  # not vacuous: the term changes that J
    j_without = 0.5 * float(np.mean(np.sum(((v - without.velocity(x)) / vs) ** 2, axis=1)))
    assert abs(j_without - j_model) > 1e-6 * j_model
