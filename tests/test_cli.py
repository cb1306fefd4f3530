"""The command line end to end: fit, simulate, evaluate, plot, export-c and demo."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import numpy as np
import pytest

from clfgmr import load_model, model_hash
from clfgmr.cli import main
from clfgmr.data import example_path

from helpers import strict_json


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    code = main([str(a) for a in argv], stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def small_model(small_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "m.json"
    code, stdout, err = run_cli("fit", small_log, "-o", out, "--json")
    assert code == 0, err
    return out, strict_json(stdout)


def test_fit_writes_a_model_and_a_summary(small_model):
    path, summary = small_model
    model = load_model(path)
    assert summary["model_sha256"] == model_hash(model)
    assert summary["frame"]["crs"] == "EPSG:25830"
    assert [d["label"] for d in summary["demos"]] == ["run1", "run2", "run3"]
    assert summary["J_final"] <= summary["J_warm_start"]
    assert all(d["end_correction_m"] < 10 for d in summary["demos"])
    assert all(d["rollout_final_distance_m"] < 5.0 for d in summary["demos"])
    assert model.state.frame.crs == "EPSG:25830"
    assert model.metadata["sources"][0]["sha256"]
    # the stall rule is clfgmr's, not an Ipopt status
    assert summary["fit_status"] == model.fit_result.status
    if summary["fit_status"] == "Stalled":
        assert summary["stopped_by"] == "stall rule" and summary["ipopt_status"] is None
    elif summary["fit_status"].startswith("LM_"):  # the Levenberg-Marquardt loop's own end (solver="lm")
        assert summary["stopped_by"] == "Levenberg-Marquardt" and summary["ipopt_status"] is None
    else:
        assert summary["stopped_by"] == "Ipopt" and summary["ipopt_status"] == summary["fit_status"]


def test_fit_text_summary(small_log, tmp_path):
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "m.json", "--gaussians", "4")
    assert code == 0, err
    for needle in ("run1", "end correction", "K = 4 Gaussians", "J (internal units)", "fit: ", "model written to"):
        assert needle in out


def test_fit_with_a_warped_energy_says_so_and_the_file_keeps_it(small_log, tmp_path):
    """``--warp 1``: the summary names the layers and their Lipschitz bounds (each < 1), the JSON
    has them, and the model file holds the warp (schema 8) whose V the loaded model evaluates."""
    out = tmp_path / "m.json"
    code, text, err = run_cli("fit", small_log, "-o", out, "--gaussians", "3", "--warp", "1", "--max-iter", "40")
    assert code == 0, err
    assert "V warped by 1 layers (Lipschitz bounds" in text
    model = load_model(out)
    assert model.warp is not None and model.warp.n_layers == 1
    assert json.loads(out.read_text())["schema_version"] == 8
    code, stdout, err = run_cli("fit", small_log, "-o", tmp_path / "m2.json", "--gaussians", "3", "--warp", "1",
                                "--max-iter", "40", "--json")
    assert code == 0, err
    summary = strict_json(stdout)
    assert summary["warp_layers"] == 1  # the JSON rounds its numbers
    assert summary["warp_lipschitz_bounds"] == pytest.approx(model.warp.lipschitz_bounds(), rel=1e-6)
    assert 0 < summary["warp_lipschitz_bounds"][0] < 0.9


def test_fit_with_the_pre_fit_by_the_loop_records_it(small_log, tmp_path):
    """``--prefit-solver lm`` reaches the fit: the file records the option (without the flag the
    record has none: Ipopt, the default); an unknown solver is a usage error and writes nothing."""
    code, _, err = run_cli("fit", small_log, "-o", tmp_path / "m.json", "--gaussians", "3", "--prefit-solver", "lm",
                           "--max-iter", "20")
    assert code == 0, err
    model = load_model(tmp_path / "m.json")
    assert model.metadata["fit_options"]["prefit_solver"] == "lm"
    code, _, err = run_cli("fit", small_log, "-o", tmp_path / "n.json", "--gaussians", "3", "--max-iter", "20")
    assert code == 0, err
    assert "prefit_solver" not in load_model(tmp_path / "n.json").metadata["fit_options"]
    code, _, err = run_cli("fit", small_log, "-o", tmp_path / "o.json", "--prefit-solver", "newton")
    assert code == 2 and "--prefit-solver" in err and not (tmp_path / "o.json").exists()


def test_fit_with_the_steps_slowdown_says_so_and_needs_a_period(small_log, tmp_path):
    """``--control-slowdown`` with ``--control-period``: the summary and the JSON say so and the
    file holds it (schema 9); without a period (the vessel states have none by default) it is a
    usage error naming both, and nothing is written."""
    out = tmp_path / "m.json"
    code, text, err = run_cli("fit", small_log, "-o", out, "--gaussians", "3", "--control-period", "auto",
                              "--control-slowdown", "--max-iter", "30", "--json")
    assert code == 0, err
    assert strict_json(text)["control_slowdown"] is True
    model = load_model(out)
    assert model.control_step is not None and model.control_step.slow
    assert json.loads(out.read_text())["schema_version"] == 9
    code, text, err = run_cli("fit", small_log, "-o", tmp_path / "m2.json", "--gaussians", "3", "--control-period",
                              "auto", "--control-slowdown", "--max-iter", "30")
    assert code == 0, err
    assert "(and slowed to it)" in text
    code, text, err = run_cli("fit", small_log, "-o", tmp_path / "m3.json", "--gaussians", "3", "--control-slowdown")
    assert code == 2 and "control_slowdown" in err and "control_period" in err
    assert not (tmp_path / "m3.json").exists()


def test_simulate_from_demos_with_current_and_engine_off(small_model, small_log, tmp_path):
    path, _ = small_model
    traj = tmp_path / "traj.csv"
    code, out, err = run_cli("simulate", path, "--from-demos", small_log, "--current", "0.1,-0.05",
                             "--engine-off", "60:80", "--compensate-current", "--dt", "1.0", "-o", traj, "--json")
    assert code == 0, err
    report = strict_json(out)
    assert [r["run"] for r in report["runs"]] == ["run1", "run2", "run3"]
    rows = list(csv.DictReader(traj.open()))
    assert set(rows[0]) == {"demo", "t", "east_m", "north_m", "guidance_on", "lat", "lon"}
    off = [r for r in rows if r["demo"] == "run1" and r["guidance_on"] == "0"]
    assert off and 60 <= float(off[0]["t"]) < 61 and float(off[-1]["t"]) < 90
    lat = np.array([float(r["lat"]) for r in rows])
    assert np.all(np.abs(lat - 35.89) < 0.02)
    for r in report["runs"]:
        assert r["final_distance_m"] < 5.0
    # from a lat/lon start, and refusing to overwrite
    code, out, err = run_cli("simulate", path, "--start", "35.897,-5.307", "--duration", "600", "-o", traj)
    assert code == 2 and "already exists" in err
    code, out, err = run_cli("simulate", path, "--start", "35.897,-5.307", "--duration", "900", "-o", tmp_path / "t2.csv")
    assert code == 0, err
    assert "ends" in out


def test_evaluate_json_and_text(small_model, small_log):
    path, _ = small_model
    code, out, err = run_cli("evaluate", path, small_log, "--json", "--starts", "100")
    assert code == 0, err
    rep = strict_json(out)
    assert len(rep["demos"]) == 3
    for d in rep["demos"]:
        assert d["sea_m2"] > 0 and d["sea_km2"] == pytest.approx(d["sea_m2"] / 1e6, rel=1e-5)
        assert d["vrms_mps"] > 0 and d["dtw_m"] > 0 and d["final_distance_m"] >= 0
        assert 0 <= d["correction_percent"] < 100
        assert 0 <= d["climbs_v_percent"] <= 100  # metrics.climb_fraction, tested against closed forms
    c = rep["convergence"]
    assert 0 <= c["fraction"] <= 1 and c["n_starts"] == 100 and c["tolerance_m"] > 0 and c["wall_time_s"] > 0
    code, out, err = run_cli("evaluate", path, small_log, "--starts", "50")
    assert code == 0 and "SEA" in out and "random starts" in out and "corr. [%]" in out and "climbs V [%]" in out


def test_plot_and_export_c(small_model, small_log, tmp_path):
    path, _ = small_model
    fig = tmp_path / "fig.png"
    code, out, err = run_cli("plot", path, "--demos", small_log, "-o", fig)
    assert code == 0, err
    assert fig.read_bytes()[:4] == b"\x89PNG" and fig.stat().st_size > 20_000
    code, out, err = run_cli("plot", path, "--kind", "heading", "--demos", small_log, "-o", tmp_path / "h.png")
    assert code == 2 and "heading" in err
    code, out, err = run_cli("export-c", path, "-o", tmp_path / "c", "--name", "harbour")
    assert code == 0, err
    manifest = strict_json((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["model_sha256"] == model_hash(load_model(path))
    header = (tmp_path / "c" / "harbour.h").read_text()
    assert "EPSG:25830" in header and "#define harbour_NX 2" in header
    code, out, err = run_cli("export-c", path, "-o", tmp_path / "c", "--name", "harbour")
    assert code == 2 and "would overwrite" in err


def test_bad_model_file(tmp_path, small_log):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    for argv in (("evaluate", bad, small_log), ("export-c", bad, "-o", tmp_path / "x"), ("plot", bad, "-o", tmp_path / "p.png")):
        code, out, err = run_cli(*argv)
        assert code == 2 and "not valid JSON" in err and "Traceback" not in err


def test_python_dash_m_and_console_script_agree():
    proc = subprocess.run([sys.executable, "-m", "clfgmr", "--help"], capture_output=True, text=True, check=False)
    assert proc.returncode == 0
    for cmd in ("fit", "simulate", "evaluate", "plot", "export-c", "demo"):
        assert cmd in proc.stdout


def test_fit_help_states_the_vessel_defaults_not_the_librarys():
    """clfgmr fit fits with the vessel defaults (Sontag's rho0 0.1, no gain on the data, no control
    step), which differ from fit()'s since fit()'s changed: its help says the ones it uses."""
    import re

    from clfgmr.fit import FitOptions
    from clfgmr.vessel.defaults import fit_options_for

    code, out, _ = run_cli("fit", "--help")
    assert code == 0
    text = " ".join(out.split())
    assert fit_options_for("xy").rho0 != FitOptions().rho0  # not vacuous: the two differ
    assert re.search(r"--rho0 RHO0 Sontag's rho0 in \(0, 1\) \(default: ([0-9.]+)\)", text).group(1) == \
        f"{fit_options_for('xy').rho0:g}"
    assert "auto: rho0 / 10 (default: off" in text
    assert re.search(r"twice the log's sample period \(default: off\)", text)


@pytest.mark.parametrize("state", ["xy", "xyh"])
def test_full_size_log_rollouts_end_near_the_target(state, tmp_path):
    """The acceptance case: the bundled log (lat/lon + heading, 3 runs of ~3600-4000 points,
    GNSS noise, current): rollouts from every demo's start end within a few metres."""
    code, out, err = run_cli("fit", example_path("entry"), "-o", tmp_path / "m.json", "--state", state, "--json")
    assert code == 0, err
    summary = strict_json(out)
    assert all(d["points"] > 3000 for d in summary["demos"])
    assert all(d["rollout_final_distance_m"] < 3.0 for d in summary["demos"]), summary["demos"]


def test_demo_command(tmp_path):
    folder = tmp_path / "demo"
    code, out, err = run_cli("demo", "-o", folder)
    assert code == 0, err
    assert (folder / "model.json").exists() and (folder / "overview.png").stat().st_size > 50_000
    summary = strict_json((folder / "summary.json").read_text())
    assert summary["evaluation"]["convergence"]["n_starts"] == 300
    corr = [d["correction_percent"] for d in summary["evaluation"]["demos"]]
    assert all(0 < c < 100 for c in corr) and f"by {min(corr):.1f}-{max(corr):.1f} %" in out
    climb = [d["climbs_v_percent"] for d in summary["evaluation"]["demos"]]
    assert f"Lyapunov function V at {min(climb):.1f}-{max(climb):.1f} %" in out
    model = load_model(folder / "model.json")  # the terms named are the model's own
    for name, term in (("the speed envelope", model.envelope), ("the pull", model.pull), ("the current margin", model.margin)):
        assert (name in out) == (term is not None)
    assert "SIMULATED" in out
    code, out, err = run_cli("demo", "-o", folder)
    assert code == 2 and "--force" in err


def test_solver_failure_exits_3_and_writes_nothing(small_log, tmp_path, monkeypatch):
    import clfgmr.vessel
    from clfgmr import FitError

    def failing(*args, **kwargs):
        raise FitError("Ipopt failed: restoration phase failed", "Restoration_Failed")

    monkeypatch.setattr(clfgmr.vessel, "fit_log", failing)
    out = tmp_path / "m.json"
    code, stdout, err = run_cli("fit", small_log, "-o", out, "--quiet")
    assert code == 3 and "Restoration_Failed" in err and "Traceback" not in err
    assert not out.exists()


def test_missed_arrivals_name_the_demo_and_distance():
    from clfgmr.vessel import missed_arrivals

    assert missed_arrivals(("a", "b", "c"), [4.9, 5.1, float("nan")]) == [
        "demo 'b': the rollout from its start ends 5.1 m from the berth after twice its duration (more than 5 m)",
        "demo 'c': the rollout from its start ends nan m from the berth after twice its duration (more than 5 m)",
    ]


def test_a_missed_berth_warns_and_strict_fails_writing_nothing(small_log, tmp_path, monkeypatch):
    import clfgmr.cli.fit as cli_fit

    def far(labels, distances, tolerance=5.0):  # as if every rollout ended 80 m away
        return [f"demo {lab!r}: the rollout from its start ends 80.0 m from the berth" for lab in labels]

    monkeypatch.setattr(cli_fit, "missed_arrivals", far)
    out = tmp_path / "m.json"
    code, stdout, err = run_cli("fit", small_log, "-o", out, "--json")
    assert code == 0 and out.exists()
    assert any("80.0 m from the berth" in w for w in strict_json(stdout)["warnings"])
    assert "clfgmr: warning: demo 'run1': the rollout from its start ends 80.0 m" in err
    strict = tmp_path / "strict.json"
    code, stdout, err = run_cli("fit", small_log, "-o", strict, "--strict")
    assert code == 3 and not strict.exists() and "misses the berth" in err and "Traceback" not in err


def test_simulate_refuses_a_diverging_run_and_writes_nothing(small_model, tmp_path):
    out = tmp_path / "traj.csv"
    code, stdout, err = run_cli("simulate", small_model[0], "--start-local=-1000,-1000", "--current", "1e300,0",
                                "--duration", "50", "-o", out, "--json")
    assert code == 2 and not out.exists() and stdout == ""
    assert "run 'start_local' diverged at t = " in err and "Traceback" not in err


def test_the_fit_column_mapping_is_stored_and_reused(small_log, tmp_path):
    """A log with its own column names: named once (--columns FILE) at the fit, then every other
    command reads logs of that kind with no flag; an explicit flag still wins; errors name the flag."""
    lines = small_log.read_text().splitlines()
    renamed = tmp_path / "renamed.csv"
    renamed.write_text("\n".join([lines[0].replace("lat", "Latitude").replace("lon", "Longitude").replace("demo", "run")]
                                 + lines[1:]) + "\n")
    code, out, err = run_cli("fit", renamed, "-o", tmp_path / "m.json", "--max-iter", "10", "--quiet")
    assert code == 2 and "'lat'" in err and "--col-lat" in err
    mapping = tmp_path / "cols.json"
    mapping.write_text('{"lat": "Latitude", "lon": "Longitude", "demo": "run"}')
    code, out, err = run_cli("fit", renamed, "-o", tmp_path / "m.json", "--max-iter", "10", "--quiet", "--columns", mapping)
    assert code == 0, err
    assert load_model(tmp_path / "m.json").metadata["columns"]["lat"] == "Latitude"
    code, out, err = run_cli("evaluate", tmp_path / "m.json", renamed, "--starts", "0", "--json")
    assert code == 0, err
    assert [d["label"] for d in strict_json(out)["demos"]] == ["run1", "run2", "run3"]
    # simulate writes the log's own names, so its output reads back the same way
    code, out, err = run_cli("simulate", tmp_path / "m.json", "--from-demos", renamed, "-o", tmp_path / "t.csv", "--quiet")
    assert code == 0, err
    assert (tmp_path / "t.csv").read_text().splitlines()[0].split(",")[:2] == ["run", "t"]
    assert {"Latitude", "Longitude"} <= set((tmp_path / "t.csv").read_text().splitlines()[0].split(","))
    code, out, err = run_cli("plot", tmp_path / "m.json", "--demos", tmp_path / "t.csv", "-o", tmp_path / "f.png", "--quiet")
    assert code == 0, err
    # the original default names need the flag now (it overrides the model's mapping)
    code, out, err = run_cli("evaluate", tmp_path / "m.json", small_log, "--starts", "0")
    assert code == 2 and "'Latitude'" in err and "--col-lat" in err
    code, out, err = run_cli("evaluate", tmp_path / "m.json", small_log, "--starts", "0", "--col-lat", "lat",
                             "--col-lon", "lon", "--col-demo", "demo")
    assert code == 0, err
    # a bad mapping file is an error naming the file and the problem
    mapping.write_text('{"latitude": "Latitude"}')
    code, out, err = run_cli("evaluate", tmp_path / "m.json", renamed, "--columns", mapping)
    assert code == 2 and str(mapping) in err and "unknown role 'latitude'" in err
    mapping.write_text('{"lat": ')
    code, out, err = run_cli("evaluate", tmp_path / "m.json", renamed, "--columns", mapping)
    assert code == 2 and "line 1, column" in err


def test_simulate_starts_in_one_frame(small_model, tmp_path):
    path, _ = small_model
    model = load_model(path)
    code, out, err = run_cli("simulate", path, "--start-local", "300,200", "--duration", "20", "-o", tmp_path / "a.csv", "--json")
    assert code == 0, err
    rows = list(csv.DictReader((tmp_path / "a.csv").open()))
    assert float(rows[0]["east_m"]) == 300.0 and float(rows[0]["north_m"]) == 200.0
    # the lat/lon it wrote is the same start, given geodetically
    lat, lon = rows[0]["lat"], rows[0]["lon"]
    code, out, err = run_cli("simulate", path, "--start", f"{lat},{lon}", "--duration", "20", "-o", tmp_path / "b.csv", "--quiet")
    assert code == 0, err
    first = next(csv.DictReader((tmp_path / "b.csv").open()))
    assert abs(float(first["east_m"]) - 300.0) < 2e-3 and abs(float(first["north_m"]) - 200.0) < 2e-3
    code, out, err = run_cli("simulate", path, "--start-xy", "1,2", "--duration", "20", "-o", tmp_path / "c.csv")
    assert code == 2 and "--start-local" in err and not (tmp_path / "c.csv").exists()
    assert model.state.frame is not None


def test_json_is_rounded_and_progress_only_on_a_terminal():
    from clfgmr.cli._common import rounded
    from clfgmr.cli._progress import Reporter

    doc = rounded({"dt_s": 0.09999999999999432, "lat": 35.897797981234567, "target_lon": -5.306624631234, "n": 3,
                   "x": [float("inf"), 1 / 3], "sha": "abc", "target_latlon": [35.891800929, -5.3141652866],
                   "target_xy": [289234.56781234, 3974421.4128050343], "longest_s": 1 / 3})
    assert doc == {"dt_s": 0.1, "lat": 35.897797981, "target_lon": -5.306624631, "n": 3, "x": [None, 0.3333333333],
                   "sha": "abc", "target_latlon": [35.891800929, -5.314165287], "target_xy": [289234.5678, 3974421.413],
                   "longest_s": 0.3333333333}

    class Tty(io.StringIO):
        def isatty(self):
            return True

    for stream, enabled, shows in ((Tty(), True, True), (Tty(), False, False), (io.StringIO(), True, False)):
        with Reporter(stream, enabled).steps("random starts") as tick:
            tick(5, 10)
            tick(10, 10)
        assert ("random starts" in stream.getvalue()) == shows


def test_a_step_without_its_own_progress_shows_a_running_clock():
    import time

    from clfgmr.cli._progress import Reporter

    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    with Reporter(stream).task("reading the log"):
        time.sleep(1.2)
    shown = stream.getvalue()
    assert shown.count("reading the log") >= 2  # refreshed while the step ran, not only at its start
    quiet = Tty()
    with Reporter(quiet, enabled=False).task("reading the log"):
        pass
    assert quiet.getvalue() == ""


def test_an_xy_log_round_trips_through_simulate(small_log, tmp_path):
    """A model fitted on an x/y log (metres in any local frame): simulate writes the pose in the
    log's own x/y columns beside the metres from the target, and evaluate reads it back."""
    rows = list(csv.DictReader(small_log.open()))
    lat = np.array([float(r["lat"]) for r in rows])
    lon = np.array([float(r["lon"]) for r in rows])
    # a plain local frame: metres east/north of a point near the harbour (equirectangular is enough here)
    x = (lon + 5.31) * 111_320.0 * np.cos(np.radians(35.89)) + 5000.0
    y = (lat - 35.89) * 111_320.0 + 7000.0
    xy = tmp_path / "xy.csv"
    xy.write_text("demo,t,x,y\n" + "".join(f"{r['demo']},{r['t']},{a:.3f},{b:.3f}\n" for r, a, b in zip(rows, x, y)))
    code, out, err = run_cli("fit", xy, "-o", tmp_path / "m.json", "--max-iter", "15", "--quiet")
    assert code == 0, err
    code, out, err = run_cli("simulate", tmp_path / "m.json", "--from-demos", xy, "--quiet")
    assert code == 0, err
    traj = tmp_path / "m.trajectories.csv"
    first = next(csv.DictReader(traj.open()))
    assert set(first) == {"demo", "t", "east_m", "north_m", "guidance_on", "x", "y"}
    target = load_model(tmp_path / "m.json").state.frame.target
    assert abs(float(first["x"]) - target.east - float(first["east_m"])) < 1e-3
    code, out, err = run_cli("evaluate", tmp_path / "m.json", traj, "--starts", "0", "--json")
    assert code == 0, err
    assert len(strict_json(out)["demos"]) == 3


def test_fit_knows_its_control_period(small_log, tmp_path):
    """--control-period auto stores twice the log's sample period in the model (and says so);
    a word that is not a period is a usage error naming the flag."""
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "m.json", "--max-iter", "10", "--control-period", "auto",
                             "--json")
    assert code == 0, err
    summary = strict_json(out)
    model = load_model(tmp_path / "m.json")
    assert model.control_step is not None and model.control_step.gain == 4.0
    assert model.control_step.period == pytest.approx(2 * summary["dt_s"], rel=1e-9)
    assert summary["control_period_s"] == pytest.approx(model.control_step.period, rel=1e-9)
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "n.json", "--control-period", "often")
    assert code == 2 and "--control-period: 'often' is not a period in s, 'auto' or 'off'" in err


def test_fit_takes_the_gain_on_the_data_as_a_fraction_of_rho0(small_log, tmp_path):
    """--rho0-data auto is a tenth of the rho0 in force (--rho0 0.3: 0.03) and reaches the model; a
    word that is not a gain is a usage error naming the flag."""
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "m.json", "--max-iter", "10", "--rho0", "0.3",
                             "--rho0-data", "auto", "--json")
    assert code == 0, err
    model = load_model(tmp_path / "m.json")
    assert model.rho0 == 0.3 and model.rho0_data == pytest.approx(0.03, rel=1e-15)
    assert strict_json(out)["rho0_data"] == pytest.approx(0.03, rel=1e-15)
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "n.json", "--rho0-data", "weak")
    assert code == 2 and "--rho0-data: 'weak' is not a gain in (0, 1), 'auto' or 'off'" in err


def test_no_go_zones_in_evaluate_simulate_and_plot(small_model, small_log, tmp_path):
    """The bundled harbour's land: evaluate counts the random starts that run into it, simulate
    reports where a run enters it, plot draws it; bad flags and bad files are clear errors."""
    path, _ = small_model
    harbour = example_path("harbour")
    code, out, err = run_cli("evaluate", path, small_log, "--json", "--starts", "60", "--no-go", harbour)
    assert code == 0, err
    z = strict_json(out)["no_go"]
    assert z["clearance_m"] == 6.75 and z["sha256"] and [d["enters"] for d in z["demo_starts"]] == [False] * 3
    rs = z["random_starts"]
    assert rs["n_starts"] == 60 and 0 < rs["fraction_entering"] < 1
    assert rs["fraction_entering"] + rs["fraction_arriving"] <= 1
    assert all(abs(e["lat"] - 35.89) < 0.02 and abs(e["lon"] + 5.31) < 0.02 for e in rs["first_entries"])
    code, out, err = run_cli("evaluate", path, small_log, "--starts", "20", "--no-go", harbour, "--beam", "5")
    assert code == 0, err
    assert "no-go zones" in out and "clearance 7.5 m" in out and "% of 20 enter them" in out
    # a run started on the water south-east of the entrance heads west into the land
    code, out, err = run_cli("simulate", path, "--start-local", "900,-100", "--duration", "600", "--no-go", harbour,
                             "-o", tmp_path / "t.csv", "--json")
    assert code == 0, err
    (run,) = strict_json(out)["runs"]
    entry = run["enters_no_go"]
    assert entry is not None and 370 < entry["east_m"] < 400 and entry["t_s"] > 0
    code, out, err = run_cli("simulate", path, "--from-demos", small_log, "--no-go", harbour, "-o", tmp_path / "d.csv")
    assert code == 0, err
    assert out.count("keeps out of the no-go zones") == 3
    fig = tmp_path / "zones.png"
    code, out, err = run_cli("plot", path, "--demos", small_log, "--kind", "field", "--no-go", harbour, "-o", fig)
    assert code == 0, err
    assert fig.stat().st_size > 20_000
    code, out, err = run_cli("plot", path, "--clearance", "3", "-o", tmp_path / "x.png")
    assert code == 2 and "--no-go" in err
    code, out, err = run_cli("export-c", path, "-o", tmp_path / "c", "--no-go", harbour)
    assert code == 2 and "keeps out of no zones" in err and not (tmp_path / "c").exists()
    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "Point", "coordinates": [-5.3, 35.9]}')
    code, out, err = run_cli("evaluate", path, small_log, "--no-go", bad)
    assert code == 2 and "bad.geojson" in err and "not an area" in err


def test_plot_draws_the_zones(small_model):
    from matplotlib.patches import PathPatch

    from clfgmr.plot import field_figure
    from clfgmr.vessel import local_frame, read_no_go

    model = load_model(small_model[0])
    zones = read_no_go(example_path("harbour"), local_frame(model))
    ax = field_figure(model, zones=zones, n_grid=20).axes[0]
    patches = [p for p in ax.patches if isinstance(p, PathPatch)]
    labels = {p.get_label() for p in patches}
    assert {"no-go zones", "clearance 6.75 m"} <= labels
    land = next(p for p in patches if p.get_label() == "no-go zones")
    # the patch is the land: the berth's water is outside it, a point inland is inside
    assert not land.get_path().contains_point((0.0, 0.0)) and land.get_path().contains_point((0.0, -200.0))


def test_the_zones_keep_an_autoscaled_picture_quiet_and_its_view_on_the_data(small_model, small_log, tmp_path, caplog):
    """The SEA panel autoscales to the demos and keeps an equal aspect by its data limits: the zones
    drawn into it neither widen the view nor fix the limits, which made matplotlib override them
    at draw time and log "Ignoring fixed x limits" on every `clfgmr demo` (2026-12-25)."""
    import logging

    from clfgmr.plot import save_figure, sea_figure
    from clfgmr.vessel import PrepOptions, local_frame, prepare_log, read_log, read_no_go

    model = load_model(small_model[0])
    zones = read_no_go(example_path("harbour"), local_frame(model))
    demos = prepare_log(read_log([small_log]), PrepOptions(state="xy")).demos
    fig = sea_figure(model, demos, zones=zones)
    ax = fig.axes[0]
    with caplog.at_level(logging.INFO, logger="matplotlib"):
        save_figure(fig, tmp_path / "sea.png", dpi=40)
    assert not [r for r in caplog.records if r.name.startswith("matplotlib")], [r.getMessage() for r in caplog.records]
    assert ax.get_autoscalex_on() and ax.get_autoscaley_on() and ax.get_aspect() == 1.0
    x_all, _ = demos.stacked()
    (zx0, zy0, zx1, zy1) = zones.zones.bounds
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    span = max(x_all[:, 0].max() - x_all[:, 0].min(), x_all[:, 1].max() - x_all[:, 1].min())
    # the view covers the demos, and not the harbour's land far beyond them
    assert x0 <= x_all[:, 0].min() and x1 >= x_all[:, 0].max() and y0 <= x_all[:, 1].min() and y1 >= x_all[:, 1].max()
    assert max(x1 - x0, y1 - y0) < 1.5 * span < max(zx1 - zx0, zy1 - zy0)


def test_fit_with_no_go_zones_keeps_the_model_out_of_them(small_log, tmp_path):
    """fit --no-go stores the zones in the model: evaluate and simulate use them without the
    flag, a run that heads into the land slides along it to the entrance, the C export holds
    them; zones that a demonstration crosses are refused before the fit."""
    harbour = example_path("harbour")
    model_path = tmp_path / "z.json"
    code, out, err = run_cli("fit", small_log, "-o", model_path, "--no-go", harbour, "--json")
    assert code == 0, err
    summary = strict_json(out)
    assert summary["no_go"]["clearance"] == 6.75 and summary["no_go"]["segments"] > 4
    assert summary["certificate"]["passed"] and "no_go_barrier" in summary["certificate"]["values"]
    model = load_model(model_path)
    assert model.no_go is not None and model.no_go.sha256 == summary["no_go"]["sha256"]
    code, out, err = run_cli("simulate", model_path, "--start-local", "900,-100", "--duration", "1200", "--dt", "0.2",
                             "-o", tmp_path / "t.csv", "--json")
    assert code == 0, err
    (run,) = strict_json(out)["runs"]
    assert run["enters_no_go"] is None and run["final_distance_m"] < 5.0
    code, out, err = run_cli("evaluate", model_path, small_log, "--json", "--starts", "40")
    assert code == 0, err
    rs = strict_json(out)["no_go"]["random_starts"]
    assert rs["fraction_entering"] == 0.0 and rs["fraction_arriving"] == 1.0
    code, out, err = run_cli("export-c", model_path, "-o", tmp_path / "c", "--no-go", harbour)
    assert code == 0, err
    code, out, err = run_cli("export-c", model_path, "-o", tmp_path / "c2", "--no-go", harbour, "--clearance", "3")
    assert code == 2 and "not of" in err and "refit" in err
    assert strict_json((tmp_path / "c" / "manifest.json").read_text())["model_sha256"] == model_hash(model)
    # a zone across the demonstrations' path is refused, naming where they cross it
    lat, lon = 35.89298, -5.31089  # on run1's track, east of the entrance
    d = 0.0003
    ring = [[lon - d, lat - d], [lon + d, lat - d], [lon + d, lat + d], [lon - d, lat + d], [lon - d, lat - d]]
    bad = tmp_path / "across.geojson"
    bad.write_text('{"type": "Polygon", "coordinates": [' + str(ring) + "]}")
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "never.json", "--no-go", bad)
    assert code == 2 and "crosses a zone" in err and "across.geojson" in err
    assert not (tmp_path / "never.json").exists()
