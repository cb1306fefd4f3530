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
    jac, chain = np.array(factors.jacobian(theta)), np.array(factors.chain(theta))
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


@pytest.mark.parametrize("seed", [0, 2])
def test_the_gain_on_the_data_is_sontag_with_the_gain_of_each_state(seed):
    """f(x) with rho0_data equals, point by point, the paper's field with the constant gain
    rho0 - (rho0 - rho0_data) psi(x) (psi from numpy): the composition is what it says."""
    base = toy.random_model(2, 5, 1, seed=seed, rho0=0.4)
    model = dataclasses.replace(base, rho0_data=0.04)
    rng = np.random.default_rng(seed)
    reg = model.gmm.to_regression()
    centres = np.array([np.ravel(m) for m in reg.mu_x]) * model.scaling.position_scale
    x = np.vstack([centres + rng.normal(scale=0.3, size=centres.shape) * model.scaling.position_scale,
                   rng.uniform(-3, 3, (20, 2)) * model.scaling.position_scale])
    gain = 0.4 - (0.4 - 0.04) * _coverage_numpy(model, x)
    assert gain.min() < 0.2 and gain.max() > 0.39  # both regimes are sampled
    f = model.velocity(x)
    for xi, fi, g in zip(x, f, gain):
        np.testing.assert_allclose(fi, dataclasses.replace(base, rho0=float(g)).velocity(xi), rtol=1e-10, atol=1e-14)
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
    assert doc["schema_version"] == 2 and doc["model"]["rho0_data"] == 0.03
    back = load_model(tmp_path / "m.json")
    x = _states(model, n=200)
    assert back.rho0_data == 0.03
    np.testing.assert_array_equal(back.velocity(x), model.velocity(x))
    assert "0.03 on the data" in repr(back)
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
