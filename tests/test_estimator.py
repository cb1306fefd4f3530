"""clfgmr.estimator: scikit-learn's conventions (clone, get/set_params) and model selection with
GridSearchCV over held-out demonstrations."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.model_selection import GridSearchCV, LeaveOneGroupOut

from clfgmr import FitWarning
from clfgmr.estimator import GuidanceEstimator, from_samples, to_samples
from clfgmr.metrics import evaluate_demos
from problems import toy


@pytest.fixture(scope="module")
def demos():
    return toy.planted_demos(toy.planted_model(), n_samples=60)


def test_samples_round_trip(demos):
    x, groups = to_samples(demos)
    assert x.shape == (demos.n_samples, 2 + demos.n_dims) and set(groups) == {0.0, 1.0, 2.0}
    back = from_samples(x)
    assert back.n_demos == demos.n_demos
    for a, b, ta, tb in zip(back.positions, demos.positions, back.times, demos.times):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ta, tb)
    with pytest.raises(ValueError, match="rows"):
        from_samples(np.zeros((5, 2)))


def test_params_clone_and_score(demos):
    est = GuidanceEstimator(n_gaussians=3, options={"max_iter": 30})
    assert est.get_params()["n_gaussians"] == 3
    est.set_params(n_asym=0, rho0=0.2)
    twin = clone(est)
    assert twin.get_params() == est.get_params() and not hasattr(twin, "model_")
    with pytest.raises(ValueError, match="not fitted"):
        twin.score(demos)
    x, _ = to_samples(demos)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        est.fit(x)
    assert est.model_.n_gaussians == 3 and est.model_.n_asym == 0 and est.model_.rho0 == 0.2
    # the score is minus the mean SEA of the reproductions, as metrics computes it
    expected = -np.mean([s.sea for s in evaluate_demos(est.model_, demos)])
    assert est.score(x) == pytest.approx(expected, rel=1e-12)
    assert est.score(demos) == pytest.approx(expected, rel=1e-12)


def test_grid_search_over_held_out_demonstrations(demos):
    x, groups = to_samples(demos)
    search = GridSearchCV(GuidanceEstimator(options={"max_iter": 25}), {"n_gaussians": [2, 3]}, cv=LeaveOneGroupOut())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        search.fit(x, groups=groups)
    scores = search.cv_results_["mean_test_score"]
    assert scores.shape == (2,) and np.all(np.isfinite(scores)) and np.all(scores <= 0)
    assert search.best_params_["n_gaussians"] == [2, 3][int(np.argmax(scores))]
    assert search.best_estimator_.model_.n_gaussians == search.best_params_["n_gaussians"]
