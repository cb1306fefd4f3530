"""Metrics on hand-computed cases, DTW against a brute-force reference, convergence checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from clfgmr.metrics import (
    climb_fraction,
    convergence_from_random_starts,
    correction_ratio,
    dtw_distance,
    evaluate_demos,
    quadrilateral_areas,
    swept_error_area,
    velocity_rms,
)
from problems import toy


def test_sea_of_two_parallel_lines_is_length_times_offset():
    t = np.linspace(0, 3.0, 31)
    demo = np.column_stack([t, np.zeros_like(t)])
    repro = np.column_stack([t, np.full_like(t, 0.4)])
    assert swept_error_area(demo, repro) == pytest.approx(3.0 * 0.4, rel=1e-12)


def test_sea_of_identical_curves_is_zero():
    t = np.linspace(0, 1, 50)
    c = np.column_stack([np.cos(3 * t), np.sin(2 * t)])
    assert swept_error_area(c, c) == 0.0


def test_sea_of_a_crossing_pair_adds_the_two_triangles():
    """Demo (0,0)->(2,0), reproduction (0,1)->(2,-1): the quadrilateral is a bow tie with two
    triangles of area 1/2 each (the shoelace formula would give 0)."""
    demo = np.array([[0.0, 0.0], [2.0, 0.0]])
    repro = np.array([[0.0, 1.0], [2.0, -1.0]])
    assert swept_error_area(demo, repro) == pytest.approx(1.0, rel=1e-12)
    # the other kind of bow tie: the rungs cross (reproduction runs backwards)
    areas = quadrilateral_areas([[0, 0]], [[2, 0]], [[0, 1]], [[2, 1]])
    assert areas[0] == pytest.approx(1.0)
    # a concave (simple) quadrilateral keeps its shoelace area: triangle (0,0),(4,0),(2,3) of
    # area 6 minus the notch (4,0),(2,1),(2,3) of area 2
    concave = quadrilateral_areas([[0, 0]], [[4, 0]], [[2, 1]], [[2, 3]])
    assert concave[0] == pytest.approx(4.0)


def _dtw_reference(a, b):
    n, m = len(a), len(b)
    d = np.full((n + 1, m + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            c = np.linalg.norm(a[i - 1] - b[j - 1])
            d[i, j] = c + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
    return d[n, m]


def test_dtw_against_brute_force_and_known_values():
    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (5, 9), (17, 12), (30, 30)]:
        a, b = rng.normal(size=(n, 2)), rng.normal(size=(m, 2))
        assert dtw_distance(a, b) == pytest.approx(_dtw_reference(a, b), rel=1e-12)
    line = np.array([[0.0, 0], [1, 0], [2, 0]])
    stretched = np.array([[0.0, 0], [1, 0], [1, 0], [2, 0]])
    assert dtw_distance(line, stretched) == 0.0
    assert dtw_distance(line, line + [0, 0.5]) == pytest.approx(1.5)


def test_vrms_is_zero_on_exact_demonstrations_and_evaluate_demos():
    model = toy.planted_model()
    demos = toy.planted_demos(model)
    assert velocity_rms(model, demos) < 1e-12
    scores = evaluate_demos(model, demos)
    for s in scores:
        # the demos are rollouts of the model itself: reproduction = demo
        assert s.sea < 1e-9 and s.dtw < 1e-6 and s.vrms < 1e-12
        assert s.final_distance_5x <= s.final_distance


def _line_to_target(d: int = 2):
    """Three demos moving straight to the target, v = -x (x = x0 e^-t)."""
    from clfgmr import Demonstrations

    t = np.linspace(0.0, 3.0, 61)
    starts = [np.r_[1.0, 0.5, 0.2][:d], np.r_[-0.8, 0.3, -0.4][:d], np.r_[0.2, -1.1, 0.6][:d]]
    pos = [np.exp(-t)[:, None] * s for s in starts]
    return Demonstrations.from_arrays(pos, times=[t] * 3, velocities=[-p for p in pos])


@pytest.mark.parametrize("rho0", [0.05, 0.1, 0.3])
def test_correction_ratio_closed_forms(rho0):
    """V = |x|^2, b = 2x. A GMR v = -x descends V faster than Sontag asks (a + rho = |x|^2
    (-2 + rho0 sqrt 20) < 0): no correction, ratio 0 exactly. A GMR v = +x climbs it: Sontag's
    u = -(a + rho) b / |b|^2 = -(1 + rho0 sqrt 5) x, so against demos v = -x the ratio is
    1 + rho0 sqrt 5 on every sample, and evaluate_demos reports it per demo."""
    demos = _line_to_target()
    toward = toy.linear_spiral_model(-np.eye(2), rho0=rho0)
    assert correction_ratio(toward, demos) == 0.0
    away = toy.linear_spiral_model(np.eye(2), rho0=rho0)
    assert correction_ratio(away, demos) == pytest.approx(1 + rho0 * np.sqrt(5), rel=1e-12)
    scores = evaluate_demos(away, demos)
    assert [s.correction for s in scores] == pytest.approx([1 + rho0 * np.sqrt(5)] * 3, rel=1e-12)
    assert all(np.isnan(s.correction) for s in evaluate_demos(away, demos, field="gmr"))


def test_correction_ratio_uses_the_distance_components_only():
    """A 3-D model without a state description is measured on its first two components (the
    plane distance_to_target uses): the third component's correction does not enter, and demos
    that do not move there give inf."""
    from clfgmr import Demonstrations

    demos = _line_to_target(3)
    # V = x^T P x with P = diag(e, e, 1): Sontag's u is along b = 2 P x, almost all on the third component
    model = dataclasses.replace(toy.linear_spiral_model(np.diag([-0.1, -0.1, 3.0])), p0=np.diag([1e-3, 1e-3, 1.0]))
    x, _ = demos.stacked()
    change = model.velocity(x) - model.gmr_velocity(x)
    expected = np.sqrt(np.sum(change[:, :2] ** 2) / np.sum(x[:, :2] ** 2))  # v = -x: |v| = |x|
    every = np.sqrt(np.sum(change**2) / np.sum(x**2))
    assert 0 < expected < 0.01 * every  # the two measures differ by orders of magnitude here
    assert correction_ratio(model, demos) == pytest.approx(expected, rel=1e-12)
    z = np.linspace(1.0, 0.0, 6)
    vertical = Demonstrations.from_arrays([np.column_stack([0 * z, 0 * z, z])], times=[np.arange(6.0)],
                                          velocities=[np.tile([0.0, 0.0, -0.2], (6, 1))])
    assert correction_ratio(model, vertical) == np.inf


def test_climb_fraction_closed_form_on_v_equal_x_squared():
    """V = |x|^2 (grad V = 2x): a demo climbs V exactly where x . v > 0. One demo along a line
    that first moves away from the target (20 samples, v = +x), then back (40, v = -x), and ends
    on it (grad V = 0: left out of the count): 20 / 60. The GMR does not enter."""
    from clfgmr import Demonstrations

    t = np.arange(61.0)
    r = np.r_[1.0 + 0.1 * t[:20], np.linspace(3.0, 0.0, 41)]
    pos = np.column_stack([r, 0.5 * r])
    vel = np.r_[np.tile([1.0], 20), np.tile([-1.0], 41)][:, None] * pos
    demos = Demonstrations.from_arrays([pos], times=[t], velocities=[vel])
    for a_mat in (-np.eye(2), np.eye(2), np.array([[0.0, 1.0], [-1.0, 0.0]])):
        assert climb_fraction(toy.linear_spiral_model(a_mat), demos) == 20 / 60
    scores = evaluate_demos(toy.linear_spiral_model(-np.eye(2)), demos)
    assert scores[0].climb == 20 / 60
    assert np.isnan(evaluate_demos(toy.linear_spiral_model(-np.eye(2)), demos, field="gmr")[0].climb)


def test_climb_fraction_against_finite_differences_of_the_energy():
    """An asymmetric V (the planted model's WSAQF, scaled states): the sign of grad V . v against
    central differences of ``model.energy`` along v, on random samples away from a = 0."""
    from clfgmr import Demonstrations, Scaling

    model = dataclasses.replace(toy.planted_model(), scaling=Scaling(np.array([2.0, 0.5]), 0.7))
    rng = np.random.default_rng(3)
    x, v = rng.uniform(-2, 2, (400, 2)), rng.normal(size=(400, 2))
    h = 1e-6
    a = (model.energy(x + h * v) - model.energy(x - h * v)) / (2 * h)
    keep = np.abs(a) > 1e-3 * np.abs(a).max()  # the sign is unambiguous there
    demos = Demonstrations.from_arrays([x[keep]], times=[np.arange(float(keep.sum()))], velocities=[v[keep]])
    expected = float(np.mean(a[keep] > 0))
    assert 0.2 < expected < 0.8
    assert climb_fraction(model, demos) == expected


def test_random_start_convergence_of_a_known_stable_model():
    demos, a_mat = toy.linear_spiral()
    model = toy.linear_spiral_model(a_mat)
    report = convergence_from_random_starts(model, demos, n_starts=1000, horizon_factor=5.0)
    assert report.n_starts == 1000 and report.fraction == 1.0
    assert report.worst_distance <= report.tolerance


def test_settled_level_is_inside_the_tolerance_on_samples():
    """V(x) < settled_level(tol) => distance < tol, checked on states packed around the level set."""
    import dataclasses

    from clfgmr.metrics import distance_to_target, settled_level
    from problems.toy import random_model

    from helpers import random_warp

    for d, seed, warped in ((2, 1, False), (3, 2, False), (2, 3, True), (3, 4, True)):
        model = random_model(d, 4, 2, seed=seed)
        if warped:  # V = W(tau(x)): the level of the contraction bound of tau
            model = dataclasses.replace(model, warp=random_warp(d, n_layers=1, n_centres=4, seed=seed, size=0.3))
        tol = 2.0
        level = settled_level(model, tol)
        rng = np.random.default_rng(seed)
        z = rng.normal(size=(50000, d)) * np.geomspace(1e-4, 0.3, 50000)[:, None]
        x = z * model.scaling.position_scale
        inside = model.energy(x) < level
        assert inside.sum() > 100 and (~inside).sum() > 100  # the check is not vacuous
        assert np.all(distance_to_target(model, x[inside]) < tol)


def test_convergence_stopped_when_settled_agrees_with_the_full_horizon():
    from problems import toy as _toy

    demos, a_mat = _toy.linear_spiral()
    model = _toy.linear_spiral_model(a_mat)
    fast = convergence_from_random_starts(model, demos, n_starts=300, seed=3)
    full = convergence_from_random_starts(model, demos, n_starts=300, seed=3, stop_when_settled=False)
    assert fast.fraction == full.fraction == 1.0
    assert fast.settled_early == 300 and full.settled_early == 0
    assert np.all(fast.final_distances < fast.tolerance)
    # the starts that were stopped early are, at the full horizon, still within the tolerance
    assert np.all(full.final_distances <= fast.tolerance)
    calls = []
    convergence_from_random_starts(model, demos, n_starts=20, progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1][0] == calls[-1][1] and all(b == calls[0][1] for _, b in calls)


def test_advance_is_the_end_of_the_rollout_bit_for_bit():
    from problems.toy import random_model

    model = random_model(3, 5, 1, seed=7)
    starts = np.random.default_rng(0).normal(size=(7, 3))
    for method in ("rk4", "euler"):
        path = model.rollout(starts, 0.05, 123, method=method)
        np.testing.assert_array_equal(model.advance(starts, 0.05, 123, method=method), path[:, -1])
        np.testing.assert_array_equal(model.advance(starts[0], 0.05, 123, method=method), path[0, -1])
    np.testing.assert_array_equal(model.advance(starts, 0.05, 0), starts)


def test_the_compiled_step_computes_the_same_numbers(monkeypatch):
    """Long rollouts run a JIT-compiled step (when a C compiler is there); it must agree with
    CasADi's virtual machine bit for bit (no FMA contraction, no fast-math)."""
    import shutil

    from clfgmr import integrate
    from problems.toy import random_model

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler: the virtual machine is used")
    model = random_model(3, 6, 1, seed=11)
    step = model._step("closed-loop", "rk4")
    fast = model._compiled_step("closed-loop", "rk4")
    assert fast is not step and model._compiled_step("closed-loop", "rk4") is fast  # compiled, and kept by the model
    assert integrate.compiled(step) is not step
    starts = np.random.default_rng(1).normal(size=(50, 3)) * model.scaling.position_scale
    monkeypatch.setattr(integrate, "JIT_MIN_STEPS", 1)
    jit = model.advance(starts, 0.05, 400)
    path = model.rollout(starts, 0.05, 400)
    monkeypatch.setattr(integrate, "JIT_MIN_STEPS", 10**12)
    used = []
    real_fast = integrate._fast
    monkeypatch.setattr(integrate, "_fast", lambda *a: used.append(real_fast(*a).name()) or real_fast(*a))
    short = model.advance(starts, 0.05, 400)  # too short to compile, but compiled already: it runs compiled
    vm = random_model(3, 6, 1, seed=11).advance(starts, 0.05, 400)  # the same model, never compiled
    assert used == ["clfgmr_rk4_jit", "clfgmr_rk4"]
    np.testing.assert_array_equal(jit, vm)
    np.testing.assert_array_equal(short, vm)
    np.testing.assert_array_equal(path[:, -1], vm)
