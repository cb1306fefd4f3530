"""The warp of the energy, V = W(tau(x)): its derivatives against CasADi's own and finite
differences, the bound that makes it a diffeomorphism, and the structural decrease it keeps."""

from __future__ import annotations

import dataclasses
import json
import warnings

import casadi as ca
import numpy as np
import pytest

from clfgmr import FitOptions, ModelFileError, fit, load_model, save_model
from clfgmr.field import LoopSettings, StepGuard, closed_loop, curvature, energy_terms
from clfgmr.warp import LIPSCHITZ, EnergyWarp, bounded_coefficients, lipschitz, pull_back, push_forward, trace
from problems import toy
from problems.toy import random_model

from helpers import quick_options, random_warp, rehash


def _params(model, warp):
    return dataclasses.replace(model.field_parameters(), warp=warp.symbolic())


@pytest.mark.parametrize("size", [0.1, 3.0, 100.0])
def test_every_free_vector_gives_a_layer_below_the_bound_and_tau_fixes_the_target(size):
    """L_i = e^-1/2 / s sum_j |c_j| < 0.9 for any free numbers (small, moderate, huge), and the
    displacement's measured Lipschitz quotient on random pairs stays below that bound."""
    rng = np.random.default_rng(1)
    for d in (2, 3):
        warp = random_warp(d, n_layers=1, n_centres=7, seed=d, size=size)
        bound = warp.lipschitz_bounds()[0]
        assert bound < LIPSCHITZ
        x = ca.SX.sym("x", d)
        tau = ca.Function("tau", [x], [trace(x, warp.symbolic()).y])
        assert float(np.max(np.abs(np.array(tau(np.zeros(d)))))) == 0.0
        a, b = rng.normal(size=(2, 400, d)) * 0.6
        ga = np.array(tau.map(400)(a.T)).T - a
        gb = np.array(tau.map(400)(b.T)).T - b
        quotient = np.linalg.norm(ga - gb, axis=1) / np.linalg.norm(a - b, axis=1)
        assert quotient.max() <= bound * (1 + 1e-12)
    # one bump at the target (phi_1(0) = 1, so b_1 = 0) does nothing; one far from it is nearly
    # a plain bump, whose bound is attained: |D g| = |c| e^-1/2 / s at |y - m| = s along c
    assert lipschitz(np.ones((1, 2)), 0.4, np.zeros((1, 2))) == pytest.approx(2 * np.sqrt(2) * np.exp(-0.5) / 0.4)
    far = np.array([[8.0, 0.0]])
    one = EnergyWarp(far, 0.4, np.array([[[0.8 * 0.4 * np.exp(0.5), 0.0]]]))
    x = ca.SX.sym("x", 2)
    jac = ca.Function("j", [x], [ca.jacobian(trace(x, one.symbolic()).y, x) - ca.DM.eye(2)])
    assert np.linalg.norm(np.array(jac([8.4, 0.0])), 2) == pytest.approx(one.lipschitz_bounds()[0], rel=1e-12)
    assert one.lipschitz_bounds()[0] == pytest.approx(0.8, rel=1e-12)
    # a smaller limit is kept the same way, for any free numbers; a limit outside (0, 1) is refused
    free = ca.DM(np.random.default_rng(2).normal(size=(2, 7)) * size)
    centres = np.random.default_rng(3).uniform(-1, 1, (7, 2))
    for limit in (0.3, 0.6):
        c = np.array(bounded_coefficients(free, 0.4, centres, limit)).T
        assert limit * 0.5 * min(1.0, size) < lipschitz(c, 0.4, centres) < limit
    with pytest.raises(ValueError, match="Lipschitz limit must be in"):
        bounded_coefficients(free, 0.4, centres, 1.0)


def test_tau_is_the_identity_far_from_the_centres_and_the_target():
    """b_j vanishes far away, so tau(x) - x does too (no constant offset that would leave a second
    near-zero of tau outside the data)."""
    warp = random_warp(2, n_layers=3, n_centres=6, seed=9, size=50.0)
    x = ca.SX.sym("x", 2)
    tau = ca.Function("tau", [x], [trace(x, warp.symbolic()).y - x])
    for far in ([12.0, 0.0], [-7.0, 9.0], [0.0, -15.0]):
        assert float(np.max(np.abs(np.array(tau(far))))) < 1e-12
    near = np.array(tau.map(100)(np.random.default_rng(0).uniform(-1, 1, (2, 100))))
    assert np.max(np.abs(near)) > 0.05  # and it does move the data region


def test_the_parametrisation_is_the_identity_at_zero_and_moves_every_coefficient():
    free = ca.SX.sym("r", 2, 4)
    centres = np.array([[0.1, 0.2], [0.5, -0.3], [-0.8, 0.9], [2.0, 0.0]])
    c = bounded_coefficients(free, 0.3, centres)
    jac = ca.Function("j", [free], [ca.jacobian(ca.vec(c), ca.vec(free))])(np.zeros((2, 4)))
    assert float(np.max(np.abs(np.array(ca.Function("c", [free], [c])(np.zeros((2, 4))))))) == 0.0
    phi0 = np.exp(-np.sum(centres**2, axis=1) / (2 * 0.3**2))
    kappa = LIPSCHITZ * 0.3 * np.exp(0.5) / np.sqrt(1 + (4 * 1e-3) ** 2) / np.repeat(1 + phi0, 2)
    np.testing.assert_allclose(np.array(jac), np.diag(kappa), rtol=1e-12, atol=1e-15)


def test_gradient_and_tangents_equal_casadis_derivatives_and_finite_differences():
    d = 3
    warp = random_warp(d, n_layers=3, n_centres=6, seed=5).symbolic()
    x, v, w = ca.SX.sym("x", d), ca.SX.sym("v", d), ca.SX.sym("w", d)
    tr = trace(x, warp)
    first, second = push_forward(tr, warp, v)
    fn = ca.Function("f", [x, v, w], [pull_back(tr, warp, w), ca.mtimes(ca.jacobian(tr.y, x).T, w), first,
                                      ca.jtimes(tr.y, x, v), second, tr.y])
    tau = ca.Function("tau", [x], [tr.y])
    rng = np.random.default_rng(2)
    for _ in range(20):
        xs, vs, ws = rng.normal(size=(3, d))
        back, back_ad, f1, f1_ad, f2, _ = (np.array(o).ravel() for o in fn(xs, vs, ws))
        np.testing.assert_allclose(back, back_ad, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f1, f1_ad, rtol=1e-12, atol=1e-12)
        h = 1e-4  # central second difference: error O(h^2) of the third derivative, O(eps / h^2) rounding
        fd = (np.array(tau(xs + h * vs)) - 2 * np.array(tau(xs)) + np.array(tau(xs - h * vs))).ravel() / h**2
        np.testing.assert_allclose(f2, fd, rtol=1e-4, atol=1e-5)


def test_energy_gradient_and_curvature_of_the_warped_energy():
    """grad V against ca.gradient of V; the curvature bound is >= the exact v' hess V v (CasADi's
    Hessian) and equal to it where every asymmetric term is active and the bound is positive."""
    model = random_model(2, 4, 1, seed=7)
    params = _params(model, random_warp(2, n_layers=2, n_centres=5, seed=3))
    x, v = ca.SX.sym("x", 2), ca.SX.sym("v", 2)
    terms = energy_terms(x, params)
    exact = ca.mtimes([v.T, ca.hessian(terms.value, x)[0], v])
    fn = ca.Function("e", [x, v], [terms.grad, ca.gradient(terms.value, x), curvature(terms, v, params), exact])
    rng = np.random.default_rng(4)
    for _ in range(200):
        g, g_ad, bound, hv = (np.array(o).ravel() for o in fn(*rng.normal(size=(2, 2))))
        np.testing.assert_allclose(g, g_ad, rtol=1e-11, atol=1e-12)
        assert bound[0] >= hv[0] - 1e-9 * (1 + abs(hv[0]))


def test_the_closed_loop_descends_the_warped_energy_everywhere():
    """b . f = s min(a, -e - rho) < 0 off the target, with the step guard and a gain on the data,
    for random models and warps near their Lipschitz limit."""
    for seed, d in ((0, 2), (1, 3)):
        model = random_model(d, 5, 1, seed=seed)
        params = _params(model, random_warp(d, n_layers=3, n_centres=6, seed=seed, size=50.0))
        settings = LoopSettings(0.2, rho0_data=0.02, step=StepGuard(0.05, 4.0))
        x = ca.SX.sym("x", d)
        loop = closed_loop(x, params, settings)
        fn = ca.Function("l", [x], [ca.dot(loop.grad, loop.f), loop.energy])
        xs = np.random.default_rng(seed).uniform(-3, 3, (2000, d))
        vdot, energy = (np.array(o).ravel() for o in fn.map(2000)(xs.T))
        assert np.all(vdot < 0) and np.all(energy > 0)
        vdot0, energy0 = (float(o) for o in fn(np.zeros(d)))
        assert vdot0 == 0.0 and energy0 == 0.0


def test_a_warp_that_is_not_a_diffeomorphism_or_malformed_is_refused():
    centres = np.array([[1.0, 0.0], [0.0, 1.0]])
    too_big = np.full((1, 2, 2), 0.3 * np.exp(0.5))  # L >= 2 sqrt(2) 0.3 e^1/2 e^-1/2 / 0.3 > 1
    assert lipschitz(too_big[0], 0.3, centres) > 1
    with pytest.raises(ValueError, match="Lipschitz bound"):
        EnergyWarp(centres, 0.3, too_big)
    with pytest.raises(ValueError, match="shape"):
        EnergyWarp(centres, 0.3, np.zeros((1, 3, 2)))
    with pytest.raises(ValueError, match="width"):
        EnergyWarp(centres, 0.0, np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        EnergyWarp(centres, 0.3, np.full((1, 2, 2), np.nan))


def test_the_warps_shape_without_layers_is_refused_not_ignored():
    """warp_centres, warp_width and warp_lipschitz shape a warp that warp_layers=0 does not build:
    given alone they would change nothing, so they are refused (like control_gain without a
    control period); with layers, or at their defaults, they are accepted."""
    with pytest.raises(ValueError, match=r"^warp_width=0.5 shapes the warp of V: give warp_layers"):
        FitOptions(warp_width=0.5)
    with pytest.raises(ValueError, match=r"^warp_centres=8, warp_lipschitz=0.5 shape the warp"):
        FitOptions(warp_centres=8, warp_lipschitz=0.5)
    assert FitOptions(warp_layers=1, warp_centres=8, warp_width=0.5, warp_lipschitz=0.5).warp_width == 0.5
    assert FitOptions(warp_centres=16, warp_width=0.3, warp_lipschitz=LIPSCHITZ).warp_layers == 0


def test_the_faithful_preset_is_the_measured_configuration_on_top_of_the_defaults():
    """FitOptions.faithful() is the defaults with exactly the five options benchmarks.md measured
    (warp, slowdown, floor, the loop's pre-fit, three warm starts); a fit with it builds that
    model: three warp layers, a slowed control step, every eigenvalue of P0 at least the floor,
    the options recorded."""
    names = [f.name for f in dataclasses.fields(FitOptions)]
    faithful, defaults = FitOptions.faithful(), FitOptions()
    changed = {k: getattr(faithful, k) for k in names if getattr(faithful, k) != getattr(defaults, k)}
    assert changed == {"warp_layers": 3, "control_slowdown": True, "p0_floor": 0.1, "prefit_solver": "lm",
                       "warm_starts": 3}
    assert faithful.control_period == "auto"  # the slowdown's control step: the defaults'
    assert FitOptions.faithful(warp_layers=2, random_state=3).warp_layers == 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = fit(toy.hook_demos(60), FitOptions.faithful(n_gaussians=2, n_asym=0, warp_centres=4, max_iter=3))
    assert model.warp is not None and model.warp.n_layers == 3
    assert model.control_step is not None and model.control_step.slow
    assert np.linalg.eigvalsh(model.p0).min() >= 0.1 - 1e-9
    assert model.metadata["fit_options"]["prefit_solver"] == "lm"
    assert model.metadata["fit_options"]["warm_starts"] == 3


def test_model_file_round_trip_and_version(tmp_path):
    model = dataclasses.replace(random_model(2, 3, 1, seed=1), warp=random_warp(2, seed=1))
    path = tmp_path / "m.json"
    save_model(model, path)
    doc = json.loads(path.read_text())
    assert doc["schema_version"] == 8 and set(doc["model"]["energy_warp"]) == {"width", "centres", "coefficients"}
    back = load_model(path)
    x = np.random.default_rng(0).normal(size=(50, 2)) * model.scaling.position_scale
    np.testing.assert_array_equal(back.evaluate(x)["v"], model.evaluate(x)["v"])
    np.testing.assert_array_equal(back.energy(x), model.energy(x))
    assert "warped V (2x5)" in repr(back)
    # a version 7 file cannot hold it; a bound of 1 or more is refused with the layer named
    older = json.loads(path.read_text())
    older["schema_version"] = 7
    path.write_text(json.dumps(rehash(older)))
    with pytest.raises(ModelFileError, match="version 7 file cannot hold.*energy_warp"):
        load_model(path)
    bad = json.loads(json.dumps(doc))
    bad["model"]["energy_warp"]["coefficients"][1][0] = [5.0, 5.0]
    path.write_text(json.dumps(rehash(bad)))
    with pytest.raises(ModelFileError, match="warp layer 1 has Lipschitz bound"):
        load_model(path)
    bad = json.loads(json.dumps(doc))
    bad["model"]["energy_warp"]["shift"] = 1
    path.write_text(json.dumps(rehash(bad)))
    with pytest.raises(ModelFileError, match="unknown key 'shift'"):
        load_model(path)


def test_a_warped_fit_bends_v_to_the_demos_and_keeps_its_guarantees():
    """On demos that head away from the target before turning back (climbing any quadratic V),
    the warped fit's V is climbed by fewer samples than the unwarped one's, its J is lower, and
    dV/dt < 0 holds at the samples (but the target) and on a box three times the data."""
    from clfgmr.metrics import climb_fraction

    demos = toy.hook_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = fit(demos, quick_options(n_gaussians=4))
        warped = fit(demos, quick_options(n_gaussians=4, warp_layers=2, warp_centres=8))
        tight = fit(demos, quick_options(n_gaussians=4, warp_layers=2, warp_centres=8, warp_lipschitz=0.5))
    assert max(tight.warp.lipschitz_bounds()) < 0.5 and tight.metadata["fit_options"]["warp_lipschitz"] == 0.5
    assert warped.warp is not None and warped.warp.n_layers == 2 and warped.warp.centres.shape == (8, 2)
    assert max(warped.warp.lipschitz_bounds()) < LIPSCHITZ
    assert max(warped.warp.lipschitz_bounds()) > 0.05  # the fit used the warp
    assert warped.metadata["fit_options"]["warp_layers"] == 2 and "warp_layers" not in plain.metadata["fit_options"]
    assert "warp_lipschitz" not in warped.metadata["fit_options"]  # recorded only when not the default
    assert warped.fit_result.objective < plain.fit_result.objective
    # the pre-fit runs twice, the WSAQF alone then with the warp: never above the WSAQF's own
    clf = [st for st in warped.fit_result.stages if st.stage == "clf"]
    assert len(clf) == 2 and clf[1].objective <= clf[0].objective
    assert [st.stage for st in plain.fit_result.stages].count("clf") == 1
    assert climb_fraction(warped, demos) < climb_fraction(plain, demos)
    x = ca.SX.sym("x", 2)
    e = warped.expressions(x)
    vdot = ca.Function("vdot", [x], [ca.dot(ca.gradient(e["V"], x), e["v"])])
    xs, _ = demos.stacked()
    xs = xs[np.any(xs != 0, axis=1)]  # the demos end at the target, where dV/dt = 0
    lo, hi = xs.min(0), xs.max(0)
    box = np.random.default_rng(0).uniform(2 * lo - hi, 2 * hi - lo, (3000, 2))
    values = np.array(vdot.map(len(box) + len(xs))(np.vstack([box, xs]).T)).ravel()
    assert np.all(values < 0)
