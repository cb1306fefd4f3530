"""The installed ``clfgmr`` console script, end to end, as a user runs it on the bundled example:
fit -> evaluate -> simulate -> plot (reading simulate's output) -> export-c -> check -> make -> run.

Each command reads what the previous one wrote with no extra flags (one frame, one column
mapping). The fit is cut short (``--max-iter``): this test is about the commands, not the fit.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clfgmr import load_model
from clfgmr.data import example_path

from helpers import strict_json


def _script() -> Path:
    exe = Path(sys.executable).parent / "clfgmr"
    if not exe.exists():
        found = shutil.which("clfgmr")
        if found is None:
            pytest.fail("the clfgmr console script is not installed next to this Python (pip install -e .)")
        exe = Path(found)
    return exe


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([str(_script()), *args], cwd=cwd, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, f"clfgmr {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}"
    return proc


def test_console_script_fit_evaluate_simulate_plot_export_make_run(tmp_path):
    log = tmp_path / "entry.csv"
    shutil.copy(example_path("entry"), log)
    # fit, with the default output name beside the log
    _run("fit", str(log), "--max-iter", "15", "--quiet", cwd=tmp_path)
    model_file = tmp_path / "entry.model.json"
    assert model_file.exists()
    model = load_model(model_file)
    assert model.metadata["columns"]["lat"] == "lat"
    # evaluate: JSON with units in the keys, no NaN, the time of the convergence check
    report = strict_json(_run("evaluate", str(model_file), str(log), "--starts", "40", "--json", cwd=tmp_path).stdout)
    assert {"sea_m2", "sea_km2", "vrms_mps", "dtw_m", "final_distance_m"} <= set(report["demos"][0])
    assert report["convergence"]["n_starts"] == 40 and report["convergence"]["wall_time_s"] >= 0
    # simulate from the demos' starts; the CSV names its columns (local metres and lat/lon)
    _run("simulate", str(model_file), "--from-demos", str(log), "--quiet", cwd=tmp_path)
    traj = tmp_path / "entry.model.trajectories.csv"
    header = traj.read_text().splitlines()[0].split(",")
    assert header[:4] == ["demo", "t", "east_m", "north_m"] and {"lat", "lon"} <= set(header)
    # the local columns and the lat/lon columns describe the same positions
    rows = np.array([[float(v) for v in line.split(",")[1:]] for line in traj.read_text().splitlines()[1:6]])
    start_local = rows[0, 1:3]
    lat, lon = rows[0, header.index("lat") - 1], rows[0, header.index("lon") - 1]
    from clfgmr.vessel import start_state
    np.testing.assert_allclose(start_state(model, [lat, lon], frame="geodetic"), start_local, atol=2e-3)
    np.testing.assert_allclose(start_state(model, list(start_local), frame="local"), start_local)
    # plot reads simulate's output as a log, with the default figure name
    _run("plot", str(model_file), "--demos", str(traj), "--kind", "sea", "--quiet", cwd=tmp_path)
    assert (tmp_path / "entry.model.sea.png").stat().st_size > 10_000
    # evaluate reads it too: the reproductions of the reproductions are the reproductions
    again = strict_json(_run("evaluate", str(model_file), str(traj), "--starts", "0", "--json", cwd=tmp_path).stdout)
    assert again["convergence"] is None
    assert all(d["sea_m2"] < 0.05 * max(r["sea_m2"], 1.0) + 50.0 for d, r in zip(again["demos"], report["demos"]))
    # export C, build it with make, and run the example program on the target and a start
    _run("export-c", str(model_file), "--quiet", cwd=tmp_path)
    c_dir = tmp_path / "entry.model_c"
    manifest = json.loads((c_dir / "manifest.json").read_text())
    assert manifest
    make = shutil.which("make")
    if make is None:
        pytest.skip("no make on this machine")
    build = subprocess.run([make, "-C", str(c_dir)], capture_output=True, text=True, check=False)
    assert build.returncode == 0, build.stderr
    # the certificate, with the compiled export compared to the model
    cert = strict_json(_run("check", str(model_file), "--c", str(c_dir), "--points", "2000", "--json", cwd=tmp_path).stdout)
    assert cert["passed"] and "c_export" in {c["name"] for c in cert["checks"]}
    exe = c_dir / "clfgmr_model_demo"
    states = np.array([[0.0, 0.0], start_local])
    proc = subprocess.run([str(exe)], input="\n".join(f"{float(a)!r} {float(b)!r}" for a, b in states) + "\n", capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    out = np.array([[float(t) for t in line.split()] for line in proc.stdout.strip().splitlines()])
    np.testing.assert_allclose(out[:, :2], model.velocity(states), rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(out[0, :2]) < 1e-9)  # rests at the berth (the vessel default)
