"""The decision vector: symbolic and numeric unpacking agree, packing round-trips."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from clfgmr.fit import Layout
from clfgmr.gmr import gmr_field

from helpers import random_theta


@pytest.mark.parametrize(("d", "k", "l"), [(1, 3, 1), (2, 5, 1), (3, 12, 2), (3, 4, 0)])
def test_symbolic_and_numeric_unpacking_agree(d, k, l):
    lay = Layout(d, k, l)
    rng = np.random.default_rng(d * 100 + k)
    theta = rng.normal(size=lay.size)
    theta[lay.diagonal_mask()] = np.abs(theta[lay.diagonal_mask()]) + 0.5
    theta[lay.slices()["priors"]] = np.abs(theta[lay.slices()["priors"]]) + 0.1
    p = lay.unpack(theta)
    np.testing.assert_array_equal(lay.pack(**p), theta)
    for w in p["precision_chol"]:
        assert np.all(np.triu(w, 1) == 0)
    s = ca.MX.sym("s", lay.size)
    sym = lay.unpack_sym(s)
    x = ca.DM(rng.normal(size=(d, 40)))
    f = ca.Function("f", [s], [gmr_field(x, sym["priors"], sym["mu_x"], sym["precision_chol"], sym["gains"], sym["offsets"])])
    numeric = gmr_field(x, ca.DM(p["priors"]), [ca.DM(m) for m in p["mu_x"]], [ca.DM(w) for w in p["precision_chol"]],
                        [ca.DM(a) for a in p["gains"]], [ca.DM(c) for c in p["offsets"]])
    # Same parameters, same formula; MX and DM evaluation may round differently in the last bit.
    np.testing.assert_allclose(np.array(f(theta)), np.array(numeric), rtol=1e-13, atol=1e-15)
    r0 = ca.Function("r0", [s], [sym["p0_chol"]])(theta)
    np.testing.assert_array_equal(np.array(r0), p["p0_chol"])
    for i in range(l):
        np.testing.assert_array_equal(np.array(ca.Function("r", [s], [sym["p_chol"][i]])(theta)), p["p_chol"][i])


@pytest.mark.parametrize(("d", "k", "seed"), [(1, 3, 0), (2, 5, 1), (3, 12, 2), (2, 1, 3)])
def test_rest_at_target_parametrisation_rests_for_any_parameters(d, k, seed):
    """With rest_at_target, v_gmr(0) = 0 for random parameters (not only fitted ones), the field
    away from the target is that of the plainly parametrised numbers the projection keeps, and
    the projection is idempotent."""
    from clfgmr.fit._nlp import project

    rest, plain = Layout(d, k, 1, rest_at_target=True), Layout(d, k, 1)
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=rest.size)
    theta[rest.diagonal_mask()] = np.abs(theta[rest.diagonal_mask()]) + 0.5
    theta[rest.slices()["priors"]] = np.abs(theta[rest.slices()["priors"]]) + 0.1
    s = ca.MX.sym("s", rest.size)
    x = ca.DM(np.hstack([np.zeros((d, 1)), rng.normal(size=(d, 30))]))

    def field(layout):
        return ca.Function("f", [s], [layout.field_parameters(s).gmr(x)])

    with_rest = np.array(field(rest)(theta))
    scale = np.abs(np.array(field(plain)(theta))).max()
    assert np.abs(with_rest[:, 0]).max() <= 1e-14 * scale  # at the target
    assert np.abs(np.array(field(plain)(theta))[:, 0]).max() > 1e-3 * scale  # it was not at rest before
    projected = project(rest, theta)
    np.testing.assert_allclose(np.array(field(plain)(projected)), with_rest, rtol=1e-12, atol=1e-14 * scale)
    np.testing.assert_allclose(project(rest, projected), projected, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize(("d", "k"), [(1, 3), (2, 5), (3, 12), (2, 1)])
def test_the_projections_gating_at_the_target_is_the_dm_formula_bit_for_bit(d, k):
    """project() takes gamma(0) from one cached MX Function of theta (_gating_at_target); the
    fitted numbers depend on it, so it must give the doubles of the formula evaluated on DM
    numbers (what the projection did before), exactly, on random valid parameters."""
    from clfgmr.fit._nlp import _gating_at_target
    from clfgmr.gmr import responsibilities

    lay = Layout(d, k, 1, rest_at_target=True)
    rng = np.random.default_rng(10 * d + k)
    for _ in range(50):
        theta = rng.normal(size=lay.size) * rng.choice([0.1, 1.0, 10.0])
        theta[lay.diagonal_mask()] = np.abs(theta[lay.diagonal_mask()]) + 1e-3
        theta[lay.slices()["priors"]] = rng.uniform(0.01, 1.0, k)
        p = lay.unpack(theta)
        want = np.array(responsibilities(ca.DM.zeros(d, 1), ca.DM(p["priors"]), [ca.DM(m) for m in p["mu_x"]],
                                         [ca.DM(w) for w in p["precision_chol"]])).reshape(-1)
        np.testing.assert_array_equal(np.array(_gating_at_target(lay)(theta)).reshape(-1), want)


@pytest.mark.parametrize(("d", "k", "seed", "radius"), [(1, 3, 0, 0.1), (2, 5, 1, 0.3), (3, 12, 2, 0.05), (2, 1, 3, 1.0)])
def test_the_local_rest_rests_for_any_parameters_and_keeps_the_gmr_away_from_the_target(d, k, seed, radius):
    """With ``rest_radius`` the closed loop's GMR is ``v_gmr(x) - exp(-|x|^2 / (2 r^2)) v_gmr(0)``
    for random parameters (the closed form, against the plain GMR of the same numbers): exactly
    0 at the target, Lipschitz there (``|v(x)| / |x|`` bounded as ``x -> 0``), the plain GMR to
    ``e^-32 |v_gmr(0)|`` farther than 8 radii; the offsets are left as they are."""
    from clfgmr.field import LoopSettings, closed_loop

    local, plain = Layout(d, k, 1, rest_radius=radius), Layout(d, k, 1)
    rng = np.random.default_rng(seed)
    theta = random_theta(local, rng)
    s = ca.MX.sym("s", local.size)
    direction = rng.normal(size=(d, 1))
    near = direction / np.linalg.norm(direction) * np.array([[1e-3, 1e-5, 1e-7]])
    x = np.hstack([np.zeros((d, 1)), near, rng.normal(size=(d, 30)) * radius, rng.normal(size=(d, 10)) * 20 * radius])
    settings = LoopSettings(rho0=0.1)

    def field(layout):
        loop = closed_loop(ca.DM(x), layout.field_parameters(s), settings)
        return np.array(ca.Function("f", [s], [loop.v_gmr])(theta))

    with_rest, bare = field(local), field(plain)
    v0 = bare[:, :1]
    assert np.abs(v0).max() > 1e-3 * np.abs(bare).max()  # the check can fail: the GMR was not at rest
    assert np.all(with_rest[:, 0] == 0.0)
    want = bare - v0 * np.exp(-np.sum(x**2, axis=0) / (2 * radius**2))
    np.testing.assert_allclose(with_rest, want, rtol=1e-12, atol=1e-14 * np.abs(bare).max())
    slope = np.linalg.norm(with_rest[:, 1:4], axis=0) / np.linalg.norm(near, axis=0)
    assert slope.max() < 2 * slope[-1] + 1e-12 and np.isfinite(slope).all()  # |v| <= c |x| near the target
    far = np.linalg.norm(x, axis=0) > 8 * radius
    assert far.sum() >= 5
    assert np.abs(with_rest[:, far] - bare[:, far]).max() <= np.exp(-32) * np.abs(v0).max() * (1 + 1e-12)
    offsets = [np.array(ca.Function("o", [s], [ca.vertcat(*lay.field_parameters(s).offsets)])(theta))
               for lay in (local, plain)]
    np.testing.assert_array_equal(offsets[0], offsets[1])
