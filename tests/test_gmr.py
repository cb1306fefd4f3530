"""GMR field against the independent `gmr` package, and the joint <-> regression conversion."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from clfgmr.gmr import GMMParameters, fit_gmm, gmr_field, responsibilities

gmr = pytest.importorskip("gmr")


def random_gmm(k: int, d: int, seed: int) -> GMMParameters:
    rng = np.random.default_rng(seed)
    priors = rng.uniform(0.2, 1.0, k)
    means = rng.normal(size=(k, 2 * d))
    covs = []
    for _ in range(k):
        a = rng.normal(size=(2 * d, 2 * d))
        covs.append(a @ a.T / (2 * d) + 0.2 * np.eye(2 * d))
    return GMMParameters(priors / priors.sum(), means, np.array(covs))


def field_fn(params: GMMParameters, n: int) -> ca.Function:
    reg = params.to_regression()
    x = ca.MX.sym("x", params.n_dims, n)
    v = gmr_field(x, ca.DM(reg.priors), [ca.DM(m) for m in reg.mu_x], [ca.DM(w) for w in reg.precision_chol],
                  [ca.DM(a) for a in reg.gains], [ca.DM(c) for c in reg.offsets])
    return ca.Function("f", [x], [v])


@pytest.mark.parametrize(("k", "d", "seed"), [(1, 1, 0), (3, 1, 1), (5, 2, 2), (12, 3, 3)])
def test_gmr_matches_gmr_package(k, d, seed):
    params = random_gmm(k, d, seed)
    rng = np.random.default_rng(seed + 100)
    x = rng.normal(scale=1.5, size=(400, d))
    ours = np.array(field_fn(params, x.shape[0])(x.T)).T
    reference = gmr.GMM(n_components=k, priors=params.priors, means=params.means,
                        covariances=params.covariances).predict(np.arange(d), x)
    # Both compute the same conditional mean in double precision; 1e-10 leaves room for the
    # different (but exact) algebra: triangular solves here, matrix inverses there.
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-10 * max(1.0, np.abs(reference).max()))


def test_joint_regression_round_trip():
    params = random_gmm(4, 3, 7)
    back = params.to_regression().to_joint()
    np.testing.assert_allclose(back.priors, params.priors, atol=1e-14)
    np.testing.assert_allclose(back.means, params.means, atol=1e-12)
    np.testing.assert_allclose(back.covariances, params.covariances, atol=1e-11)


def test_responsibilities_far_from_every_gaussian_are_finite():
    params = random_gmm(5, 2, 3)
    reg = params.to_regression()
    # exponents here are ~ -1e10: a naive exp() underflows every component to 0 and 0/0 = NaN
    far = np.array([[1e5, -1e5], [-3e5, 2e5], [0.0, 1e6]]).T
    x = ca.MX.sym("x", 2, 3)
    g = ca.Function("g", [x], [responsibilities(x, ca.DM(reg.priors), [ca.DM(m) for m in reg.mu_x],
                                                [ca.DM(w) for w in reg.precision_chol])])
    gamma = np.array(g(far))
    assert np.all(np.isfinite(gamma))
    np.testing.assert_allclose(gamma.sum(axis=0), 1.0, atol=1e-12)
    v = np.array(field_fn(params, 3)(far))
    assert np.all(np.isfinite(v))


def test_fit_gmm_is_seeded():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 2))
    v = -x + 0.1 * rng.normal(size=(300, 2))
    a = fit_gmm(x, v, 3, random_state=4)
    b = fit_gmm(x, v, 3, random_state=4)
    np.testing.assert_array_equal(a.means, b.means)
    assert a.n_components == 3 and a.n_dims == 2


def test_gmm_parameters_validation():
    good = random_gmm(2, 1, 0)
    with pytest.raises(ValueError, match="sum to 1"):
        GMMParameters(good.priors * 2, good.means, good.covariances)
    bad = good.covariances.copy()
    bad[0] = -np.eye(2)
    with pytest.raises(ValueError, match="positive definite"):
        GMMParameters(good.priors, good.means, bad)
    with pytest.raises(ValueError, match="shape"):
        GMMParameters(good.priors, good.means[:, :1], good.covariances)


def test_fit_gmm_starts_em_from_a_given_mixture():
    """EM from a given start: deterministic (the seed is unused) and refused when its shape does
    not match the data."""
    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(-2.0, 0.3, (200, 1)), rng.normal(2.0, 0.3, (200, 1))]
    v = -x + rng.normal(0, 0.05, x.shape)
    start = GMMParameters(np.array([0.5, 0.5]), np.array([[-1.0, 1.0], [1.0, -1.0]]),
                          np.array([np.eye(2), np.eye(2)]))
    a = fit_gmm(x, v, 2, 0, init=start)
    b = fit_gmm(x, v, 2, 123, n_init=5, init=start)
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_allclose(a.means[:, 0], [-2.0, 2.0], atol=0.1)  # EM kept the start's order
    with pytest.raises(ValueError, match="initial mixture"):
        fit_gmm(x, v, 3, 0, init=start)


def test_coverage_is_one_minus_the_product_of_the_gaussians_misses():
    """psi(x) = 1 - prod_k (1 - exp(-|W_k (x - mu_k)|^2 / 2)) against scipy's Mahalanobis
    distance from the joint covariances' position blocks (an independent path from W_k)."""
    from scipy.spatial.distance import mahalanobis

    from clfgmr.gmr import coverage

    params = random_gmm(4, 2, seed=5)
    reg = params.to_regression()
    x = np.random.default_rng(1).normal(scale=2.0, size=(50, 2))
    got = np.array(coverage(ca.DM(x.T), [ca.DM(m) for m in reg.mu_x], [ca.DM(w) for w in reg.precision_chol])).ravel()
    miss = np.ones(len(x))
    for mean, cov in zip(params.means, params.covariances):
        vi = np.linalg.inv(cov[:2, :2])
        miss *= np.array([1 - np.exp(-0.5 * mahalanobis(xi, mean[:2], vi) ** 2) for xi in x])
    np.testing.assert_allclose(got, 1 - miss, rtol=1e-12, atol=1e-15)
    centre = np.array(coverage(ca.DM(params.means[0, :2]), [ca.DM(m) for m in reg.mu_x],
                               [ca.DM(w) for w in reg.precision_chol])).ravel()
    assert centre[0] == pytest.approx(1.0, abs=1e-15)  # at a centre one factor vanishes
    far = np.array(coverage(ca.DM([[1e6], [1e6]]), [ca.DM(m) for m in reg.mu_x], [ca.DM(w) for w in reg.precision_chol]))
    assert far.item() == 0.0


def test_the_log_sum_exp_shift_is_the_exact_maximum_whatever_the_order():
    """_sym.larger is max(a, b) exactly (b where either is NaN, as C's ``a > b ? a : b``), so the
    largest shifted exponent of every point is exactly 0 and the floor exactly -500: the exported
    C takes the same maximum as a tree (clfgmr._cgated) and still has the model's bits. The
    running form 0.5 (a + b + |a - b|) misses by a rounding on such values (checked here too)."""
    from clfgmr._sym import larger, maximum
    from clfgmr.gmr import EXP_FLOOR, shifted_exponents

    rng = np.random.default_rng(5)
    a = rng.normal(size=2000) * 10.0 ** rng.integers(-3, 4, 2000)
    b = a + rng.normal(size=2000) * 10.0 ** rng.integers(-17, 1, 2000)
    sa, sb = ca.SX.sym("a"), ca.SX.sym("b")
    exact = ca.Function("larger", [sa, sb], [larger(sa, sb)]).map(a.size)
    running = ca.Function("maximum", [sa, sb], [maximum(sa, sb)]).map(a.size)
    np.testing.assert_array_equal(np.array(exact(a, b)).ravel(), np.maximum(a, b))
    assert np.any(np.array(running(a, b)).ravel() != np.maximum(a, b))  # what the exact form removes
    one = ca.Function("larger", [sa, sb], [larger(sa, sb)])
    assert float(one(float("nan"), 1.0)) == 1.0 and np.isnan(float(one(1.0, float("nan"))))

    params = random_gmm(12, 3, 4).to_regression()
    x = rng.normal(size=(3, 4000)) * np.repeat([2.0, 40.0], 2000)  # near the Gaussians and far (at the floor)
    xs = ca.MX.sym("x", 3, x.shape[1])
    m = np.array(ca.Function("m", [xs], [shifted_exponents(xs, ca.DM(params.priors), [ca.DM(c) for c in params.mu_x],
                                                          [ca.DM(w) for w in params.precision_chol])])(x))
    assert np.all(m.max(axis=0) == 0.0) and m.min() >= EXP_FLOOR
    assert np.mean(np.any(m == EXP_FLOOR, axis=0)) > 0.1  # the floor is reached, exactly
