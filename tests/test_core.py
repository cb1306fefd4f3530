"""The core set of the full-data stage (``FitOptions.core_spacing``, ``fit/_core.py``): block
means of consecutive samples weighted by their counts."""

from __future__ import annotations

import importlib
import warnings

import casadi as ca
import numpy as np
import pytest

from clfgmr import FitOptions, FitWarning, fit
from problems import toy

from helpers import quick_options, random_box, random_theta

core = importlib.import_module("clfgmr.fit._core")


@pytest.fixture
def built_stages(monkeypatch):
    """The stages the fit builds (``_nlp.build`` watched), in order."""
    from clfgmr.fit import _nlp

    stages: list = []
    original = _nlp.build

    def spy(layout, stage, theta, settings, weights):
        stages.append(stage)
        return original(layout, stage, theta, settings, weights)

    monkeypatch.setattr(_nlp, "build", spy)
    return stages


def _curve(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    x = np.column_stack([np.cos(3 * t) * (1 - t), np.sin(3 * t) * (1 - t)])
    x[-1] = 0.0
    return x, rng.normal(size=(n, 2)), 2.0 * t


def test_blocks_cover_every_sample_once_and_last_one_block_of_time():
    x, v, t = _curve()
    xc, vc, n = core.block_means([x], [v], [t], 0.05)
    dt = t[1] - t[0]
    tau = round(0.05 / (np.median(np.linalg.norm(v, axis=1)) * dt)) * dt
    assert tau > 2 * dt
    assert n.sum() == len(x) and np.all(n >= 1) and n[-1] == 1  # the target alone
    np.testing.assert_array_equal(xc[-1], x[-1])
    cuts = np.r_[0, np.cumsum(n).astype(int)]
    for k, (a, b) in enumerate(zip(cuts[:-2], cuts[1:-1])):  # every block but the target's lasts less than tau
        assert t[b - 1] - t[a] < tau
        edge = np.floor((t[a] + dt / 2) / tau) > np.floor((t[a - 1] + dt / 2) / tau)
        assert k == 0 or t[a] - t[a - 1] > 0 and edge  # cut at a bin edge, half a period off the clock
        np.testing.assert_allclose(xc[k], x[a:b].mean(axis=0), atol=1e-15)
        np.testing.assert_allclose(vc[k], v[a:b].mean(axis=0), atol=1e-15)
    assert len(n) < len(x) / 3
    with pytest.raises(ValueError, match="spacing"):
        core.block_means([x], [v], [t], 0.0)


def test_least_squares_of_the_blocks_is_that_of_all_samples_for_a_linear_field():
    """For f(x) = A x the sum of squares over all samples is the count-weighted sum over the
    block means plus each block's scatter about its own mean, exactly (the cross terms vanish)."""
    x, v, t = _curve(seed=1)
    a = np.array([[-1.0, 2.0], [-0.5, -0.7]])
    xc, vc, n = core.block_means([x, 0.5 * x], [v, -v], [t, t], 0.03)
    xa, va = np.vstack([x, 0.5 * x]), np.vstack([v, -v])
    whole = np.sum((va - xa @ a.T) ** 2)
    means = np.sum(n[:, None] * (vc - xc @ a.T) ** 2)
    scatter = 0.0
    cuts = np.r_[0, np.cumsum(n).astype(int)]
    for a0, b0 in zip(cuts[:-1], cuts[1:]):
        dx, dv = xa[a0:b0] - xa[a0:b0].mean(axis=0), va[a0:b0] - va[a0:b0].mean(axis=0)
        scatter += np.sum((dv - dx @ a.T) ** 2)
    assert len(n) < len(xa) / 3
    np.testing.assert_allclose(whole, means + scatter, rtol=1e-12)


def test_dropping_a_sample_or_moving_the_target_moves_only_its_own_block():
    """Blocks are cut in time, not by sample index: without sample 101 the blocks are those of
    all samples but the one that held it; shifting every position leaves the cuts where they are."""
    x, v, t = _curve(2000)
    xc, _, n = core.block_means([x], [v], [t], 0.05)
    keep = np.delete(np.arange(len(x)), 101)
    xd, _, nd = core.block_means([x[keep]], [v[keep]], [t[keep]], 0.05)
    assert len(nd) == len(n)
    changed = np.flatnonzero(nd != n)
    assert changed.size == 1 and nd[changed[0]] == n[changed[0]] - 1
    same = np.delete(np.arange(len(n)), changed)
    np.testing.assert_allclose(xd[same], xc[same], atol=1e-15)
    xs, _, ns = core.block_means([x + 1e-5], [v], [t], 0.05)
    np.testing.assert_array_equal(ns, n)
    np.testing.assert_allclose(xs, xc + 1e-5, atol=1e-15)


@pytest.mark.parametrize("rest", [False, True])
def test_counted_gauss_newton_factors_equal_the_residual_jacobian(rest):
    """With counts the per-sample Jacobian blocks equal CasADi's MX differentiation of the whole
    counted residual, and that residual is sqrt(count) times the plain one."""
    from clfgmr.fit import _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings

    rng = np.random.default_rng(3)
    lay = Layout(2, 3, 1, rest)
    n, p = 25, lay.size
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    counts = rng.integers(1, 9, n).astype(float)
    settings = loop_settings(0.1, None, None, toy.random_model(2, 3, 1, seed=2).scaling, None)
    theta = random_theta(lay, rng)
    factors = _nlp.residual_jacobian(lay, x, v, settings, None, counts=counts)
    blocks = factors.stacked(theta)
    g = np.eye(p)
    if rest:
        g[factors.rows] = np.asarray(factors.chain(theta))
    t = ca.MX.sym("t", p)
    counted = _nlp.residual(lay, t, x, v, settings, None, counts)
    reference = np.asarray(ca.Function("J", [t], [ca.jacobian(counted, t)])(theta))
    np.testing.assert_allclose(blocks @ g, reference, atol=1e-12, rtol=1e-10)
    plain = np.asarray(ca.Function("r", [t], [_nlp.residual(lay, t, x, v, settings, None)])(theta)).reshape(n, 2)
    np.testing.assert_allclose(np.asarray(ca.Function("r", [t], [counted])(theta)).reshape(n, 2),
                               np.sqrt(counts)[:, None] * plain, rtol=1e-13)
    stage = _nlp.Stage("joint", x, v, 10, counts=counts)
    assert stage.n_samples == counts.sum()


def test_a_linear_field_is_learned_exactly_from_the_blocks():
    """x' = A x: the block means of exact samples lie on the same linear field (mean of A x_i is
    A times the mean), so the fit on the core set still finds it, and J is reported on all samples."""
    demos, a_mat = toy.linear_spiral()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, quick_options(n_gaussians=1, n_asym=0, max_iter=300, core_spacing=0.02, subsample=1))
    r = model.fit_result
    assert r.objective < 1e-6 * r.objective_warm_start + 1e-9
    x = random_box(demos, 500, factor=1.0)
    np.testing.assert_allclose(model.velocity(x), x @ a_mat.T, atol=2e-3 * np.abs(x @ a_mat.T).max())
    assert model.metadata["fit_options"]["core_spacing"] == 0.02


def test_the_reported_objective_is_that_of_every_sample(built_stages):
    """On the planted demos the core stage runs on fewer rows, yet FitResult.objective is J of
    the returned model on all samples (the stage's own J, of the block means, is lower by the
    blocks' scatter)."""
    demos = toy.planted_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        model = fit(demos, quick_options(n_gaussians=3, core_spacing=0.05, subsample=1))
    assert built_stages and max(stage.x.shape[0] for stage in built_stages) < demos.n_samples / 2
    r = model.fit_result
    x, v = demos.stacked()
    internal = (v - model.velocity(x)) / model.scaling.velocity_scale
    np.testing.assert_allclose(r.objective, np.sum(internal**2) / (2 * len(x)), rtol=1e-6)
    assert r.stages[-1].objective < r.objective
    with pytest.raises(ValueError, match="core_spacing"):
        FitOptions(core_spacing=0.0)


def test_blocks_of_a_number_of_periods():
    """``periods=k`` cuts every k sample periods whatever the speed: on a regular clock the
    blocks are the runs of k consecutive samples (the last sample alone); ``spacing`` with the
    length m of block_length gives the same blocks as ``periods=m``."""
    x, v, t = _curve(n=101)
    xc, vc, n = core.block_means([x], [v], [t], periods=7)
    assert n.sum() == 101 and n[-1] == 1 and np.all(n[:-2] == 7)
    np.testing.assert_allclose(xc[3], x[21:28].mean(axis=0), atol=1e-15)
    np.testing.assert_allclose(vc[3], v[21:28].mean(axis=0), atol=1e-15)
    m = core.block_length([v], [t], 0.05)
    for got, want in zip(core.block_means([x], [v], [t], 0.05), core.block_means([x], [v], [t], periods=m)):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="one of spacing and periods"):
        core.block_means([x], [v], [t], 0.05, periods=3)
    with pytest.raises(ValueError, match="periods"):
        core.block_means([x], [v], [t], periods=0)


def test_the_subsampled_stage_fits_block_means_with_a_core_set(built_stages):
    """With core_spacing the subsampled stage fits block means of ``subsample`` sample periods,
    weighted by their counts (which sum to the number of samples); without it, every
    ``subsample``-th sample of each demo and its last, unweighted."""
    demos = toy.planted_demos()

    def first_joint(options: FitOptions):
        built_stages.clear()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)
            model = fit(demos, options)
        return model, next(s for s in built_stages if s.name == "joint_subsampled")

    model, sub = first_joint(quick_options(n_gaussians=3, core_spacing=0.05, subsample=10))
    sc = model.scaling
    xb, vb, nb = core.block_means([p / sc.position_scale for p in demos.positions],
                                  [v / sc.velocity_scale for v in demos.velocities],
                                  [t * sc.time_scale for t in demos.times], periods=10)
    assert nb.sum() == demos.n_samples and np.max(nb) == 10 and len(nb) < demos.n_samples / 8
    np.testing.assert_allclose(sub.x, xb, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(sub.v, vb, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(sub.counts, nb)
    _, plain = first_joint(quick_options(n_gaussians=3, subsample=10, core_spacing=None))
    xs, _ = demos.subsample(10).stacked()
    assert plain.counts is None
    np.testing.assert_allclose(plain.x, xs / sc.position_scale, rtol=1e-12)
