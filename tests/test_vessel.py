"""Preprocessing of vessel logs against planted answers, and the bundled example's generator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import trapezoid

from clfgmr import InputFileError
from clfgmr.vessel import LogTrack, PrepOptions, VesselLog, prepare_log, read_log


def _xy_log(tracks):
    return VesselLog(tuple(tracks), (("planted.csv", "0" * 64),))


def _track(label, t, x, y, heading=None):
    n = len(t)
    return LogTrack(label, "planted.csv", np.arange(2, n + 2), np.asarray(t, float), x=np.asarray(x, float),
                    y=np.asarray(y, float), heading_deg=None if heading is None else np.asarray(heading, float))


def test_quadratic_tracks_give_exact_velocities_and_end_at_the_target():
    """Savitzky-Golay (cubic) reproduces polynomials of degree <= 3 exactly: for tracks that end
    at the given target the velocities are exact and no correction is needed."""
    t = np.arange(0, 60.0, 0.2)
    tracks = []
    for k, (a, b) in enumerate([(3.0, -1.0), (2.0, 1.5)]):
        s = t[-1] - t
        tracks.append(_track(f"d{k}", t, 100 + a * s + 0.01 * s**2, 50 + b * s, ))
    prep = prepare_log(_xy_log(tracks), PrepOptions(state="xy", target_xy=(100.0, 50.0), window_s=2.0))
    for (p, v), (a, b) in zip(zip(prep.demos.positions, prep.demos.velocities), [(3.0, -1.0), (2.0, 1.5)]):
        s = t[-1] - t
        np.testing.assert_allclose(p, np.column_stack([a * s + 0.01 * s**2, b * s]), atol=1e-9)
        np.testing.assert_allclose(v, np.column_stack([-a - 0.02 * s, np.full_like(s, -b)]), atol=1e-9)
    assert all(c < 1e-9 for c in prep.corrections_m.values())
    assert prep.target_xy == (100.0, 50.0) and prep.local_frame is None


def test_end_point_correction_is_smooth_reported_and_local():
    t = np.arange(0, 100.0, 0.5)
    x = 200.0 * (1 - t / t[-1])
    tracks = [_track("a", t, x, np.zeros_like(t)), _track("b", t, x, np.full_like(t, 6.0))]
    prep = prepare_log(_xy_log(tracks), PrepOptions(state="xy", target_xy=(0.0, 0.0), blend_s=20.0))
    assert prep.corrections_m["a"] == pytest.approx(0.0, abs=1e-9)
    assert prep.corrections_m["b"] == pytest.approx(6.0, rel=1e-9)
    pb = prep.demos.positions[1]
    np.testing.assert_allclose(pb[-1], [0.0, 0.0], atol=1e-12)
    early = prep.demos.times[1] < 80.0 - 1e-9
    np.testing.assert_allclose(pb[early, 1], 6.0)  # untouched before the final 20 s
    # the velocity carries the blend's derivative: it integrates to the correction
    vb = prep.demos.velocities[1][:, 1]
    assert trapezoid(vb, prep.demos.times[1]) == pytest.approx(-6.0, rel=1e-3)


def test_large_correction_warns_and_mean_end_target():
    t = np.arange(0, 50.0, 0.5)
    s = 1 - t / t[-1]
    tracks = [_track("a", t, 100 * s, 40 * s), _track("b", t, 100 * s + 30, 40 * s)]
    prep = prepare_log(_xy_log(tracks), PrepOptions(state="xy"))
    assert prep.target_xy[0] == pytest.approx(15.0, abs=1e-6)
    assert prep.corrections_m["a"] == pytest.approx(15.0, rel=1e-6)
    assert any("corrected by 15.0 m" in w for w in prep.warnings)


def test_heading_is_unwrapped_relative_and_continuous():
    t = np.arange(0, 80.0, 0.5)
    s = 1 - t / t[-1]
    heading = (350.0 + 40.0 * t / t[-1]) % 360.0  # crosses north: 350 -> 30 degrees
    tr = _track("a", t, 50 * s, 20 * s, heading)
    prep = prepare_log(_xy_log([tr]), PrepOptions(state="xyh", target_xy=(0.0, 0.0, 30.0), window_s=2.0))
    h = prep.demos.positions[0][:, 2]
    assert np.max(np.abs(np.diff(h))) < 0.01  # no 2 pi jump
    assert h[0] == pytest.approx(math.radians(-40.0), abs=1e-6) and h[-1] == 0.0
    np.testing.assert_allclose(prep.demos.velocities[0][:, 2], math.radians(40.0) / t[-1], rtol=1e-6)
    polar = prepare_log(_xy_log([tr]), PrepOptions(state="polar", target_xy=(0.0, 0.0, 30.0), window_s=2.0))
    r = polar.demos.positions[0][:, 0]
    np.testing.assert_allclose(r, np.hypot(50 * s, 20 * s), atol=1e-9)


def test_state_needs_heading_and_target_kinds():
    t = np.arange(0, 50.0, 0.5)
    log = _xy_log([_track("a", t, 100 - 2 * t, t)])
    with pytest.raises(InputFileError, match="needs a heading"):
        prepare_log(log, PrepOptions(state="xyh"))
    with pytest.raises(InputFileError, match="lat/lon log"):
        prepare_log(log, PrepOptions(target_latlon=(35.0, -5.0)))
    with pytest.raises(ValueError, match="not both"):
        PrepOptions(target_latlon=(35.0, -5.0), target_xy=(1.0, 2.0))


def test_bundled_example_is_what_the_generator_writes(tmp_path):
    """The generator is deterministic: regenerating gives the committed files byte for byte."""
    from clfgmr.data import example_path
    from problems.port.generator import generate

    files = generate(tmp_path)
    for name in ("entry", "engine_off", "harbour", "metadata"):
        assert files[name].read_bytes() == example_path(name).read_bytes(), name
    log = read_log([example_path("entry")])
    assert [t.label for t in log.tracks] == ["run1", "run2", "run3"]
    assert all(t.n_samples > 3000 for t in log.tracks)
    assert "SIMULATED" in example_path("metadata").read_text()


def test_the_held_out_scene_is_deterministic_and_different(tmp_path):
    from problems.port.generator import BASIN, ENTRY, generate

    a = generate(tmp_path / "a", BASIN)
    b = generate(tmp_path / "b", BASIN)
    for name in ("entry", "engine_off", "harbour", "metadata"):
        assert a[name].read_bytes() == b[name].read_bytes(), name
    assert BASIN.current_speed >= 0.3 > ENTRY.current_speed and BASIN.heading_noise_deg > ENTRY.heading_noise_deg
    drift = read_log([a["engine_off"]])
    assert [t.label for t in drift.tracks] == ["drift1", "drift2"]
    entry = read_log([a["entry"]])
    assert len(entry.tracks) == 3 and all(t.n_samples > 1000 for t in entry.tracks)


def test_vessel_defaults_turn_the_guidance_terms_on_and_off_turns_each_off():
    from clfgmr import UsageError
    from clfgmr.vessel import GUIDANCE_DEFAULTS, OFF, fit_options_for

    on = fit_options_for("xyh")
    assert on.rest_at_target and on.decay_rate == "auto" and on.speed_envelope == 1.25
    assert on.disturbance_margin == 0.4 and on.corridor_offset == 30.0 and on.corridor_time == 10.0
    assert on.corridor_components == (0, 1) and on.speed_groups == ((0, 1), (2,)) and on.margin_components == (0, 1)
    assert {k: getattr(on, k) for k in GUIDANCE_DEFAULTS} == dict(GUIDANCE_DEFAULTS)
    off = fit_options_for("xy", rest_at_target=OFF, decay_rate=OFF, speed_envelope=OFF, disturbance_margin=OFF,
                          corridor_offset=OFF)
    assert (off.rest_at_target, off.decay_rate, off.speed_envelope, off.disturbance_margin, off.corridor_offset) == (
        False, None, None, None, None)
    assert fit_options_for("xy", rest_at_target=False, speed_envelope=2.0).speed_envelope == 2.0
    assert fit_options_for("polar").corridor_offset is None  # no east/north plane
    assert fit_options_for("polar").corridor_pull is None and fit_options_for("polar").p0_floor == 0.2
    assert (on.corridor_pull, on.p0_floor) == (10.0, 0.2)
    assert fit_options_for("xy", corridor_pull=OFF).corridor_pull is None
    assert fit_options_for("xy", p0_floor=OFF).p0_floor == 0.0
    with pytest.raises(UsageError, match="speed_envelope"):
        fit_options_for("xy", speed_envelope="fast")


def test_cli_guidance_flags_take_off_and_refuse_junk():
    import argparse

    from clfgmr import UsageError
    from clfgmr.cli import build_parser
    from clfgmr.cli.fit import fit_options_of

    parser = build_parser()

    def options(*flags: str, state: str = "xy"):
        """The FitOptions of ``clfgmr fit log.csv -o m.json FLAGS`` for a state."""
        return fit_options_of(parser.parse_args(["fit", "log.csv", "-o", "m.json", *flags]), state)

    args = parser.parse_args(["fit", "log.csv", "-o", "m.json", "--envelope", "off", "--decay", "0.01", "--margin",
                              "off", "--corridor", "12", "--corridor-time", "5", "--no-rest"])
    opts = fit_options_of(args, "xy")
    assert (opts.speed_envelope, opts.decay_rate, opts.disturbance_margin, opts.corridor_offset, opts.corridor_time,
            opts.rest_at_target) == (None, 0.01, None, 12.0, 5.0, False)
    bad = parser.parse_args(["fit", "log.csv", "-o", "m.json", "--envelope", "fast"])
    with pytest.raises(UsageError, match="--envelope: 'fast' is not a factor or 'off'"):
        fit_options_of(bad, "xy")
    assert isinstance(args, argparse.Namespace)
    gain = options("--rho0", "0.3", "--rho0-data", "0.03")
    assert (gain.rho0, gain.rho0_data) == (0.3, 0.03) and fit_options_of(args, "xy").rho0_data is None
    ipopt = options("--solver", "ipopt", "--core", "off")
    assert (ipopt.solver, ipopt.core_spacing) == ("ipopt", None)
    assert (fit_options_of(args, "xy").solver, fit_options_of(args, "xyh").core_spacing) == ("lm", 0.005)
    assert (fit_options_of(args, "polar").solver, fit_options_of(args, "polar").core_spacing) == ("lm", 0.005)
    assert options("--core", "0.01").core_spacing == 0.01
    with pytest.raises(UsageError, match="--core: 'fine' is not a block length or 'off'"):
        options("--core", "fine")
    with pytest.raises(UsageError, match="core_spacing"):
        options("--core", "-1")
    assert (options("--warp", "2").warp_layers, options().warp_layers) == (2, 0)
    with pytest.raises(UsageError, match="warp_layers"):
        options("--warp", "-1")
    pulled = options("--pull", "20", "--p0-floor", "0")
    assert (pulled.corridor_pull, pulled.p0_floor, pulled.pull_saturation) == (20.0, 0.0, "tanh")
    cheap = options("--pull-saturation", "rational", state="xyh")
    assert cheap.pull_saturation == "rational"
    assert options("--pull", "off").corridor_pull is None
    with pytest.raises(UsageError, match="--pull: 'soon' is not a time in s or 'off'"):
        options("--pull", "soon")
    with pytest.raises(UsageError, match="p0_floor"):
        options("--p0-floor", "1")
    with pytest.raises(UsageError, match="rho0_data must be at most rho0"):
        options("--rho0-data", "0.5")
    # the proximal term: on for the planar states, off for polar (measured worse there), a weight or off
    assert [fit_options_of(args, s).proximal_weight for s in ("xy", "xyh", "polar")] == [0.01, 0.01, None]
    assert options("--proximal", "off", state="xyh").proximal_weight is None
    assert options("--proximal", "0.1", state="polar").proximal_weight == 0.1
    with pytest.raises(UsageError, match="--proximal: 'some' is not a weight or 'off'"):
        options("--proximal", "some")
    with pytest.raises(UsageError, match="proximal_weight"):
        options("--proximal", "0")
    # the local rest: off by default (the offsets' rest), a fraction, refused when not a positive number
    assert fit_options_of(args, "xy").rest_radius is None
    assert options("--rest-radius", "0.1", state="xyh").rest_radius == 0.1
    assert options("--rest-radius", "off").rest_radius is None
    with pytest.raises(UsageError, match="--rest-radius: 'wide' is not a fraction or 'off'"):
        options("--rest-radius", "wide")
    with pytest.raises(UsageError, match="rest_radius"):
        options("--rest-radius", "-0.1")
    with pytest.raises(UsageError, match="give it with rest_at_target=True"):
        options("--rest-radius", "0.1", "--no-rest")


def test_the_em_start_of_each_state_and_its_flags():
    """Every vessel state: EM from equal-duration pieces (no seed). Asking for EM runs
    means k-means restarts; asking for both is refused."""
    from clfgmr import UsageError
    from clfgmr.cli import build_parser
    from clfgmr.cli.fit import fit_options_of
    from clfgmr.vessel import OFF, fit_options_for

    assert fit_options_for("xy").gmm_seeding == "time"
    assert fit_options_for("xyh").gmm_seeding == "time" and fit_options_for("polar").gmm_seeding == "time"
    assert fit_options_for("xyh", gmm_init=10).gmm_seeding == "kmeans"
    assert fit_options_for("xy", gmm_init=10).gmm_seeding == "kmeans"
    with pytest.raises(UsageError, match="gmm_init=10 asks for EM runs"):
        fit_options_for("xy", gmm_init=10, gmm_seeding="time")
    parser = build_parser()
    args = parser.parse_args(["fit", "log.csv", "-o", "m.json", "--state", "xyh", "--gmm-seeding", "phase"])
    assert fit_options_of(args, "xyh").gmm_seeding == "phase"
    with pytest.raises(SystemExit):
        parser.parse_args(["fit", "log.csv", "-o", "m.json", "--gmm-seeding", "random"])
    turned = fit_options_of(parser.parse_args(["fit", "log.csv", "-o", "m.json", "--state", "xyh",
                                               "--corridor-heading", "20"]), "xyh")
    assert turned.corridor_heading == pytest.approx(math.radians(20)) and turned.heading_component == 2
    assert fit_options_for("xyh").corridor_heading == pytest.approx(math.radians(20))  # the xyh default
    assert fit_options_for("xyh", corridor_heading=OFF).corridor_heading is None
    # without the corrective samples there is nothing to turn: the default goes with them, an explicit ask is refused
    assert fit_options_for("xyh", corridor_offset=OFF).corridor_heading is None
    with pytest.raises(UsageError, match="corridor_heading needs corridor_offset"):
        fit_options_for("xyh", corridor_offset=OFF, corridor_heading=0.3)
    with pytest.raises(UsageError, match="not an angle in"):
        fit_options_of(parser.parse_args(["fit", "log.csv", "-o", "m.json", "--corridor-heading", "200"]), "xyh")
    with pytest.raises(UsageError, match="heading_component"):  # an xy state has no heading to turn
        fit_options_of(parser.parse_args(["fit", "log.csv", "-o", "m.json", "--corridor-heading", "20"]), "xy")


def test_the_default_xy_fit_does_not_depend_on_the_seed(small_log, tmp_path):
    from clfgmr import load_model

    from helpers import run_cli

    paths = []
    for seed in (0, 7):
        paths.append(tmp_path / f"m{seed}.json")
        code, _, err = run_cli("fit", small_log, "-o", paths[-1], "--seed", seed)
        assert code == 0, err
    a, b = (load_model(p) for p in paths)
    x = np.random.default_rng(0).uniform(-300, 300, (50, 2))
    np.testing.assert_array_equal(a.velocity(x), b.velocity(x))
    kmeans = []
    for seed in (0, 7):  # the check can fail: with k-means the seed changes the model
        code, _, err = run_cli("fit", small_log, "-o", tmp_path / f"k{seed}.json", "--seed", seed, "--gmm-seeding", "kmeans")
        assert code == 0, err
        kmeans.append(load_model(tmp_path / f"k{seed}.json").velocity(x))
    assert np.abs(kmeans[0] - kmeans[1]).max() > 1e-3


def test_a_polar_model_of_the_bundled_log_arrives_at_the_demos_pace():
    """Items 1 and 3 of the port benchmark for a polar state, with the vessel defaults: every
    rollout from a demo's start comes within 5 m of the berth within 1.3x that demo's duration,
    and its rate of approach there is at most 1.2x the demo's own (the polar defaults before the
    core set, the loop and the floor on P0 arrived at 1.58-1.74x)."""
    from clfgmr.data import example_path
    from clfgmr.metrics import distance_to_target
    from clfgmr.vessel import PrepOptions, fit_log, read_log

    model, prep = fit_log(read_log([example_path("entry")]), PrepOptions(state="polar"))
    demos, dt = prep.demos, prep.dt
    n = max(int(math.ceil(1.3 * (t[-1] - t[0]) / dt)) for t in demos.times)
    paths = model.rollout(np.array([q[0] for q in demos.positions]), dt, n)
    for q, v, t, path in zip(demos.positions, demos.velocities, demos.times, paths):
        within = np.nonzero(distance_to_target(model, path) <= 5.0)[0]
        assert within.size and within[0] * dt <= 1.3 * (t[-1] - t[0]), "no arrival within 1.3x the demo"
        i_demo = int(np.nonzero(distance_to_target(model, q) <= 5.0)[0][0])
        radial_model = abs(float(model.velocity(path[within[0]])[0]))
        assert radial_model <= 1.2 * abs(float(v[i_demo, 0])), (radial_model, float(v[i_demo, 0]))
