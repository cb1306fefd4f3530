"""The fitted model: closed forms, CasADi Function use, rollouts, persistence."""

from __future__ import annotations

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

from clfgmr import ModelFileError, fit, load_model, model_hash, save_model
from problems import toy

from helpers import quick_options, rehash


def test_linear_model_closed_form():
    """GMR = A x with V = |x|^2: a + rho < 0 everywhere, so u = 0 and f = A x exactly."""
    _, a_mat = toy.linear_spiral()
    model = toy.linear_spiral_model(a_mat)
    x = np.random.default_rng(0).normal(size=(300, 2))
    np.testing.assert_allclose(model.velocity(x), x @ a_mat.T, rtol=1e-14, atol=1e-14)
    assert np.all(model.control(x) == 0)
    np.testing.assert_allclose(model.energy(x), np.sum(x * x, axis=1), rtol=1e-14)


def test_rollout_matches_matrix_exponential():
    _, a_mat = toy.linear_spiral()
    model = toy.linear_spiral_model(a_mat)
    x0 = np.array([[1.0, 0.0], [0.3, -0.8]])
    dt, n = 0.01, 300
    traj = model.rollout(x0, dt, n)
    assert traj.shape == (2, n + 1, 2)
    exact = np.array([[expm(a_mat * dt * i) @ s for i in range(n + 1)] for s in x0])
    # classical RK4: global error O(dt^4) ~ 1e-8 here
    np.testing.assert_allclose(traj, exact, atol=1e-8)
    single = model.rollout(x0[0], dt, 5)
    assert single.shape == (6, 2)
    np.testing.assert_array_equal(single, traj[0, :6])


def test_euler_rollout_is_the_matrix_power():
    """On x' = A x, explicit Euler is x_n = (I + h A)^n x_0 exactly (to rounding)."""
    _, a_mat = toy.linear_spiral()
    model = toy.linear_spiral_model(a_mat)
    x0 = np.array([[1.0, 0.0], [0.3, -0.8]])
    dt, n = 0.01, 300
    traj = model.rollout(x0, dt, n, method="euler")
    step = np.eye(2) + dt * a_mat
    exact = np.array([[np.linalg.matrix_power(step, i) @ s for i in range(n + 1)] for s in x0])
    np.testing.assert_allclose(traj, exact, rtol=1e-12, atol=1e-14)
    # and it is a different integrator: Euler's O(dt) error against the exponential
    assert np.max(np.abs(traj[:, -1] - np.array([expm(a_mat * dt * n) @ s for s in x0]))) > 1e-4
    with pytest.raises(ValueError, match="method"):
        model.rollout(x0, dt, n, method="heun")


def test_outputs_agree_and_are_in_physical_units(planted_fit):
    demos, model = planted_fit
    x = np.vstack(demos.positions)[::7]
    np.testing.assert_allclose(model.velocity(x), model.gmr_velocity(x) + model.control(x), rtol=1e-12, atol=1e-14)
    assert model.energy(x).shape == (x.shape[0],)
    assert model.velocity(x[0]).shape == (2,)
    with pytest.raises(ValueError, match="shape"):
        model.velocity(np.zeros((4, 3)))


def test_casadi_function_inside_a_user_optimal_control_problem(planted_fit):
    """The exported Function is usable on MX symbols in the user's own NLP."""
    _, model = planted_fit
    f = model.casadi_function()
    assert f.name() == "clfgmr_guidance"
    assert f.name_in() == ["x"] and f.name_out() == ["v", "v_gmr", "u", "V"]
    n, h = 20, 0.05
    opti = ca.Opti()
    xs = opti.variable(2, n + 1)
    ws = opti.variable(2, n)  # extra thrust on top of the learned guidance
    opti.subject_to(xs[:, 0] == ca.DM([-0.9, 0.5]))
    for k in range(n):
        opti.subject_to(xs[:, k + 1] == xs[:, k] + h * (f(xs[:, k])[0] + ws[:, k]))
    opti.subject_to(xs[:, n] == ca.DM([-0.5, 0.1]))  # reach a waypoint, not the target
    opti.minimize(ca.sumsqr(ws))
    opti.solver("ipopt", {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})
    sol = opti.solve()
    x_opt, w_opt = sol.value(xs), sol.value(ws)
    residual = x_opt[:, 1:] - x_opt[:, :-1] - h * (model.velocity(x_opt[:, :-1].T).T + w_opt)
    assert np.abs(residual).max() < 1e-7
    np.testing.assert_allclose(x_opt[:, n], [-0.5, 0.1], atol=1e-7)


def test_gmm_parameters_in_physical_units_reproduce_gmr(planted_fit):
    gmr = pytest.importorskip("gmr")
    demos, model = planted_fit
    p = model.gmm_parameters()
    x = np.vstack(demos.positions)[::5]
    ref = gmr.GMM(n_components=p.n_components, priors=p.priors, means=p.means, covariances=p.covariances).predict([0, 1], x)
    np.testing.assert_allclose(model.gmr_velocity(x), ref, atol=1e-10 * np.abs(ref).max())


def test_lasa_model_gmr_in_physical_units(lasa_fits):
    """Non-trivial scaling (LASA is in mm): the physical GMM equals the gmr package's GMR."""
    gmr = pytest.importorskip("gmr")
    demos, model = lasa_fits["Angle"]
    assert not np.allclose(model.scaling.position_scale, 1.0)
    p = model.gmm_parameters()
    x = np.vstack(demos.positions)
    ref = gmr.GMM(n_components=p.n_components, priors=p.priors, means=p.means, covariances=p.covariances).predict([0, 1], x)
    np.testing.assert_allclose(model.gmr_velocity(x), ref, rtol=0, atol=1e-10 * np.abs(ref).max())


# --- persistence --------------------------------------------------------------------------------
def test_save_load_identical_predictions(planted_fit, tmp_path):
    demos, model = planted_fit
    path = tmp_path / "model.json"
    save_model(model, path)
    back = load_model(path)
    x = np.vstack([np.vstack(demos.positions), np.random.default_rng(3).normal(size=(200, 2)) * 3])
    for method in ("velocity", "gmr_velocity", "control", "energy"):
        np.testing.assert_array_equal(getattr(back, method)(x), getattr(model, method)(x))
    assert model_hash(back) == model_hash(model)
    assert back.fit_result.objective == model.fit_result.objective


def test_save_refuses_to_overwrite(planted_fit, tmp_path):
    _, model = planted_fit
    path = tmp_path / "model.json"
    path.write_text("precious")
    with pytest.raises(FileExistsError, match="force"):
        save_model(model, path)
    assert path.read_text() == "precious"
    save_model(model, path, force=True)
    assert load_model(path).n_gaussians == model.n_gaussians


_rehash = rehash


def test_tampered_and_corrupt_files_are_rejected(planted_fit, tmp_path):
    _, model = planted_fit
    path = tmp_path / "model.json"
    save_model(model, path)
    doc = json.loads(path.read_text())

    tampered = json.loads(json.dumps(doc))
    tampered["model"]["rho0"] = 0.5
    (tmp_path / "t.json").write_text(json.dumps(tampered))
    with pytest.raises(ModelFileError, match="hash mismatch"):
        load_model(tmp_path / "t.json")

    (tmp_path / "trunc.json").write_text(path.read_text()[:-200])
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_model(tmp_path / "trunc.json")

    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "missing.json")

    future = json.loads(json.dumps(doc))
    future["schema_version"] = 99
    (tmp_path / "f.json").write_text(json.dumps(future))
    with pytest.raises(ModelFileError, match="schema_version"):
        load_model(tmp_path / "f.json")

    # consistent hash but invalid content: validation, not only the hash, protects the model
    not_spd = json.loads(json.dumps(doc))
    not_spd["model"]["clf"]["p0"] = [[1.0, 0.0], [0.0, -1.0]]
    (tmp_path / "spd.json").write_text(json.dumps(_rehash(not_spd)))
    with pytest.raises(ModelFileError, match="positive definite"):
        load_model(tmp_path / "spd.json")

    wrong_shape = json.loads(json.dumps(doc))
    wrong_shape["model"]["gmm"]["means"] = wrong_shape["model"]["gmm"]["means"][:-1]
    (tmp_path / "shape.json").write_text(json.dumps(_rehash(wrong_shape)))
    with pytest.raises(ModelFileError, match="shape"):
        load_model(tmp_path / "shape.json")

    text = path.read_text().replace('"format": "clfgmr-model"', '"format": "other"')
    (tmp_path / "o.json").write_text(text)
    with pytest.raises(ModelFileError, match="not a clfgmr model"):
        load_model(tmp_path / "o.json")


def test_model_file_has_no_nan_and_is_plain_json(planted_fit, tmp_path):
    _, model = planted_fit
    path = tmp_path / "m.json"
    save_model(model, path)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    doc = json.loads(text)
    assert doc["schema_version"] == 1 and len(doc["sha256"]) == 64


def test_save_refuses_non_finite_content_and_writes_nothing(planted_fit, tmp_path):
    from dataclasses import replace

    _, model = planted_fit
    bad = replace(model, metadata={"note": float("nan")})
    path = tmp_path / "bad.json"
    with pytest.raises(ValueError, match="metadata.note"):
        save_model(bad, path)
    assert not path.exists() and not list(tmp_path.iterdir())


# --- the state description ----------------------------------------------------------------------
def test_state_description_survives_a_model_file_in_the_established_layout(tmp_path):
    from dataclasses import replace

    from clfgmr import Frame, StateSpace, Target

    target = Target(291127.2, 3974421.1, lat=35.8918, lon=-5.3142, heading_deg=263.05)
    state = StateSpace.of_kind("xyh", Frame("EPSG:25830", target, "grid heading, radians"))
    model = replace(toy.random_model(3, 3, 1, seed=2), state=state, metadata={"note": "x"})
    path = tmp_path / "m.json"
    save_model(model, path)
    meta = json.loads(path.read_text())["model"]["metadata"]
    assert meta["state"] == "xyh" and meta["state_names"] == ["east", "north", "heading"]
    assert meta["state_units"] == ["m", "m", "rad"] and meta["note"] == "x"
    assert list(meta["frame"]["target"]) == ["lat", "lon", "east", "north", "heading_deg"]  # the C header prints them in order
    back = load_model(path)
    assert back.state == state and back.metadata == {"note": "x"}
    assert back.state.plane == (0, 1) and back.state.heading == 2 and back.state.radial is None


def test_generic_state_writes_nothing_and_reads_back_generic(tmp_path):
    from clfgmr import StateSpace

    model = toy.planted_model()
    path = tmp_path / "m.json"
    save_model(model, path)
    assert json.loads(path.read_text())["model"]["metadata"] == {}
    back = load_model(path)
    assert back.state == StateSpace.generic(2) and back.state.plane == (0, 1) and not back.state.described


def test_state_keys_in_metadata_are_refused_and_layouts_checked():
    from dataclasses import replace

    from clfgmr import StateSpace

    with pytest.raises(ValueError, match="reserved for the state description"):
        replace(toy.planted_model(), metadata={"state": "xy"})
    with pytest.raises(ValueError, match="3 dimensions, the model 2"):
        replace(toy.planted_model(), state=StateSpace.of_kind("xyh"))
    with pytest.raises(ValueError, match="state must be one of"):
        StateSpace.of_kind("xyz")
    with pytest.raises(ValueError, match="do not match the 2 dimensions"):
        StateSpace(2, names=("a", "b", "c"))
    polar = StateSpace.of_kind("polar")
    assert polar.plane is None and polar.radial == 0 and polar.heading == 1


def test_identical_refits_share_the_model_hash(tmp_path):
    """model_hash leaves out the wall times: two fits of the same data and seed are one model."""
    import warnings

    demos = toy.planted_demos()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b = (fit(demos, quick_options(n_gaussians=3, max_iter=20)) for _ in range(2))
    assert a.fit_result.wall_time != b.fit_result.wall_time
    assert model_hash(a) == model_hash(b)
    assert model_hash(a) != model_hash(dataclasses.replace(a, rho0=0.2))
    save_model(a, tmp_path / "a.json")
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["model_sha256"] == model_hash(a) == model_hash(load_model(tmp_path / "a.json"))
    import hashlib  # the file's sha256, recomputed independently: sha256 of the sorted, compact JSON

    compact = json.dumps(doc["model"], sort_keys=True, separators=(",", ":")).encode()
    assert doc["sha256"] == hashlib.sha256(compact).hexdigest() != doc["model_sha256"]


def test_signed_files_verify_and_tampering_with_recomputed_hashes_is_caught(planted_fit, tmp_path):
    from clfgmr.modelfile import sign_model_file

    model = planted_fit[1]
    key, other = b"k" * 32, b"o" * 32
    save_model(model, tmp_path / "s.json", key=key)
    assert model_hash(load_model(tmp_path / "s.json", key=key, require_signature=True)) == model_hash(model)
    load_model(tmp_path / "s.json")  # without a key the hashes are checked, the signature is not
    with pytest.raises(ModelFileError, match="signature does not match"):
        load_model(tmp_path / "s.json", key=other)
    # whoever edits the content can recompute both hashes, not the signature
    doc = json.loads((tmp_path / "s.json").read_text())
    doc["model"]["rho0"] = 0.2
    (tmp_path / "t.json").write_text(json.dumps(rehash(doc)))
    assert load_model(tmp_path / "t.json").rho0 == 0.2
    with pytest.raises(ModelFileError, match="signature does not match"):
        load_model(tmp_path / "t.json", key=key)
    # unsigned: loads, unless a signature is required
    save_model(model, tmp_path / "u.json")
    load_model(tmp_path / "u.json", key=key)
    with pytest.raises(ModelFileError, match="not signed"):
        load_model(tmp_path / "u.json", key=key, require_signature=True)
    with pytest.raises(ValueError, match="with a key"):
        load_model(tmp_path / "u.json", require_signature=True)
    # signing an existing file keeps its content; a wrong model hash is refused
    sign_model_file(tmp_path / "u.json", tmp_path / "v.json", other)
    assert json.loads((tmp_path / "v.json").read_text())["model"] == json.loads((tmp_path / "u.json").read_text())["model"]
    load_model(tmp_path / "v.json", key=other, require_signature=True)
    doc = json.loads((tmp_path / "u.json").read_text())
    doc["model_sha256"] = "0" * 64
    (tmp_path / "w.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="model hash mismatch"):
        load_model(tmp_path / "w.json")
    # a file of an older clfgmr (no model_sha256, no signature) still loads
    del doc["model_sha256"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    assert model_hash(load_model(tmp_path / "old.json")) == model_hash(model)


def test_cli_signs_and_requires_signatures(planted_fit, tmp_path, monkeypatch):
    import io

    from clfgmr.cli import main

    def run(*argv):
        err = io.StringIO()
        return main(list(argv), stdout=io.StringIO(), stderr=err), err.getvalue()

    save_model(planted_fit[1], tmp_path / "m.json")
    (tmp_path / "key").write_bytes(b"0123456789abcdef0123456789abcdef\n")
    assert run("sign", str(tmp_path / "m.json"), "-o", str(tmp_path / "s.json"), "--key-file", str(tmp_path / "key"))[0] == 0
    code, err = run("export-c", str(tmp_path / "m.json"), "-o", str(tmp_path / "c"), "--require-signature",
                    "--key-file", str(tmp_path / "key"))
    assert code == 2 and "not signed" in err and not (tmp_path / "c").exists()
    monkeypatch.setenv("CLFGMR_KEY_FILE", str(tmp_path / "key"))
    assert run("export-c", str(tmp_path / "s.json"), "-o", str(tmp_path / "c"), "--require-signature", "--quiet")[0] == 0


def test_repr_is_one_short_line(planted_fit):
    demos, model = planted_fit
    for obj, words in ((model, ("GuidanceModel(d=2, K=3, L=1", "fit J=")), (demos, ("Demonstrations(3 demos, d=2",))):
        text = repr(obj)
        assert "\n" not in text and len(text) < 300 and "array" not in text, text
        assert all(w in text for w in words), text


def _thin_at_target(seed=2, thin=1e-10):
    """A regression GMM whose offsets make v_gmr(0) = 0 exactly in regression form, with a thin
    Gaussian (covariance eigenvalue ``thin``) dominating the gating at the target."""
    import casadi as ca

    from clfgmr.gmr import RegressionGMM, responsibilities

    rng = np.random.default_rng(seed)
    d, k = 2, 4
    mu = np.array([[0.0, 0.0], [1.0, 0.5], [-0.5, 1.0], [2.0, 2.0]])
    w = []
    for i in range(k):
        th = rng.uniform(0, np.pi)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        sig = rot @ np.diag([thin, 1.0] if i == 0 else [0.3, 0.5]) @ rot.T
        w.append(np.tril(np.linalg.inv(np.linalg.cholesky(sig))))
    priors = np.array([1e-3, 0.4, 0.3, 0.3]) / 1.001
    gains, offsets = rng.normal(size=(k, d, d)) * 3, rng.normal(size=(k, d)) * 3
    gamma = np.array(responsibilities(ca.DM.zeros(2, 1), ca.DM(priors), [ca.DM(m) for m in mu],
                                      [ca.DM(x) for x in w])).reshape(-1, 1)
    offsets = offsets - gamma @ (gamma.T @ offsets) / np.sum(gamma**2)
    return RegressionGMM(priors, mu, np.array(w), gains, offsets, np.tile(np.eye(d) * 0.01, (k, 1, 1)))


def test_a_model_that_rests_at_the_target_rests_there_whatever_its_covariances(tmp_path):
    """The stored joint form's round trip to regression form loses the rest (v_gmr(0) = 0) when a
    thin Gaussian dominates at the target; ``rest_at_target`` re-imposes it on the numbers the
    model evaluates, survives the model file, and changes the field only by that rounding."""
    from clfgmr import GuidanceModel, Scaling

    reg = _thin_at_target()
    args = (reg.to_joint(), np.eye(2), np.zeros((0, 2, 2)), np.zeros((0, 2)), Scaling(np.ones(2), 1.0), 0.1)
    plain, rest = GuidanceModel(*args), GuidanceModel(*args, rest_at_target=True)
    assert np.abs(plain.gmr_velocity(np.zeros(2))).max() > 1e-11  # the check can fail: the round trip loses it
    assert np.abs(rest.velocity(np.zeros(2))).max() < 1e-15
    x = np.random.default_rng(0).uniform(-3, 3, (500, 2))
    np.testing.assert_allclose(rest.velocity(x), plain.velocity(x), atol=1e-8)
    save_model(rest, tmp_path / "m.json")
    back = load_model(tmp_path / "m.json")
    assert back.rest_at_target and "rests at the target" in repr(back)
    np.testing.assert_array_equal(back.velocity(x), rest.velocity(x))
    save_model(plain, tmp_path / "p.json")
    assert not load_model(tmp_path / "p.json").rest_at_target
    doc = json.loads((tmp_path / "m.json").read_text())
    doc["model"]["rest_at_target"] = "yes"
    (tmp_path / "bad.json").write_text(json.dumps(rehash(doc)))
    with pytest.raises(ModelFileError, match="'rest_at_target' must be true or false"):
        load_model(tmp_path / "bad.json")


def test_the_local_rest_survives_the_model_file_as_version_7_and_bad_files_are_refused(tmp_path):
    """A model with the local rest rests at the target exactly, is written as schema version 7
    (earlier readers would evaluate the GMR without it) and reads back to the same doubles; a
    file of an earlier version holding it, a radius that is not a positive number and a model
    that names both rests are refused."""
    from clfgmr import GuidanceModel

    base = toy.random_model(2, 4, 1, seed=3)
    assert np.abs(base.gmr_velocity(np.zeros(2))).max() > 1e-3  # the check can fail
    model = dataclasses.replace(base, rest_radius=0.25)
    assert np.all(model.velocity(np.zeros(2)) == 0.0) and np.all(model.gmr_velocity(np.zeros(2)) == 0.0)
    assert "rests at the target (local, radius 0.25)" in repr(model)
    for d, k, seed in ((2, 8, 0), (3, 12, 5), (2, 5, 0)):  # where v_gmr(0) by DM arithmetic is not the field's own to the bit
        other = dataclasses.replace(toy.random_model(d, k, 1, seed=seed), rest_radius=0.25)
        assert np.all(other.velocity(np.zeros(d)) == 0.0) and np.all(other.gmr_velocity(np.zeros(d)) == 0.0)
    x = np.random.default_rng(1).uniform(-3, 3, (300, 2)) * base.scaling.position_scale
    save_model(model, tmp_path / "m.json")
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["schema_version"] == 7 and doc["model"]["rest_radius"] == 0.25
    back = load_model(tmp_path / "m.json")
    assert back.rest_radius == 0.25 and model_hash(back) == model_hash(model)
    np.testing.assert_array_equal(back.velocity(x), model.velocity(x))
    save_model(base, tmp_path / "b.json")
    assert json.loads((tmp_path / "b.json").read_text())["schema_version"] < 7  # files without it are unchanged
    for change, message in ((lambda d: d.update(schema_version=6), "version 6 file cannot hold"),
                            (lambda d: d["model"].update(rest_radius=-1.0), "'rest_radius' must be a number > 0"),
                            (lambda d: d["model"].update(rest_radius="0.25"), "'rest_radius' must be a number > 0"),
                            (lambda d: d["model"].update(rest_at_target=True), "'rest_radius' and 'rest_at_target'")):
        bad = json.loads(json.dumps(doc))
        change(bad)
        (tmp_path / "bad.json").write_text(json.dumps(rehash(bad)))
        with pytest.raises(ModelFileError, match=message):
            load_model(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="not both"):
        GuidanceModel(base.gmm, base.p0, base.p_asym, base.mu_asym, base.scaling, base.rho0, rest_at_target=True,
                      rest_radius=0.25)


def test_velocity_at_one_state_is_the_batch_velocity_bit_for_bit():
    """velocity_one (one buffer, no DM) computes the same doubles as velocity, at the target,
    near it and far out, for a model whose field has every term off and for a fitted one;
    a wrong shape is refused and a caller may change what it returns."""
    rng = np.random.default_rng(3)
    for model in (toy.random_model(3, 12, 1, seed=2), toy.random_model(2, 5, 1, seed=4)):
        d = model.n_dims
        states = np.vstack([np.zeros(d), 1e-12 * np.ones(d), rng.uniform(-2, 2, (200, d)) * model.scaling.position_scale,
                            1e3 * model.scaling.position_scale])
        batch = model.velocity(states)
        one = np.array([model.velocity_one(s) for s in states])
        np.testing.assert_array_equal(one, batch)
        out = model.velocity_one(states[5])
        out[:] = 0.0  # a fresh array each call
        np.testing.assert_array_equal(model.velocity_one(states[5]), batch[5])
        with pytest.raises(ValueError, match=f"{d} entries"):
            model.velocity_one(np.zeros(d + 1))
