"""The fit: options, objective decrease, structural stability, convergence of rollouts."""

from __future__ import annotations

import dataclasses
import logging
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from clfgmr import Demonstrations, FitError, FitOptions, FitWarning, fit
from problems import toy

from helpers import quick_options, random_box, random_theta


# --- options ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_gaussians": 0}, "n_gaussians"),
        ({"n_gaussians": 2.5}, "n_gaussians"),
        ({"n_asym": -1}, "n_asym"),
        ({"rho0": 0.0}, "rho0"),
        ({"rho0": 1.5}, "rho0"),
        ({"rho0": float("nan")}, "rho0"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": -1.0}, "tol"),
        ({"hessian": "newton"}, "hessian"),
        ({"gn_damping": 0.0}, "gn_damping"),
        ({"subsample": 0}, "subsample"),
        ({"random_state": "seed"}, "random_state"),
        ({"ipopt_options": {"no_such_option": 1}}, "no_such_option"),
        ({"ipopt_options": {"mu_strategy": "sideways"}}, "mu_strategy"),
        ({"ipopt_options": {"max_iter": 5}}, "max_iter"),
    ],
)
def test_invalid_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FitOptions(**kwargs)


def test_options_are_frozen_and_accept_ipopt_pass_through():
    opts = FitOptions(ipopt_options={"mu_strategy": "adaptive"})
    with pytest.raises(AttributeError):
        opts.rho0 = 0.5  # type: ignore[misc]
    with pytest.raises(TypeError):
        opts.ipopt_options["x"] = 1  # type: ignore[index]


def test_fit_rejects_options_and_keywords_together():
    demos, _ = toy.linear_spiral()
    with pytest.raises(TypeError):
        fit(demos, FitOptions(), n_gaussians=3)


# --- known answers ------------------------------------------------------------------------------
def test_linear_spiral_is_learned_exactly():
    """x' = A x is one Gaussian's GMR exactly, and V = |x|^2 certifies it: J must go to ~0."""
    demos, a_mat = toy.linear_spiral()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, quick_options(n_gaussians=1, n_asym=0, max_iter=300))
    r = model.fit_result
    assert r.objective < 1e-6 * r.objective_warm_start + 1e-9
    x = random_box(demos, 500, factor=1.0)
    np.testing.assert_allclose(model.velocity(x), x @ a_mat.T, atol=2e-3 * np.abs(x @ a_mat.T).max())


def test_planted_model_fit_lowers_j_and_is_stable(planted_fit):
    demos, model = planted_fit
    r = model.fit_result
    assert r.objective < r.objective_warm_start
    assert r.objective < r.objective_gmr
    assert r.objective <= r.objective_after_clf_prefit
    assert np.isfinite(r.objective) and r.iterations > 0 and r.wall_time > 0
    assert_lyapunov_everywhere(model, demos)


def assert_lyapunov_everywhere(model, demos, n=10_000):
    """V > 0 and dV/dt = grad V . f < 0 at n random points of a box 3x the data extent."""
    fn = model.casadi_function()
    x = ca.SX.sym("x", model.n_dims)
    out = fn(x)
    vdot = ca.Function("vdot", [x], [out[3], ca.mtimes(ca.jacobian(out[3], x), out[0])]).map(n)
    pts = random_box(demos, n, factor=3.0, seed=1)
    v, vd = (np.array(o).ravel() for o in vdot(pts.T))
    assert np.all(v > 0), f"V <= 0 at {pts[v <= 0][:3]}"
    assert np.all(vd < 0), f"dV/dt >= 0 at {pts[vd >= 0][:3]} ({vd[vd >= 0][:3]})"


@pytest.mark.parametrize("shape", ["Angle", "Sshape"])
def test_lasa_models_are_lyapunov_stable_on_a_wide_box(lasa_fits, shape):
    demos, model = lasa_fits[shape]
    assert_lyapunov_everywhere(model, demos)


@pytest.mark.parametrize("shape", ["Angle", "Sshape"])
def test_lasa_fit_lowers_objective(lasa_fits, shape):
    _, model = lasa_fits[shape]
    r = model.fit_result
    assert r.objective < r.objective_warm_start
    assert r.objective < r.objective_gmr


def test_lasa_rollouts_reach_the_target_where_gmr_alone_does_not(lasa_fits):
    """From every demo start (all 7 demos of each shape, 4 of them unseen in training), the
    closed loop ends within 1 % of the workspace of the target; GMR alone misses in some case."""
    from problems.lasa import load_shape

    gmr_missed = []
    for shape, (_train, model) in lasa_fits.items():
        every = load_shape(shape)
        tol = 0.01 * every.extent()
        duration = max(t[-1] for t in every.times)
        starts = np.array([p[0] for p in every.positions])
        dt = duration / 500
        closed = model.rollout(starts, dt, 5 * 500)[:, -1]
        dist = np.linalg.norm(closed, axis=1)
        assert np.all(dist < tol), f"{shape}: closed-loop final distances {dist} (tolerance {tol:.3g})"
        with np.errstate(all="ignore"):
            open_loop = model.rollout(starts, dt, 5 * 500, field="gmr")[:, -1]
        open_dist = np.linalg.norm(open_loop, axis=1)
        gmr_missed.append(np.any(~np.isfinite(open_dist) | (open_dist >= tol)))
    assert any(gmr_missed), "GMR alone reached the target from every start: this case shows nothing"


# --- solver outcomes --------------------------------------------------------------------------
def test_iteration_limit_returns_model_with_warning():
    demos = toy.planted_demos()
    with pytest.warns(FitWarning, match="limit"):
        model = fit(demos, quick_options(n_gaussians=3, max_iter=3, stall_tol=0.0, solver="ipopt"))
    assert model.fit_result.status == "Maximum_Iterations_Exceeded"
    assert not model.fit_result.success
    assert model.fit_result.objective < model.fit_result.objective_warm_start


def test_solver_failure_raises_fit_error_with_status():
    demos = toy.planted_demos()
    with pytest.raises(FitError) as info:
        fit(demos, quick_options(n_gaussians=3, clf_prefit=False, solver="ipopt", ipopt_options={"max_cpu_time": 1e-12}))
    assert info.value.status == "Maximum_CpuTime_Exceeded"
    assert info.value.result is not None


def test_progress_callback_and_quiet_logging(caplog):
    demos, _ = toy.linear_spiral(n_samples=60)
    seen = []
    with caplog.at_level(logging.WARNING, logger="clfgmr"):
        fit(demos, quick_options(n_gaussians=1, n_asym=0, max_iter=20), progress=seen.append)
    assert seen and all(p.objective >= 0 and p.elapsed >= 0 for p in seen)
    assert {p.stage for p in seen} <= {"clf", "joint", "joint_subsampled"}
    assert not caplog.records  # quiet by default


def test_fitted_model_is_seeded():
    demos = toy.one_d_three_gaussians(n_samples=80)
    a = fit(demos, quick_options(n_gaussians=3, n_asym=1, max_iter=30))
    b = fit(demos, quick_options(n_gaussians=3, n_asym=1, max_iter=30))
    x = np.linspace(-0.2, 1.3, 50)[:, None]
    np.testing.assert_array_equal(a.velocity(x), b.velocity(x))
    assert np.all(np.isfinite(a.velocity(x)))


def test_one_dimensional_problem_converges():
    demos = toy.one_d_three_gaussians()
    model = fit(demos, quick_options(n_gaussians=3, n_asym=1))
    assert model.fit_result.objective < model.fit_result.objective_gmr
    # -0.5 lies on the side no demo visits: there only the Lyapunov decrease drives the state
    # (slowly, V' = -rho), hence the 60 s horizon.
    end = model.rollout(np.array([[1.0], [1.3], [-0.5]]), 0.05, 1200)[:, -1]
    assert np.all(np.abs(end) < 0.01)


def test_demonstrations_validation():
    from clfgmr import DemonstrationError

    with pytest.raises(DemonstrationError, match="list"):
        Demonstrations.from_arrays(np.zeros((10, 2)), dt=0.1)
    with pytest.raises(DemonstrationError, match="exactly one"):
        Demonstrations.from_arrays([np.zeros((10, 2))])
    bad = np.random.default_rng(0).normal(size=(10, 2))
    bad[4, 1] = np.nan
    with pytest.raises(DemonstrationError, match="sample 4, column 1"):
        Demonstrations.from_arrays([bad], dt=0.1)
    with pytest.raises(DemonstrationError, match="increase strictly"):
        Demonstrations.from_arrays([np.arange(10.0)[:, None]], times=[np.r_[0, 1, 2, 2, 4, 5, 6, 7, 8, 9.0]])
    with pytest.raises(DemonstrationError, match="never changes"):
        Demonstrations.from_arrays([np.ones((10, 2))], dt=0.1)


def test_fitted_model_satisfies_the_equality_constraints(planted_fit):
    """Priors on the simplex and trace(P0) = d (internal units) hold exactly after the fit."""
    _, model = planted_fit
    assert model.gmm.priors.sum() == pytest.approx(1.0, abs=1e-14)
    assert np.trace(model.p0) == pytest.approx(model.n_dims, rel=1e-12)
    assert np.all(np.abs(model.p_asym) <= 9.0 * model.n_dims)  # |R_l| <= 3 entrywise


def test_rest_at_target_makes_the_target_an_equilibrium():
    demos = toy.planted_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, quick_options(n_gaussians=3, rest_at_target=True))
    assert model.rest_at_target  # the model re-imposes it on the numbers it evaluates (test_model.py)
    v0 = model.gmr_velocity(np.zeros(2))
    assert np.abs(v0).max() < 1e-14 * np.abs(model.gmr_velocity(np.vstack(demos.positions))).max()
    assert np.all(model.velocity(np.zeros(2)) == v0 + model.control(np.zeros(2)))
    end = model.rollout(np.array([p[0] for p in demos.positions]), 0.04, 1500)[:, -1]
    assert np.all(np.linalg.norm(end, axis=1) < 1e-6)


def test_the_local_rest_makes_the_target_an_equilibrium_without_touching_the_offsets():
    demos = toy.planted_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, quick_options(n_gaussians=3, rest_at_target=True, rest_radius=0.2))
    assert model.rest_radius == 0.2 and not model.rest_at_target
    assert model.metadata["fit_options"]["rest_radius"] == 0.2
    scale = np.abs(model.gmr_velocity(np.vstack(demos.positions))).max()
    assert np.all(model.gmr_velocity(np.zeros(2)) == 0.0) and np.all(model.velocity(np.zeros(2)) == 0.0)
    reg = model.gmm.to_regression()
    bare = dataclasses.replace(model, rest_radius=None)  # the same numbers without the local rest
    assert np.abs(bare.gmr_velocity(np.zeros(2))).max() > 1e-6 * scale  # the fit did not rest by its offsets
    np.testing.assert_array_equal(bare.gmm.to_regression().offsets, reg.offsets)
    end = model.rollout(np.array([p[0] for p in demos.positions]), 0.04, 1500)[:, -1]
    assert np.all(np.linalg.norm(end, axis=1) < 1e-6)
    with pytest.raises(ValueError, match="rest_radius must be"):
        quick_options(rest_at_target=True, rest_radius=0.0)
    with pytest.raises(ValueError, match="give it with rest_at_target=True"):
        quick_options(rest_at_target=False, rest_radius=0.2)


@pytest.mark.parametrize("rest", [False, True, "local"])
def test_gauss_newton_factors_equal_the_residual_jacobian(rest):
    """The per-sample Jacobian (of the plain field, at the effective vector) times the chain of
    the rest parametrisation equals the Jacobian of the whole residual by CasADi's MX AD, an
    independent differentiation of the same expression (the local rest: through v_gmr(0) too)."""
    from clfgmr.fit import _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings

    rng = np.random.default_rng(0)
    lay = Layout(2, 4, 1, rest is True, rest_radius=0.3 if rest == "local" else None)
    rest = rest is True
    n, p = 40, lay.size
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    settings = loop_settings(0.1, None, None, toy.random_model(2, 4, 1, seed=2).scaling, None)
    theta = random_theta(lay, rng)
    factors = _nlp.residual_jacobian(lay, x, v, settings, None)
    stacked = factors.stacked(theta)  # (d N, P): row d s + c for sample s, component c
    assert (factors.chain is not None) == rest
    g = np.eye(p)
    if rest:
        g[factors.rows] = np.asarray(factors.chain(theta))
        assert not np.allclose(g, np.eye(p))
    t = ca.MX.sym("t", p)
    reference = ca.Function("J", [t], [ca.jacobian(_nlp.residual(lay, t, x, v, settings, None), t)])
    np.testing.assert_allclose(stacked @ g, np.asarray(reference(theta)), atol=1e-12, rtol=1e-10)


def _toy_stage(rest, rng, n, model_seed):
    """A 2-D, K 4, L 1 layout with random data and parameters: (layout, theta, the MX symbol, the
    MX residual of the whole stage, its NormalEquations)."""
    from clfgmr.fit import _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings

    lay = Layout(2, 4, 1, rest)
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    settings = loop_settings(0.1, None, None, toy.random_model(2, 4, 1, seed=model_seed).scaling, None)
    theta = random_theta(lay, rng)
    t = ca.MX.sym("t", lay.size)
    resid = _nlp.residual(lay, t, x, v, settings, None)
    return lay, theta, t, resid, _nlp.NormalEquations(_nlp.residual_jacobian(lay, x, v, settings, None), lay.size, n)


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("rest", [False, True])
def test_the_normal_equations_are_the_whole_residuals_jacobian_products(monkeypatch, rest, split):
    """NormalEquations.with_gradient is (J^T J / N, J^T r / N) with J CasADi's MX Jacobian of the
    whole residual with respect to theta (with the rest parametrisation's chain G applied in its
    O(P^2 |rows|) form), the matrix exactly symmetric; ``split``: the Gram product in its two row
    blocks on two threads (GRAM_SPLIT_FLOPS lowered), the same matrix to rounding."""
    from clfgmr.fit import _jacobian

    if split:
        monkeypatch.setattr(_jacobian, "GRAM_SPLIT_FLOPS", 0)
    rng = np.random.default_rng(11)
    n = 37
    lay, theta, t, resid, normal = _toy_stage(rest, rng, n, model_seed=5)
    jac = np.asarray(ca.Function("J", [t], [ca.jacobian(resid, t)])(theta))
    r = np.asarray(ca.Function("r", [t], [resid])(theta)).reshape(-1)
    h, g = normal.with_gradient(theta, r)
    assert np.abs(h).max() > 0 and np.abs(g).max() > 0
    np.testing.assert_allclose(h, jac.T @ jac / n, rtol=1e-10, atol=1e-13 * np.abs(h).max())
    np.testing.assert_allclose(g, jac.T @ r / n, rtol=1e-10, atol=1e-13 * np.abs(g).max())
    if not rest:  # G^T H G is symmetric to rounding only
        np.testing.assert_array_equal(h, h.T)
    a = rng.normal(size=(2 * n + 1, lay.size))
    np.testing.assert_array_equal(_jacobian.gram(a), _jacobian.gram(a).T)
    np.testing.assert_allclose(_jacobian.gram(a), a.T @ a, rtol=1e-12)


@pytest.mark.parametrize("rest", [False, True])
def test_the_old_jacobian_times_a_new_residual_is_the_secants_product(rest):
    """NormalEquations.gradient_at_last(r) is J_r(theta_k)^T r / N for the point last evaluated and
    any other residual (the structured secant's J_k^T r_{k+1}), with the rest parametrisation's
    chain: against CasADi's MX Jacobian of the whole residual at theta_k, after a move to theta_{k+1}
    was only proposed (its residual computed, its Jacobian not)."""

    rng = np.random.default_rng(1)
    n = 30
    lay, theta, t, resid, normal = _toy_stage(rest, rng, n, model_seed=2)
    r_fn, j_fn = ca.Function("r", [t], [resid]), ca.Function("J", [t], [ca.jacobian(resid, t)])
    r_k = np.asarray(r_fn(theta)).reshape(-1)
    _, g_k = normal.with_gradient(theta, r_k)
    r_next = np.asarray(r_fn(theta + 0.05 * rng.normal(size=lay.size))).reshape(-1)
    j_k = np.asarray(j_fn(theta))
    np.testing.assert_allclose(normal.gradient_at_last(r_k), g_k, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(normal.gradient_at_last(r_next), j_k.T @ r_next / n, rtol=1e-9, atol=1e-12)
    assert not np.allclose(j_k.T @ r_next, j_k.T @ r_k)  # the two residuals differ: not vacuous


def test_corridor_samples_sit_beside_the_path_and_point_back_to_it():
    """A straight demonstration along -x toward the target: the corrective samples sit at
    y = +-delta (tapered within 3 delta of the target) and their y-velocity returns at 1/time."""
    from clfgmr.fit._corridor import corridor_samples

    x = np.column_stack([np.linspace(-100.0, 0.0, 501), np.zeros(501)])
    v = np.tile([2.0, 0.0], (501, 1))
    demos = Demonstrations.from_arrays([x], dt=0.1, velocities=[v])
    cx, cv = corridor_samples(demos, 10.0, 20.0, (0, 1))
    assert cx.shape == cv.shape and cx.shape[0] == 2 * 150
    far = np.abs(cx[:, 0]) >= 30.0
    np.testing.assert_allclose(np.abs(cx[far, 1]), 10.0)
    np.testing.assert_allclose(np.abs(cx[~far, 1]), np.abs(cx[~far, 0]) / 3.0, atol=1e-12)
    np.testing.assert_allclose(cv[:, 1], -cx[:, 1] / 20.0)  # back toward y = 0
    np.testing.assert_allclose(cv[:, 0], 2.0)
    assert np.all(np.isin(cx[:, 0], x[:, 0]))  # anchors are demo samples
    with pytest.raises(ValueError, match="two components"):
        FitOptions(corridor_offset=5.0, corridor_components=(0,))


def test_heading_samples_turn_the_heading_and_turn_it_back():
    """A straight xyh demonstration along -x with heading 0.3 rad: the turned samples sit at
    heading 0.3 +- eta (tapered within 3 delta of the target, like the sideways ones), at the demo's
    own positions, and their heading rate returns at 1/time; the fit takes them in."""
    from clfgmr.fit._corridor import heading_samples

    x = np.column_stack([np.linspace(-100.0, 0.0, 501), np.zeros(501), np.linspace(0.3, 0.0, 501)])
    v = np.tile([2.0, 0.0, -0.006], (501, 1))
    demos = Demonstrations.from_arrays([x], dt=0.1, velocities=[v])
    hx, hv = heading_samples(demos, 0.4, 20.0, 2, (0, 1), 30.0)
    assert hx.shape == hv.shape == (2 * 150, 3)
    own = np.interp(hx[:, 0], x[:, 0], x[:, 2])
    far = np.abs(hx[:, 0]) >= 30.0
    np.testing.assert_allclose(np.abs(hx[far, 2] - own[far]), 0.4, atol=1e-12)
    np.testing.assert_allclose(np.abs(hx[~far, 2] - own[~far]), 0.4 * np.abs(hx[~far, 0]) / 30.0, atol=1e-12)
    np.testing.assert_allclose(hv[:, 2], -0.006 - (hx[:, 2] - own) / 20.0, atol=1e-12)
    np.testing.assert_allclose(hv[:, :2], np.tile([2.0, 0.0], (300, 1)))
    np.testing.assert_array_equal(hx[:, :2], np.repeat(hx[:150, :2][None], 2, axis=0).reshape(-1, 2))
    with pytest.raises(ValueError, match="heading_component"):
        FitOptions(corridor_offset=10.0, corridor_heading=0.4)
    with pytest.raises(ValueError, match="needs corridor_offset"):
        FitOptions(corridor_heading=0.4, heading_component=2)
    with pytest.raises(ValueError, match="corridor_heading"):
        FitOptions(corridor_heading=4.0)
    with pytest.raises(ValueError, match="outside the plane"):
        fit(demos, quick_options(n_gaussians=2, corridor_offset=10.0, corridor_heading=0.4, heading_component=1,
                                 max_iter=5))
    model = fit(demos, quick_options(n_gaussians=2, corridor_offset=10.0, corridor_heading=0.4, heading_component=2,
                                     max_iter=20))
    assert model.metadata["fit_options"]["corridor_heading"] == 0.4


@pytest.mark.parametrize("rest", [False, True])
def test_rollout_window_jacobian_equals_the_residual_jacobian(rest):
    """The Gauss-Newton blocks of the rollout windows (one SX window, mapped, after the samples'
    blocks) equal CasADi's MX differentiation of the whole stacked residual."""
    from clfgmr.fit import _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings

    rng = np.random.default_rng(1)
    lay = Layout(2, 3, 1, rest)
    n, nw, p = 12, 7, lay.size
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    windows = _nlp.Windows(rng.uniform(-1, 1, (nw, 2)), rng.uniform(-1, 1, (nw, 2)), rng.uniform(0.1, 0.5, nw), 2.5, 3)
    settings = loop_settings(0.1, None, None, toy.random_model(2, 3, 1, seed=3).scaling, None)
    theta = random_theta(lay, rng)
    factors = _nlp.residual_jacobian(lay, x, v, settings, None, windows=windows)
    blocks = factors.stacked(theta)
    g = np.eye(p)
    if rest:
        g[factors.rows] = np.asarray(factors.chain(theta))
    t = ca.MX.sym("t", p)
    stacked = ca.vertcat(_nlp.residual(lay, t, x, v, settings, None), windows.residual(lay.field_parameters(t), settings, None))
    reference = np.asarray(ca.Function("J", [t], [ca.jacobian(stacked, t)])(theta))
    np.testing.assert_allclose(blocks @ g, reference, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("rest", [False, True])
def test_a_large_stages_jacobian_in_pieces_gives_the_same_normal_equations(monkeypatch, rest):
    """Above PIECE_BYTES the Jacobian is evaluated by pieces of rows (samples', then windows'),
    the normal equations summed over them: the same rows bit for bit, the same matrix and
    gradients to rounding (another order of the sums), and no piece above the limit."""
    from clfgmr.fit import _jacobian, _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings

    rng = np.random.default_rng(7)
    lay = Layout(2, 3, 1, rest)
    n, nw = 50, 9
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    counts = rng.integers(1, 4, n).astype(float)
    windows = _nlp.Windows(rng.uniform(-1, 1, (nw, 2)), rng.uniform(-1, 1, (nw, 2)), rng.uniform(0.1, 0.5, nw), 2.0, 2)
    settings = loop_settings(0.1, None, None, toy.random_model(2, 3, 1, seed=4).scaling, None)
    whole = _nlp.residual_jacobian(lay, x, v, settings, None, windows=windows, counts=counts)
    limit = 8 * 2 * lay.size * 7  # seven samples' rows
    monkeypatch.setattr(_jacobian, "PIECE_BYTES", limit)
    split = _nlp.residual_jacobian(lay, x, v, settings, None, windows=windows, counts=counts)
    assert len(whole.pieces) == 1 and len(split.pieces) == -(-n // 7) + -(-nw // 7)
    theta = random_theta(lay, rng)
    np.testing.assert_array_equal(split.stacked(theta), whole.stacked(theta))
    a, b = _nlp.NormalEquations(whole, lay.size, n + nw), _nlp.NormalEquations(split, lay.size, n + nw)
    r = rng.normal(size=2 * (n + nw))
    (h0, g0), (h1, g1) = a.with_gradient(theta, r), b.with_gradient(theta, r)
    assert np.abs(h0).max() > 0 and np.abs(g0).max() > 0
    np.testing.assert_allclose(h1, h0, rtol=1e-12, atol=1e-14 * np.abs(h0).max())
    np.testing.assert_allclose(g1, g0, rtol=1e-12, atol=1e-14 * np.abs(g0).max())
    r2 = rng.normal(size=r.size)
    np.testing.assert_allclose(b.gradient_at_last(r2), a.gradient_at_last(r2), rtol=1e-12,
                               atol=1e-14 * np.abs(g0).max())
    assert max(jac.nbytes for jac in b._results.values()) <= limit


def test_one_euler_step_window_is_the_mean_velocity_error():
    """With one substep the window residual is (z_b - z_a) / T - f(z_a), in closed form."""
    import casadi as ca

    from clfgmr.fit import _nlp

    model = toy.planted_model()
    za, zb, tw = np.array([[-0.5, 0.3]]), np.array([[-0.45, 0.2]]), 0.7
    r = _nlp.window_residuals(model.field_parameters(), ca.DM(za.T), ca.DM(zb.T), ca.DM([[tw]]), 1,
                              model.loop_settings(), None)
    f = model.velocity(za)[0]  # internal = physical units for the planted model
    np.testing.assert_allclose(np.asarray(r).ravel(), (zb - za)[0] / tw - f, rtol=1e-12, atol=1e-14)


def test_rollout_windows_reach_the_fit():
    demos = toy.planted_demos(toy.planted_model(), n_samples=60)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # the iteration limit: this test is about the term, not the optimum
        plain = fit(demos, quick_options(n_gaussians=3, n_asym=1, max_iter=40))
        with_windows = fit(demos, quick_options(n_gaussians=3, n_asym=1, max_iter=40, rollout_weight=1.0))
    assert with_windows.metadata["fit_options"]["rollout_weight"] == 1.0
    x = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    assert not np.allclose(plain.velocity(x), with_windows.velocity(x))
    with pytest.raises(ValueError, match="rollout_weight"):
        FitOptions(rollout_weight=-1.0)


def test_the_same_fit_on_any_number_of_blas_threads(small_log, tmp_path):
    """BLAS is held to one thread in fit(): with 1 or 2 OpenBLAS/OpenMP threads the model is the
    same bit for bit (before, the warm start's multi-threaded products summed in another order
    and Ipopt followed the difference to another minimum: J 0.08276 vs 0.08342 on this log)."""
    import json
    import os
    import subprocess
    import sys

    log = small_log
    hashes = []
    for n in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": n, "OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n}
        out = subprocess.run([sys.executable, "-m", "clfgmr", "fit", str(log), "-o", str(tmp_path / f"m{n}.json"),
                              "--gaussians", "3", "--asym", "0", "--max-iter", "60", "--json"],
                             capture_output=True, text=True, env=env, check=True).stdout
        hashes.append(json.loads(out)["model_sha256"])
    assert hashes[0] == hashes[1]


def test_k_means_runs_on_one_thread_in_the_first_fit_of_a_process():
    """The thread limits of fit() reach scikit-learn's OpenMP runtime in the first fit of a fresh
    interpreter too (k-means adds its threads' partial sums in the order they finish: when the
    runtime was first loaded inside the limits it ran on every core, and the first warped fit of a
    process differed from the next at rounding level, J 0.0168832770741 against 0.0168832770736 on
    LASA's Angle). On a one-core machine this cannot tell; CI has two."""
    import json
    import subprocess
    import sys

    script = """
import importlib, json
from threadpoolctl import threadpool_info
from problems.toy import hook_demos
import clfgmr
procedure = importlib.import_module("clfgmr.fit._procedure")
seen = []
original = procedure._warp_shape
def watched(warm, options):
    out = original(warm, options)  # k-means has run: its OpenMP runtime is loaded
    seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "openmp")
    return out
procedure._warp_shape = watched
clfgmr.fit(hook_demos(60), n_gaussians=2, n_asym=0, warp_layers=1, warp_centres=4, max_iter=3)
print(json.dumps(seen))
"""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", script], capture_output=True, text=True, check=True,
                         cwd=root).stdout
    seen = json.loads(out.strip().splitlines()[-1])
    assert seen and all(n == 1 for n in seen), seen


@pytest.mark.filterwarnings("ignore::clfgmr.FitWarning")  # short fits on purpose
def test_several_warm_starts_finish_the_one_that_reproduces_best(caplog):
    """warm_starts=3 runs seeds s, s+1, s+2 through the pre-fit and the subsampled stage, then
    finishes the one whose closed loop reproduces the demos best: the result is bit for bit the
    single fit from that seed, and that seed's reproduction error was the lowest logged (tried from
    several s until a seed other than s wins, so that the choice itself is exercised)."""
    import re

    demos = toy.planted_demos(n_samples=400)
    opts = quick_options(n_gaussians=4, max_iter=60, subsample_size=150)
    kept_other = False
    for base in range(4):
        singles = [fit(demos, dataclasses.replace(opts, random_state=base + i)) for i in range(3)]
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="clfgmr.fit"):
            several = fit(demos, dataclasses.replace(opts, random_state=base, warm_starts=3))
        line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("warm starts:"))
        errors = [float(e) for e in re.findall(r"[-+0-9.e]+(?=[,\]])", line.split("kept")[0])]
        kept = int(line.rsplit(" ", 1)[1])
        assert len(errors) == 3 and kept == int(np.argmin(errors))
        np.testing.assert_array_equal(several.gmm.means, singles[kept].gmm.means)
        np.testing.assert_array_equal(several.p0, singles[kept].p0)
        # the model records the starts it chose among; a one-start fit's record is as it always was
        assert several.metadata["fit_options"]["warm_starts"] == 3
        assert "warm_starts" not in singles[0].metadata["fit_options"]
        if kept != 0:
            kept_other = True
            break
    assert kept_other, "the first warm start won every time: the choice was never exercised"


def _straight_demos(n=101, accelerate=False):
    """Two demos along the x axis from 10 (and 12) to 0; with ``accelerate`` the speed grows as
    the boat nears the target (equal path pieces then last unequal times)."""
    pos, vel, times = [], [], []
    for start in (10.0, 12.0):
        t = np.linspace(0.0, 10.0, n)
        s = (t / 10.0) ** 2 if accelerate else t / 10.0
        x = start * (1.0 - s)
        v = np.gradient(x, t)
        pos.append(np.c_[x, 0.2 * x + 0.01 * np.sin(t)])
        vel.append(np.c_[v, 0.2 * v + 0.01 * np.cos(t)])
        times.append(t)
    return Demonstrations(pos, vel, times)


@pytest.mark.parametrize("by", ["phase", "time"])
def test_phase_mixture_is_the_statistics_of_equal_pieces(by):
    from clfgmr.demos import Scaling
    from clfgmr.fit import phase_mixture

    demos = _straight_demos(accelerate=True)
    scaling = Scaling.from_data(*demos.stacked())
    k = 4
    mix = phase_mixture(demos, scaling, k, by=by)
    # the pieces by hand: equal shares of the path length (|dx| summed) or of the duration
    pooled = [[] for _ in range(k)]
    for p, v, t in zip(demos.positions, demos.velocities, demos.times):
        z = np.hstack([p / scaling.position_scale, v / scaling.velocity_scale])
        if by == "phase":
            s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(z[:, :2], axis=0), axis=1))]
        else:
            s = t - t[0]
        for i, si in enumerate(s / s[-1]):
            pooled[min(int(si * k), k - 1)].append(z[i])
    for i in range(k):
        zi = np.array(pooled[i])
        np.testing.assert_allclose(mix.means[i], zi.mean(axis=0), atol=1e-12)
        assert mix.priors[i] == pytest.approx(len(zi) / demos.n_samples)
        np.testing.assert_allclose(mix.covariances[i], np.cov(zi.T), rtol=1e-2, atol=1e-2 * np.var(zi))
    # accelerating demos: equal path pieces hold unequal numbers of samples, equal-time pieces equal ones
    counts = mix.priors * demos.n_samples
    if by == "time":
        assert counts.max() - counts.min() <= 2 * len(demos.positions)
    else:
        assert counts[0] > 1.5 * counts[-1]  # slow at first: the first path piece takes longest


def test_phase_seeding_makes_the_fit_independent_of_the_seed():
    demos = toy.planted_demos()
    x = random_box(demos, 40)
    fits = {(seeding, seed): fit(demos, quick_options(n_gaussians=3, gmm_seeding=seeding, random_state=seed,
                                                      max_iter=40)).velocity(x)
            for seeding in ("kmeans", "phase") for seed in (0, 1)}
    np.testing.assert_array_equal(fits["phase", 0], fits["phase", 1])
    assert np.abs(fits["kmeans", 0] - fits["kmeans", 1]).max() > 0.1  # the check can fail: k-means draws at random


def test_gmm_seeding_is_validated_and_recorded():
    with pytest.raises(ValueError, match="gmm_seeding"):
        FitOptions(gmm_seeding="random")
    assert FitOptions(gmm_seeding="phase").provenance()["gmm_seeding"] == "phase"


def test_the_levenberg_marquardt_loop_fits_a_planted_model_and_keeps_the_constraints():
    """solver="lm": on demonstrations of a planted model the loop drives J to (nearly) zero from
    the EM start, and the model it returns satisfies the equalities and bounds exactly."""
    from clfgmr.fit._nlp import MAX_ASYM_CHOL, MIN_DIAG

    demos = toy.planted_demos()
    lm = fit(demos, quick_options(solver="lm", core_spacing=None))  # every sample: J can go to ~0
    r = lm.fit_result
    assert r.objective < 1e-3 * r.objective_warm_start
    assert lm.metadata["fit_options"]["solver"] == "lm"
    assert np.trace(lm.p0) == pytest.approx(lm.n_dims, rel=1e-12)  # trace(P0) = d in internal units
    assert lm.gmm.priors.sum() == pytest.approx(1.0, rel=1e-12)
    chol = np.linalg.cholesky(lm.p0)
    assert np.all(np.diag(chol) >= MIN_DIAG * (1 - 1e-9))
    for p in lm.p_asym:
        assert np.all(np.abs(np.linalg.cholesky(p)) <= MAX_ASYM_CHOL * (1 + 1e-9))
    # a different solver: not the Ipopt fit's numbers (the option is not ignored)
    assert lm.fit_result.objective != fit(demos, quick_options()).fit_result.objective
    with pytest.raises(ValueError, match="solver"):
        quick_options(solver="newton")


def test_the_pre_fit_by_the_loop_only_descends_and_is_recorded():
    """prefit_solver="lm": the CLF pre-fit is the Levenberg-Marquardt loop's: on demos that head
    away from the target before turning back (V must bend) it ends elsewhere than Ipopt's, its J
    history never rises (only steps that lower J are kept), it lowers J from the warm start, the
    option is recorded only when not the default, and an Ipopt curvature model or no pre-fit with it
    is refused."""
    demos = toy.hook_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ipopt = fit(demos, quick_options(max_iter=5))
        lm = fit(demos, quick_options(max_iter=5, prefit_solver="lm"))
    first, second = ipopt.fit_result.stages[0], lm.fit_result.stages[0]
    assert first.stage == second.stage == "clf"
    assert first.history[0] == pytest.approx(second.history[0], rel=1e-12)  # the same start
    assert second.objective != first.objective  # another solver's iterates: the option is not ignored
    assert all(b <= a for a, b in zip(second.history, second.history[1:]))
    assert second.objective < 0.2 * second.history[0]
    assert lm.metadata["fit_options"]["prefit_solver"] == "lm" and "prefit_solver" not in ipopt.metadata["fit_options"]
    with pytest.raises(ValueError, match="prefit_solver='lm' takes 'gauss-newton' or 'secant'"):
        quick_options(hessian="exact", prefit_solver="lm")
    with pytest.raises(ValueError, match="prefit_solver"):
        quick_options(prefit_solver="newton")
    with pytest.raises(ValueError, match="prefit_solver='lm' solves the CLF pre-fit, which clf_prefit=False turns off"):
        quick_options(prefit_solver="lm", clf_prefit=False)


def test_the_levenberg_marquardt_statuses_name_their_solver():
    from clfgmr.fit._ipopt import LIMIT, MESSAGES, SUCCESS
    from clfgmr.model import FitResult

    def result(status):
        return FitResult(True, status, MESSAGES[status], 1, 1.0, 1.0, 1.0, 0.5, 0.1)

    assert result("LM_Converged").stopped_by == "Levenberg-Marquardt" and "LM_Converged" in SUCCESS
    assert result("LM_Maximum_Iterations").stopped_by == "Levenberg-Marquardt" and "LM_Maximum_Iterations" in LIMIT
    assert result("Stalled").stopped_by == "stall rule" and result("Solve_Succeeded").stopped_by == "Ipopt"


def test_the_structured_secant_update_meets_the_secant_equation_on_quadratic_residuals():
    """Dennis-Gay-Welsch: for residuals quadratic in the parameters, ``r_i = a_i + B_i t + t^T C_i t / 2``,
    the change of the Jacobian times the new residual is exactly ``y# = sum_i r_i(t+) C_i s``; the
    update maps the step onto it (``S+ s = y#``), stays symmetric, shrinks an oversized ``S`` by
    NL2SOL's ``tau`` before correcting it, and skips a step with ``s^T y <= 0``."""
    from clfgmr.fit._lm import secant_update

    rng = np.random.default_rng(3)
    n, m = 6, 9
    a, b = rng.normal(size=m), rng.normal(size=(m, n))
    c = rng.normal(size=(m, n, n))
    c = (c + c.transpose(0, 2, 1)) / 2

    def r(t):
        return a + b @ t + 0.5 * np.einsum("i,kij,j->k", t, c, t)

    def jac(t):
        return b + np.einsum("kij,j->ki", c, t)

    t0 = rng.normal(size=n)
    s = 0.3 * rng.normal(size=n)
    t1 = t0 + s
    g0, g1 = jac(t0).T @ r(t0), jac(t1).T @ r(t1)
    y, y_sharp = g1 - g0, g1 - jac(t0).T @ r(t1)
    np.testing.assert_allclose(y_sharp, np.einsum("k,kij,j->i", r(t1), c, s), rtol=1e-12, atol=1e-12)
    assert y @ s > 0  # this draw has positive curvature along the step (else the update skips)
    for start in (np.zeros((n, n)), np.diag(rng.uniform(1, 2, n)), 1e6 * np.eye(n)):
        new = secant_update(start, s, y, y_sharp)
        np.testing.assert_allclose(new @ s, y_sharp, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(new, new.T)
        assert not np.allclose(new, start)
    big = secant_update(1e6 * np.eye(n), s, y, y_sharp)
    assert np.abs(big).max() < 1e3  # sized down first: not 1e6 I plus a rank-two correction
    np.testing.assert_array_equal(secant_update(np.eye(n), s, -s, y_sharp), np.eye(n))  # s^T y < 0: unchanged


@pytest.mark.parametrize(("key", "value", "errors"), [
    ("hessian", "secant", [({"solver": "ipopt", "hessian": "secant"}, "Levenberg-Marquardt loop's"),
                           ({"solver": "lm", "hessian": "exact"}, "one of Ipopt's")]),
    ("lm_acceleration", "geodesic", [({"solver": "ipopt", "lm_acceleration": "geodesic"}, "give solver='lm'"),
                                     ({"solver": "lm", "lm_acceleration": "newton"}, "lm_acceleration")]),
])
def test_the_loops_options_are_used_and_checked_against_the_solver(key, value, errors):
    """hessian="secant" and lm_acceleration="geodesic" change the LM loop's iterates (they are not
    ignored), the model returned keeps the equalities, reports its own J and records the option, and
    an option of the other solver is an error that names the fix (a curvature model was silently
    ignored before)."""
    demos = toy.planted_demos()
    gn = fit(demos, quick_options(solver="lm", max_iter=40))
    other = fit(demos, quick_options(solver="lm", max_iter=40, **{key: value}))
    assert other.fit_result.objective != gn.fit_result.objective
    assert other.fit_result.objective < 1e-2 * other.fit_result.objective_warm_start
    assert np.trace(other.p0) == pytest.approx(other.n_dims, rel=1e-12)
    assert other.gmm.priors.sum() == pytest.approx(1.0, rel=1e-12)
    assert other.metadata["fit_options"][key] == value
    x, v = demos.stacked()
    j_model = 0.5 * float(np.mean(np.sum(((v - other.velocity(x)) / other.scaling.velocity_scale) ** 2, axis=1)))
    assert other.fit_result.objective == pytest.approx(j_model, rel=1e-9)  # the J of the parameters it returns
    for overrides, message in errors:
        with pytest.raises(ValueError, match=message):
            quick_options(**overrides)


@pytest.mark.parametrize("rest", [False, True])
def test_the_geodesic_acceleration_is_transtrum_and_sethnas_against_exact_derivatives(rest):
    """_lm._acceleration: delta_2 = -(H + mu D)^{-1} J^T r'' / (2 N) with r'' the second
    directional derivative of the residuals along the velocity delta_1, here against CasADi's
    exact second derivative (jtimes twice) and MX Jacobian of the whole residual, on the free
    set and in the tangent space of |R_0|^2 = d (the loop's); at a velocity 1 % of theta the central
    difference's truncation and rounding are below 1e-4 of delta_2."""
    from clfgmr.fit._lm import _acceleration

    rng = np.random.default_rng(4)
    n = 40
    lay, theta, t, resid, normal = _toy_stage(rest, rng, n, model_seed=3)
    d = ca.MX.sym("d", lay.size)
    r_fn = ca.Function("r", [t], [resid])
    second = ca.Function("r2", [t, d], [ca.jtimes(ca.jtimes(resid, t, d), t, d)])
    jac = np.asarray(ca.Function("J", [t], [ca.jacobian(resid, t)])(theta))
    r_k = np.asarray(r_fn(theta)).reshape(-1)
    h, g = normal.with_gradient(theta, r_k)

    def residual(z):
        r = np.asarray(r_fn(z)).reshape(-1)
        return r, float(r @ r) / (2 * n)

    free = np.ones(lay.size, dtype=bool)
    free[[1, 5]] = False  # two parameters held at a bound
    axis = np.zeros(lay.size)
    rows = lay.block("p0_chol")
    axis[rows] = theta[rows]
    mu = 0.3
    damp = np.diag(h) + 1e-6 * np.mean(np.diag(h))
    hf = h[np.ix_(free, free)] + mu * np.diag(damp[free])
    velocity = np.zeros(lay.size)
    velocity[free] = -1e-2 * np.abs(theta).mean() * rng.normal(size=int(free.sum()))
    velocity -= axis * float(axis @ velocity) / float(axis @ axis)
    got = _acceleration(residual, normal, theta, r_k, velocity, free, np.linalg.cholesky(hf), axis)

    r2 = np.asarray(second(theta, velocity)).reshape(-1)
    want = np.zeros(lay.size)
    want[free] = -0.5 * np.linalg.solve(hf, (jac.T @ r2 / n)[free])
    want -= axis * float(axis @ want) / float(axis @ axis)
    assert np.abs(want).max() > 0  # not vacuous: the residuals curve along the velocity
    error = float(np.linalg.norm(got - want) / np.linalg.norm(want))
    assert error < 1e-4, error  # the central difference's truncation and rounding
    assert np.all(got[~free] == 0) and abs(float(axis @ got)) <= 1e-12 * np.linalg.norm(axis) * np.linalg.norm(got)


def test_the_defaults_rest_at_the_target_and_the_vessel_states_keep_their_own_field():
    """fit()'s defaults (docs/benchmarks.md, "The defaults of fit()"): the model rests at the
    target (f(0) = 0 and |f| <= c|x| near it), with Sontag's gain 0.2 and a tenth of it on the data,
    the control step of twice the data's period, the core set and the loop; the vessel states
    keep the paper's gain and no step (their tables were measured so), and GuidanceEstimator's
    own defaults are FitOptions'."""
    from clfgmr.estimator import GuidanceEstimator
    from clfgmr.vessel.defaults import fit_options_for

    opts = FitOptions()
    assert (opts.rho0, opts.gain_on_data, opts.rest_at_target, opts.control_period, opts.core_spacing,
            opts.solver) == (0.2, pytest.approx(0.02, rel=1e-15), True, "auto", 0.005, "lm")
    est = GuidanceEstimator().fit_options()
    for key in ("n_gaussians", "n_asym", "rho0", "rho0_data", "rest_at_target", "decay_rate", "random_state"):
        assert getattr(est, key) == getattr(opts, key), key
    for state in ("xy", "xyh", "polar"):
        vessel = fit_options_for(state)
        assert (vessel.rho0, vessel.rho0_data, vessel.control_period, vessel.rest_at_target) == (0.1, None, None, True)

    demos = toy.planted_demos(n_samples=200)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, FitOptions(n_gaussians=3, max_iter=60, random_state=0))
    assert model.rest_at_target and model.rho0 == 0.2 and model.rho0_data == pytest.approx(0.02, rel=1e-15)
    assert model.control_step is not None
    assert model.control_step.period == pytest.approx(2 * demos.shortest_period(), rel=1e-12)
    assert model.metadata["fit_options"]["solver"] == "lm"
    d = model.n_dims
    scale = float(np.max(np.abs(demos.stacked()[1])))
    np.testing.assert_allclose(model.velocity(np.zeros((1, d))), 0.0, atol=1e-9 * scale)
    rng = np.random.default_rng(0)
    for r in (1e-2, 1e-4, 1e-6):  # |f(x)| / |x| bounded as x -> 0 (continuous at rest)
        x = r * rng.normal(size=(20, d))
        ratio = np.linalg.norm(model.velocity(x), axis=1) / np.linalg.norm(x, axis=1)
        assert np.all(np.isfinite(ratio)) and ratio.max() < 1e3 * scale / np.abs(demos.stacked()[0]).max()


def test_the_gain_on_data_auto_follows_rho0_and_the_paper_is_pinned():
    """rho0_data="auto" is rho0 / 10 of whatever rho0 is (also after dataclasses.replace) and
    reaches the model; FitOptions.paper() is the paper's fit whatever the defaults; an Ipopt-only
    Hessian with the loop names the fix."""
    from clfgmr.fit import PAPER

    opts = FitOptions(rho0_data="auto")
    assert opts.gain_on_data == pytest.approx(opts.rho0 / 10, rel=1e-15)
    assert dataclasses.replace(opts, rho0=0.5).gain_on_data == pytest.approx(0.05, rel=1e-15)
    assert FitOptions(rho0_data=None).gain_on_data is None and FitOptions(rho0_data=0.07).gain_on_data == 0.07
    with pytest.raises(ValueError, match="rho0_data must be at most rho0"):
        FitOptions(rho0=0.1, rho0_data=0.2)
    with pytest.raises(ValueError, match="give solver='ipopt'"):
        FitOptions(solver="lm", hessian="limited-memory")
    paper = FitOptions.paper(n_gaussians=3)
    assert paper.n_gaussians == 3 and all(getattr(paper, k) == v for k, v in PAPER.items()) and paper.gain_on_data is None

    demos = toy.planted_demos(n_samples=200)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, quick_options(n_gaussians=3, max_iter=40, rho0=0.3, rho0_data="auto"))
    assert model.rho0 == 0.3 and model.rho0_data == pytest.approx(0.03, rel=1e-15)
    assert model.metadata["fit_options"]["rho0_data"] == model.rho0_data


@pytest.mark.parametrize("rest", [False, True])
def test_the_proximal_metric_is_the_gauss_newton_diagonal_at_the_anchor(rest):
    """_nlp.proximal_scale: ``weight * D`` with ``D = diag(J_r^T J_r / N) + 1e-6 mean`` at the
    anchor (not at the stage's start), against CasADi's MX Jacobian of the whole residual, with
    the rest parametrisation's chain; a CLF pre-fit stage (free_from > 0) refuses the term."""
    from clfgmr.fit import _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings

    rng = np.random.default_rng(5)
    n = 30
    lay = Layout(2, 4, 1, rest)
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    settings = loop_settings(0.1, None, None, toy.random_model(2, 4, 1, seed=2).scaling, None)
    start, anchor = random_theta(lay, rng), random_theta(lay, rng)
    stage = _nlp.Stage("joint", x, v, 10, proximal=_nlp.Proximal(anchor, 0.3))
    problem = _nlp.build(lay, stage, start, settings, None)
    got = _nlp.proximal_scale(problem, _nlp.NormalEquations(problem.jacobian(), lay.size, n))
    jac = np.asarray(ca.Function("J", [problem.theta], [ca.jacobian(problem.residual, problem.theta)])(anchor))
    diag = np.sum(jac**2, axis=0) / n
    np.testing.assert_allclose(got, 0.3 * (diag + 1e-6 * diag.mean()), rtol=1e-10)
    at_start = np.sum(np.asarray(ca.Function("J", [problem.theta], [ca.jacobian(problem.residual, problem.theta)])(
        start)) ** 2, axis=0) / n
    assert not np.allclose(got, 0.3 * (at_start + 1e-6 * at_start.mean()), rtol=1e-3)  # where it is taken matters
    assert _nlp.proximal_scale(_nlp.build(lay, _nlp.Stage("joint", x, v, 10), start, settings, None), None) is None
    with pytest.raises(ValueError, match="joint stage"):
        _nlp.Stage("clf", x, v, 10, free_from=lay.gmr_size, proximal=_nlp.Proximal(anchor, 0.3))


@pytest.mark.filterwarnings("ignore::clfgmr.FitWarning")
@pytest.mark.parametrize("solver", ["lm", "ipopt"])
def test_a_proximal_term_holds_the_joint_fit_near_where_it_left_from(solver):
    """proximal_weight: the joint stages minimise J + (w/2)|theta - theta_0|_D^2 from theta_0 (after
    the CLF pre-fit). A huge weight returns J(theta_0) (the stages cannot move), a moderate one
    lands between it and the unregularised fit; the model records the weight, and a weight that is
    not positive is refused."""
    demos = toy.planted_demos()
    base = quick_options(solver=solver, max_iter=40)
    free = fit(demos, base).fit_result
    held = fit(demos, dataclasses.replace(base, proximal_weight=1e8))
    some = fit(demos, dataclasses.replace(base, proximal_weight=1.0)).fit_result
    r = held.fit_result
    assert free.objective < 0.5 * free.objective_after_clf_prefit  # the joint stages do move without the term
    assert r.objective == pytest.approx(r.objective_after_clf_prefit, rel=1e-4)
    assert free.objective < some.objective < r.objective
    assert held.metadata["fit_options"]["proximal_weight"] == 1e8
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="proximal_weight"):
            quick_options(proximal_weight=bad)
