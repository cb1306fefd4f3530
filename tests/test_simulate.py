"""Disturbance rollouts: closed forms for drift, agreement with the plain rollout, re-convergence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from clfgmr import StateSpace
from clfgmr.simulate import Disturbance, simulate
from problems import toy


def _vessel_like(model):
    return dataclasses.replace(model, state=StateSpace.of_kind("xy"))


def test_no_disturbance_equals_the_model_rollout():
    model = toy.planted_model()
    x0 = np.array([-1.0, 0.6])
    run = simulate(model, x0, 4.0, 0.04)
    np.testing.assert_allclose(run.states, model.rollout(x0, 0.04, 100), rtol=1e-12, atol=1e-14)
    assert run.final_distance < 0.5 * run.distance[0]


def test_engine_off_drifts_exactly_with_a_constant_current():
    model = _vessel_like(toy.planted_model())
    x0 = np.array([-1.0, 0.6])
    c = (0.05, -0.02)
    run = simulate(model, x0, 3.0, 0.01, Disturbance(current=c, engine_off=(0.0, 1.0)))
    k = int(round(1.0 / 0.01))
    np.testing.assert_allclose(run.states[k], x0 + np.array(c) * 1.0, rtol=1e-12)
    assert not run.guidance_on[: k].any() and run.guidance_on[k:].all()


def test_reconverges_after_a_perturbation_and_reports_when():
    model = _vessel_like(toy.planted_model())
    run = simulate(model, np.array([-1.0, 0.6]), 12.0, 0.02,
                   Disturbance(current=(0.3, 0.0), engine_off=(1.0, 2.0), compensated=True), tolerance=0.02)
    assert run.converged and run.settled_at > 2.0
    assert run.final_distance <= 0.02


def test_a_constant_current_shifts_the_rest_point():
    """With f + c the vessel settles where f(x) = -c (not at the target); the report says so."""
    model = _vessel_like(toy.planted_model())
    c = np.array([0.2, 0.0])
    run = simulate(model, np.array([-1.0, 0.6]), 30.0, 0.02, Disturbance(current=tuple(c)), tolerance=1e-3)
    end = run.states[-1]
    np.testing.assert_allclose(model.velocity(end), -c, atol=5e-3)
    assert not run.converged and run.final_distance > 1e-3


def test_slowly_varying_current_and_validation():
    d = Disturbance(current=(0.1, 0.0), current_amplitude=0.5, current_period=100.0)
    np.testing.assert_allclose(d.current_at(25.0), [0.15, 0.0])
    with pytest.raises(ValueError):
        Disturbance(engine_off=(5.0, 2.0))
    polar = dataclasses.replace(toy.planted_model(), state=StateSpace.of_kind("polar"))
    with pytest.raises(ValueError, match="polar"):
        simulate(polar, [0.5, 0.1], 1.0, 0.1, Disturbance(current=(0.1, 0.0)))


def test_a_diverging_run_stops_at_its_last_finite_state_and_never_settles():
    """An absurd current overflows the state within a few steps: the run ends at its last finite
    state, says when it diverged, and is not reported as settled (it used to say it settled)."""
    model = _vessel_like(toy.planted_model())
    run = simulate(model, [-1.0, 0.6], 5.0, 0.1, Disturbance(current=(1e306, 0.0)))
    assert run.diverged_at is not None and 0 < run.diverged_at <= 5.0
    assert np.all(np.isfinite(run.states)) and np.all(np.isfinite(run.distance))
    assert run.t[-1] < run.diverged_at and len(run.t) == len(run.states) == len(run.guidance_on)
    assert run.settled_at is None and not run.converged
    calm = simulate(model, [-1.0, 0.6], 5.0, 0.1)
    assert calm.diverged_at is None and len(calm.t) == 51
