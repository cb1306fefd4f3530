"""WSAQF energy, its gradient, and Sontag's controller against closed forms and identities."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from clfgmr.clf import energy, energy_gradient, sontag_control


def spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.3 * np.eye(d))


def clf_params(d, l, seed):
    rng = np.random.default_rng(seed)
    return spd(rng, d), [spd(rng, d) for _ in range(l)], [rng.normal(size=d) for _ in range(l)]


def functions(d, n, p0, ps, mus):
    x = ca.MX.sym("x", d, n)
    args = (ca.DM(p0), [ca.DM(p) for p in ps], [ca.DM(m) for m in mus])
    v = energy(x, *args)
    return (ca.Function("V", [x], [v]), ca.Function("g", [x], [energy_gradient(x, *args)]),
            ca.Function("ad", [x], [ca.jacobian(ca.sum2(v), x).reshape((d, n))]))


def paper_gradient(x, p0, ps, mus):
    """Eq. (Vnabla) of the paper, literally, in numpy (independent reference)."""
    g = (p0 + p0.T) @ x
    for p, mu in zip(ps, mus):
        sigma = x @ p @ (x - mu)
        if sigma >= 0:
            g = g + 2 * sigma * (p @ (x - mu) + p.T @ x)
    return g


def paper_energy(x, p0, ps, mus):
    return x @ p0 @ x + sum(max(x @ p @ (x - mu), 0.0) ** 2 for p, mu in zip(ps, mus))


@pytest.mark.parametrize(("d", "l"), [(1, 1), (2, 0), (2, 1), (2, 3), (3, 2)])
def test_gradient_matches_paper_closed_form_ad_and_finite_differences(d, l):
    p0, ps, mus = clf_params(d, l, seed=10 * d + l)
    rng = np.random.default_rng(1)
    x = rng.normal(scale=2.0, size=(200, d))
    f_v, f_g, f_ad = functions(d, x.shape[0], p0, ps, mus)
    ours = np.array(f_g(x.T)).T
    ref = np.array([paper_gradient(xi, p0, ps, mus) for xi in x])
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ours, np.array(f_ad(x.T)).T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.array(f_v(x.T)).ravel(), [paper_energy(xi, p0, ps, mus) for xi in x], rtol=1e-13)
    # central differences: error O(h^2 V''') ~ 1e-9 at h = 1e-5 for these O(1) quantities
    h = 1e-5
    fd = np.zeros_like(x)
    for i in range(d):
        e = np.zeros(d)
        e[i] = h
        fd[:, i] = (np.array(f_v((x + e).T)).ravel() - np.array(f_v((x - e).T)).ravel()) / (2 * h)
    np.testing.assert_allclose(ours, fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("d", "l"), [(2, 0), (2, 1), (3, 2)])
def test_energy_is_positive_and_radially_increasing(d, l):
    p0, ps, mus = clf_params(d, l, seed=3)
    rng = np.random.default_rng(2)
    x = rng.normal(scale=3.0, size=(2000, d))
    f_v, f_g, _ = functions(d, x.shape[0], p0, ps, mus)
    assert np.all(np.array(f_v(x.T)) > 0)
    assert np.all(np.sum(x * np.array(f_g(x.T)).T, axis=1) > 0)  # x . grad V > 0 (Lemma 1)
    f0 = functions(d, 1, p0, ps, mus)
    assert float(f0[0](np.zeros(d))) == 0.0


def control_fn(d, n, rho0):
    v = ca.MX.sym("v", d, n)
    b = ca.MX.sym("b", d, n)
    return ca.Function("u", [v, b], [sontag_control(v, b, rho0)])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    st.floats(0.01, 0.99),
)
@example([0.0, 0.0, 0.0], [0.0, 0.0, 5.489276555573242e-162], 0.0625)  # |b|^2 subnormal: dV/dt rounds to 0
@example([0.0, 0.0, 0.0], [0.0, 0.0, 1.5e-154], 0.01)  # |b|^2 just normal: dV/dt < 0 still representable
def test_sontag_identity(v, b, rho0):
    v, b = np.array(v), np.array(b)
    u = np.array(control_fn(3, 1, rho0)(v, b)).ravel()
    a = b @ v
    nb2 = b @ b
    rho = rho0 * np.sqrt(a**2 + nb2**2)
    vdot = b @ (v + u)
    expected = min(a, -rho)
    assert np.isfinite(vdot)
    assert vdot == pytest.approx(expected, rel=1e-9, abs=1e-9 * (1 + abs(a) + nb2**2))
    if nb2 >= np.finfo(float).tiny:  # |b|^2 a normal double: below it -rho0 |b|^2 is not representable
        assert vdot < 0


@pytest.mark.parametrize("scale", [0.0, 1e-300, 1e-200, 1e-100, 1e-30, 1e-12, 1e-8])
def test_control_is_finite_near_the_target(scale):
    """u must not be NaN/inf where grad V underflows, and u(0) = 0 exactly."""
    p0, ps, mus = clf_params(2, 1, seed=5)
    d = 2
    x = ca.SX.sym("x", d)
    v_vec = np.array([0.7, -0.4])
    v_hat = ca.DM(v_vec)  # a GMR field that does not vanish at the target (the usual case)
    args = (ca.DM(p0), [ca.DM(p) for p in ps], [ca.DM(m) for m in mus])
    u = sontag_control(ca.repmat(v_hat, 1, 1), energy_gradient(x, *args), 0.1)
    fu = ca.Function("u", [x], [u, ca.jacobian(u, x)])
    for direction in (np.array([1.0, 0.0]), np.array([-0.6, 0.8]), np.array([0.3, -0.9])):
        val, jac = (np.array(o) for o in fu(scale * direction))
        assert np.all(np.isfinite(val)), (scale, direction, val)
        if scale == 0.0:
            assert np.all(val == 0.0)
        else:
            assert np.linalg.norm(val) <= np.linalg.norm(v_vec) * (1 + 0.1)  # |u| <= (1 + rho0) |v_hat|


def test_control_derivatives_are_finite_at_the_target():
    """The fit differentiates u with respect to parameters at data points with x = 0."""
    theta = ca.MX.sym("theta", 3)
    x = ca.DM.zeros(2, 1)
    p0 = ca.vertcat(ca.horzcat(theta[0], 0), ca.horzcat(theta[1], theta[2]))
    p0 = ca.mtimes(p0, p0.T)
    u = sontag_control(ca.DM([0.5, 0.2]), energy_gradient(x, p0, [], []), 0.1)
    f = ca.Function("f", [theta], [u, ca.jacobian(u, theta), ca.hessian(ca.sumsqr(u), theta)[0]])
    for out in f([1.0, 0.2, 0.7]):
        assert np.all(np.isfinite(np.array(out)))
