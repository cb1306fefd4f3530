"""Model selection: the grid, the rule on planted tables, leave-one-demo-out on a real cluster
(serial = LocalCluster, bit for bit), the cache, failing configurations, and `clfgmr sweep`
against a `dask scheduler` with two `dask worker` processes, one of them killed mid-sweep."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import clfgmr
from clfgmr import FitOptions
from clfgmr.cli.sweep import parse_floats, parse_ints
from clfgmr.errors import UsageError
from clfgmr.selection import TIE_TOLERANCE, choose, grid, n_parameters, select
from problems.toy import planted_demos, random_model

from helpers import run_cli, strict_json

distributed = pytest.importorskip("distributed")


def test_grid_is_the_cartesian_product_in_order():
    assert grid(n_gaussians=[3, 5], rho0=[0.1, 0.2]) == [
        {"n_gaussians": 3, "rho0": 0.1}, {"n_gaussians": 3, "rho0": 0.2},
        {"n_gaussians": 5, "rho0": 0.1}, {"n_gaussians": 5, "rho0": 0.2}]
    with pytest.raises(UsageError, match="not fit options: gaussians"):
        grid(gaussians=[3])
    with pytest.raises(UsageError, match="no values"):
        grid(n_asym=[])


def test_value_specs_of_the_command_line():
    assert parse_ints("3:6", "--gaussians", 1) == [3, 4, 5, 6]
    assert parse_ints("3:12:3", "--gaussians", 1) == [3, 6, 9, 12]
    assert parse_ints("5,3,5", "--gaussians", 1) == [5, 3]
    assert parse_floats("0.05,0.1", "--rho0") == [0.05, 0.1]
    for bad in ("6:3", "3:x", "3:9:0", ""):
        with pytest.raises(UsageError, match="--gaussians"):
            parse_ints(bad, "--gaussians", 1)
    with pytest.raises(UsageError, match="below 1"):
        parse_ints("0:3", "--gaussians", 1)


def test_n_parameters_counts_the_numbers_of_a_model():
    for d, k, l in ((2, 5, 1), (3, 12, 2), (2, 1, 0)):
        m = random_model(n_dims=d, n_gaussians=k, n_asym=l)
        sym = lambda a: a.shape[-1] * (a.shape[-1] + 1) // 2 * (a.size // (a.shape[-1] ** 2))  # noqa: E731
        count = (m.gmm.priors.size + m.gmm.means.size + sym(np.asarray(m.gmm.covariances)) + sym(np.asarray(m.p0))
                 + (sym(np.asarray(m.p_asym)) if l else 0) + np.asarray(m.mu_asym).size)
        assert n_parameters(d, k, l) == count


def _row(score, conv, n, error=None):
    return {"heldout_score_mean": score, "convergence": conv, "n_parameters": n, "error": error}


def test_the_rule_on_planted_tables():
    # the lowest score among those that converge from every start; a failing row never wins
    rows = [_row(10.0, 1.0, 50), _row(5.0, 0.99, 40), _row(8.0, 1.0, 90), _row(1.0, 1.0, 10, "boom")]
    assert choose(rows) == (2, "")
    # within the tie tolerance, the smaller model
    rows = [_row(10.0, 1.0, 90), _row(10.0 * (1 + TIE_TOLERANCE / 2), 1.0, 30), _row(10.0 * (1 + 2 * TIE_TOLERANCE), 1.0, 5)]
    assert choose(rows)[0] == 1
    # none converges everywhere: the best fraction first, and the note says so
    chosen, note = choose([_row(1.0, 0.5, 10), _row(9.0, 0.9, 10)])
    assert chosen == 1 and "No configuration converges from every random start" in note
    assert choose([_row(None, None, 10, "x")])[0] is None


@pytest.fixture(scope="module")
def tiny():
    return planted_demos(n_samples=60)


def _fitted_figures(selection):
    drop = ("fit_time_s_full",)
    return [{k: v for k, v in r.items() if k not in drop} for r in selection.rows]


@pytest.mark.filterwarnings("ignore::clfgmr.FitWarning")  # 40 iterations: short fits on purpose
def test_serial_and_local_cluster_give_the_same_table_and_model(tiny, tmp_path):
    configs = grid(n_gaussians=[1, 2], n_asym=[0, 1])
    base = FitOptions(max_iter=40, random_state=0)
    serial = select(tiny, configs, base, scheduler="serial", n_starts=50, cache_dir=tmp_path / "serial")
    local = select(tiny, configs, base, scheduler="local", n_workers=2, n_starts=50)
    assert _fitted_figures(serial) == _fitted_figures(local)
    assert serial.chosen == local.chosen
    assert clfgmr.model_hash(serial.model) == clfgmr.model_hash(local.model)
    # the held-out demo is scored by a model that never saw it: refit by hand and compare
    k = serial.configs.index({"n_gaussians": 2, "n_asym": 0})
    alone = clfgmr.fit(tiny.select([1, 2]), FitOptions(max_iter=40, random_state=0, n_gaussians=2, n_asym=0))
    sea = clfgmr.metrics.evaluate_demos(alone, tiny.select([0]))[0].sea
    assert serial.rows[k][f"heldout_score_{tiny.labels[0]}"] == pytest.approx(sea, rel=1e-12)
    # a rerun finds every fit in the cache and gives the same table
    again = select(tiny, configs, base, scheduler="serial", n_starts=50, cache_dir=tmp_path / "serial")
    assert again.from_cache == len(again.records) == len(configs) * (tiny.n_demos + 1)
    assert _fitted_figures(again) == _fitted_figures(serial)


def test_a_failing_configuration_is_a_row_not_the_end(tiny, tmp_path):
    # 500 Gaussians for 2 x 60 samples: the GMM warm start refuses; the other row is chosen
    sel = select(tiny, grid(n_gaussians=[2, 500]), FitOptions(max_iter=30), scheduler="serial", n_starts=20,
                 cache_dir=tmp_path)
    assert sel.rows[1]["error"] and "without" in sel.rows[1]["error"] and sel.rows[1]["heldout_score_mean"] is None
    assert sel.rows[0]["error"] is None and sel.chosen == 0
    assert len(list(tmp_path.glob("*.json"))) == tiny.n_demos + 1  # failures are not cached: a rerun retries them


def test_select_refuses_what_it_cannot_do(tiny):
    with pytest.raises(UsageError, match="at least 2"):
        select(tiny.select([0]), grid(n_gaussians=[2]), scheduler="serial")
    with pytest.raises(UsageError, match="configuration"):
        select(tiny, [{"n_gaussians": 0}], scheduler="serial")
    with pytest.raises(UsageError, match="not 'local', 'serial' or an address"):
        select(tiny, grid(n_gaussians=[2]), scheduler="nowhere")


def test_the_package_front_gives_the_estimator_and_select_lazily():
    code = ("import sys, clfgmr; assert 'sklearn.base' not in sys.modules and 'clfgmr.selection' not in sys.modules; "
            "from clfgmr import GuidanceEstimator, select; import clfgmr.estimator as e, clfgmr.selection as s; "
            "assert GuidanceEstimator is e.GuidanceEstimator and select is s.select")
    subprocess.run([sys.executable, "-c", code], check=True)


def _dask(*args):
    return [str(Path(sys.executable).parent / "dask"), *args]


def test_sweep_on_a_cluster_survives_a_killed_worker(small_log, tmp_path):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    info = tmp_path / "scheduler.json"
    procs = [subprocess.Popen(_dask("scheduler", "--scheduler-file", str(info), "--port", "0", "--no-dashboard"),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)]
    try:
        for _ in range(300):
            if info.is_file() and info.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(_dask("worker", "--scheduler-file", str(info), "--nthreads", "1",
                                                "--no-dashboard"), stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, env=env, start_new_session=True))
        out = tmp_path / "sweep"
        sweep = subprocess.Popen([sys.executable, "-m", "clfgmr", "sweep", str(small_log), "-o", str(out),
                                  "--gaussians", "2,3", "--asym", "0,1", "--max-iter", "30", "--starts", "50",
                                  "--pull", "off", "--scheduler", address, "--json"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        killed = False
        for _ in range(1200):  # kill the first worker (its nanny and process) once the first fit is in
            if sweep.poll() is not None:
                break
            if not killed and list((out / "cache").glob("*.json")):
                os.killpg(procs[1].pid, signal.SIGKILL)
                killed = True
            time.sleep(0.1)
        stdout, stderr = sweep.communicate(timeout=600)
        assert killed, "the sweep finished before a worker could be killed"
        assert sweep.returncode == 0, stderr
        result = strict_json(stdout)
        assert result["tasks"] == 4 * 4 and result["tasks_from_cache"] == 0
        assert all(r["error"] is None and r["heldout_score_mean"] > 0 for r in result["configurations"])
        chosen = result["chosen"]
        assert chosen in [{k: r[k] for k in ("n_gaussians", "n_asym", "rho0")} for r in result["configurations"]]
        model = clfgmr.load_model(out / "model.json")
        assert (model.n_gaussians, model.n_asym) == (chosen["n_gaussians"], chosen["n_asym"])
        assert model.metadata["selection"]["chosen"] == chosen and model.metadata["certificate"]["passed"]
        for name in ("sweep.csv", "sweep.md", "sweep.png"):
            assert (out / name).stat().st_size > 0
        assert len((out / "sweep.csv").read_text().splitlines()) == 5
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def test_fit_gaussians_auto_takes_the_sweeps_choice(small_log, tmp_path):
    # the selection is under test, not the corridor pull (whose compiled rollout step takes ~4 s per model)
    code, out, err = run_cli("fit", small_log, "-o", tmp_path / "m.json", "--gaussians", "auto", "--scheduler", "serial",
                             "--max-iter", "30", "--pull", "off", "--json")
    assert code == 0, err
    s = strict_json(out)
    auto = s["gaussians_auto"]
    assert auto["choices"] == [3, 5, 8, 12] and s["n_gaussians"] == auto["chosen"]
    scores = {int(k): v for k, v in auto["heldout_score_mean"].items()}
    best = min(v for k, v in scores.items() if auto["convergence"][str(k)] == 1.0)
    assert scores[auto["chosen"]] <= best * (1 + TIE_TOLERANCE)
    assert clfgmr.load_model(tmp_path / "m.json").metadata["selection"]["chosen"] == {"n_gaussians": auto["chosen"]}
    # a single fit has nothing to schedule
    code, _, err = run_cli("fit", small_log, "-o", tmp_path / "n.json", "--scheduler", "serial")
    assert code == 2 and "--scheduler is for --gaussians auto" in err


def test_sweep_refuses_to_overwrite_and_bad_specs(small_log, tmp_path):
    (tmp_path / "sweep.csv").write_text("keep me\n")
    code, _, err = run_cli("sweep", small_log, "-o", tmp_path, "--scheduler", "serial")
    assert code == 2 and "already exists" in err and (tmp_path / "sweep.csv").read_text() == "keep me\n"
    code, _, err = run_cli("sweep", small_log, "-o", tmp_path / "x", "--gaussians", "9:3")
    assert code == 2 and "--gaussians" in err
    code, _, err = run_cli("sweep", small_log, "-o", tmp_path / "x", "--rho0", "1.5")
    assert code == 2 and "--rho0" in err


def test_the_scheduler_comes_from_the_flag_then_the_environment(monkeypatch):
    import argparse

    from clfgmr.cli._common import scheduler_of

    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    assert scheduler_of(argparse.Namespace(scheduler=None)) == "local"
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://10.0.0.1:8786")
    assert scheduler_of(argparse.Namespace(scheduler=None)) == "tcp://10.0.0.1:8786"
    assert scheduler_of(argparse.Namespace(scheduler="serial")) == "serial"
    with pytest.raises(UsageError, match="--scheduler"):
        scheduler_of(argparse.Namespace(scheduler="10.0.0.1"))


def test_the_sweep_figure_draws_each_row_where_it_belongs():
    import matplotlib

    matplotlib.use("Agg")
    from clfgmr.plot import sweep_figure
    from clfgmr.selection import Selection

    def row(k, l, mean, conv):
        return {"n_gaussians": k, "n_asym": l, "rho0": 0.1, "heldout_score_mean": mean,
                "heldout_score_min": mean / 2, "heldout_score_max": mean * 2, "convergence": conv}

    rows = [row(3, 0, 30.0, 1.0), row(5, 0, 20.0, 0.9), row(3, 1, 40.0, 1.0), row(5, 1, 10.0, 1.0)]
    fig = sweep_figure(Selection([{}] * 4, rows, 3, None), unit="m²")
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    star = lines["chosen"]
    assert (list(star.get_xdata()), list(star.get_ydata())) == ([5], [10.0])
    hollow = [ln for ln in ax.get_lines() if ln.get_markerfacecolor() == "white" and len(ln.get_xdata())]
    points = sorted((float(x), float(y)) for ln in hollow for x, y in zip(ln.get_xdata(), ln.get_ydata()))
    assert points == [(5.0, 20.0)]  # the one configuration that leaves a random start out
    assert {t.get_text() for t in ax.get_legend().get_texts()} >= {"L = 0, rho0 = 0.1", "L = 1, rho0 = 0.1", "chosen"}
    assert "held-out SEA [m²]" in ax.get_ylabel() and list(ax.get_xticks()) == [3, 5]


def test_an_em_runs_axis_sweeps_k_means_restarts():
    """``sweep --gmm-init 1,10`` on an xy state (whose EM start is deterministic by default) sweeps
    k-means restarts instead of failing on gmm_init > 1; an explicit --gmm-seeding is kept (and a
    conflicting one is refused when the grid is built)."""
    from clfgmr.cli import build_parser
    from clfgmr.cli.sweep import base_options

    parser = build_parser()
    plain = parser.parse_args(["sweep", "log.csv", "--gmm-init", "1,10"])
    assert base_options(plain, "xy", {"gmm_init": [1, 10]}).gmm_seeding == "kmeans"
    assert base_options(plain, "xy", {"n_gaussians": [3]}).gmm_seeding == "time"
    given = parser.parse_args(["sweep", "log.csv", "--gmm-init", "1,10", "--gmm-seeding", "phase"])
    base = base_options(given, "xy", {"gmm_init": [1, 10]})
    assert base.gmm_seeding == "phase"
    with pytest.raises(ValueError, match="gmm_init=10 asks for EM runs"):
        dataclasses.replace(base, gmm_init=10)
