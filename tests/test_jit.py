"""Compiled CasADi Functions (clfgmr._jit) compute the virtual machine's doubles, once per source."""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np
import pytest

from clfgmr import _jit

needs_cc = pytest.mark.skipif(_jit.compiler() is None, reason="no C compiler: the virtual machine is used")


def _function(name: str = "clfgmr_test_jit", scale: float = 0.3) -> ca.Function:
    """Transcendentals, a branch-free max, sums whose order matters for rounding, a Jacobian."""
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 4)
    e = ca.exp(-scale * ca.sumsqr(x - p[:3])) * ca.tanh(p[3] * x[0]) + ca.sqrt(1 + x[1] ** 2) * ca.fmax(x[2], p[0])
    out = ca.vertcat(e, ca.log1p(ca.fabs(x[0] * p[1])) / (1 + p[2] ** 2), x[0] * x[1] + x[1] * x[2] + x[2] * x[0])
    return ca.Function(name, [x, p], [out, ca.jacobian(out, p)], ["x", "p"], ["f", "jac"])


@needs_cc
def test_the_compiled_function_returns_the_virtual_machines_doubles(monkeypatch):
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    fn = _function()
    fast = _jit.compiled(fn)
    assert fast is not fn and fast.name() == fn.name()
    assert [fast.name_in(i) for i in range(2)] == ["x", "p"] and fast.size_out(1) == fn.size_out(1)
    rng = np.random.default_rng(0)
    xs, ps = rng.normal(size=(3, 500)) * 3, rng.normal(size=(4, 500)) * 2
    vm, jit = fn.map(500), fast.map(500, "thread", 2)
    for a, b in zip(vm(xs, ps), jit(xs, ps)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bit for bit, not approximately


@needs_cc
def test_a_source_is_compiled_once_and_looked_up_after(monkeypatch):
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    fn = _function("clfgmr_test_jit_once", scale=0.7)
    assert _jit.lookup(fn) is None  # never compiled in this process
    fast = _jit.compiled(fn)
    assert _jit.compiled(_function("clfgmr_test_jit_once", scale=0.7)) is fast  # the same source: the same library
    assert _jit.lookup(fn) is fast
    other = _function("clfgmr_test_jit_once", scale=0.71)  # another constant is another source
    assert _jit.lookup(other) is None


def test_off_by_environment_returns_the_function_itself(monkeypatch):
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    fn = _function("clfgmr_test_jit_off")
    assert _jit.compiled(fn) is fn
    assert _jit.lookup(fn) is None
    assert not _jit.enabled()


def _fake_compiler(monkeypatch, tmp_path, name: str, script: str) -> None:
    """``$CC`` is a shell script ``script`` (compilation on, by the environment)."""
    cc = tmp_path / name
    cc.write_text("#!/bin/sh\n" + script)
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)


def test_a_library_the_loader_refuses_falls_back_to_the_virtual_machine(monkeypatch, tmp_path, caplog):
    """A "compiler" that exits 0 but writes no shared library: loading it fails, the fit must not."""
    _fake_compiler(monkeypatch, tmp_path, "liar-cc", 'while [ "$1" != "-o" ]; do shift; done\necho garbage > "$2"\nexit 0\n')
    fn = _function("clfgmr_test_jit_liar", scale=1.1)
    with caplog.at_level(logging.WARNING, logger="clfgmr.jit"):
        assert _jit.compiled(fn) is fn
    assert "loading" in caplog.text and "clfgmr_test_jit_liar" in caplog.text
    np.testing.assert_array_equal(np.asarray(fn(np.ones(3), np.ones(4))[0]), np.asarray(_function(scale=1.1)(np.ones(3), np.ones(4))[0]))


def test_a_failing_compiler_falls_back_to_the_virtual_machine(monkeypatch, tmp_path, caplog):
    _fake_compiler(monkeypatch, tmp_path, "broken-cc", "echo 'broken-cc: cannot compile' >&2\nexit 1\n")
    fn = _function("clfgmr_test_jit_broken", scale=0.9)
    with caplog.at_level(logging.WARNING, logger="clfgmr.jit"):
        assert _jit.compiled(fn) is fn
    assert "cannot compile" in caplog.text and "clfgmr_test_jit_broken" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="clfgmr.jit"):
        assert _jit.compiled(fn) is fn  # not retried, not logged again
    assert caplog.text == ""


@needs_cc
def test_the_fits_jacobian_is_compiled_for_large_stages_with_the_same_numbers(monkeypatch):
    """The residual Jacobian of a stage with many samples is compiled, and it equals the virtual
    machine's bit for bit (so a fit's path is the same with or without a compiler)."""
    from clfgmr.fit import _jacobian, _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings
    from problems import toy

    from helpers import random_theta

    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    rng = np.random.default_rng(4)
    lay = Layout(2, 3, 1, True)
    n = -(-_jacobian.JIT_MIN_EVALUATIONS // _jacobian.EXPECTED_ITERATIONS["joint"])  # the fewest rows that compile
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    settings = loop_settings(0.1, None, None, toy.random_model(2, 3, 1, seed=5).scaling, None)
    theta = random_theta(lay, rng)
    before = len(_jit._LIBRARIES)
    small = _nlp.residual_jacobian(lay, x[: n - 1], v[: n - 1], settings, None)  # too few samples to pay
    assert len(_jit._LIBRARIES) == before
    fast = _nlp.residual_jacobian(lay, x, v, settings, None)
    assert len(_jit._LIBRARIES) == before + 1  # the per-sample Jacobian, compiled
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    slow = _nlp.residual_jacobian(lay, x, v, settings, None)
    a, b = fast.stacked(theta), slow.stacked(theta)
    assert a.shape == (2 * n, lay.size) and np.abs(a).max() > 0
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(small.stacked(theta), b[: 2 * (n - 1)])


@needs_cc
def test_a_stage_switches_to_the_compiled_jacobian_once_the_virtual_machine_cost_as_much(monkeypatch):
    """Ski rental: a stage too small to compile up front runs on the virtual machine until its
    evaluations there have cost what compiling would, then switches; the numbers never change."""
    from clfgmr.fit import _jacobian, _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings
    from problems import toy

    from helpers import random_theta

    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setattr(_jacobian, "JIT_MIN_EVALUATIONS", 400)
    monkeypatch.setattr(_jacobian, "EXPECTED_ITERATIONS", {"joint": 1, "clf": 1})
    rng = np.random.default_rng(6)
    lay = Layout(2, 3, 1, True)
    n, nw = 30, 10
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    windows = _nlp.Windows(rng.uniform(-1, 1, (nw, 2)), rng.uniform(-1, 1, (nw, 2)), rng.uniform(0.1, 0.5, nw), 2.0, 2)
    settings = loop_settings(0.1, None, None, toy.random_model(2, 3, 1, seed=8).scaling, None)
    before = set(_jit._LIBRARIES)
    factors = _nlp.residual_jacobian(lay, x, v, settings, None, windows=windows)
    assert set(_jit._LIBRARIES) == before and factors.upgrade is not None  # nothing compiled yet
    after = factors.upgrade.after  # 400 row evaluations, rows weighted by each function's size: 30 and 10
    assert 400 / 30 < after <= 400 / 10
    normal = _nlp.NormalEquations(factors, lay.size, n + nw)
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    reference = _nlp.NormalEquations(_nlp.residual_jacobian(lay, x, v, settings, None, windows=windows), lay.size, n + nw)
    monkeypatch.delenv(_jit.JIT_ENV)
    r = rng.normal(size=2 * (n + nw))
    for i in range(after + 3):
        theta = random_theta(lay, rng)
        h, g = normal.with_gradient(theta, r)
        assert normal.upgrade_pending == (i < after)  # `after` calls on the virtual machine, then compiled
        h0, g0 = reference.with_gradient(theta, r)
        np.testing.assert_array_equal(h, h0)
        np.testing.assert_array_equal(g, g0)
    assert not normal.upgrade_pending
    # the windows' Jacobian is compiled now (the samples' one may share an earlier test's source)
    assert "clfgmr_window_jacobian" in {_jit._LIBRARIES[k].name() for k in set(_jit._LIBRARIES) - before}


@needs_cc
def test_a_library_compiled_by_one_process_is_loaded_by_the_next_without_compiling(monkeypatch, tmp_path):
    """The cache folder: a second process gets the compiled function without running the
    compiler (from the folder), and its numbers."""
    import subprocess
    import sys

    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path / "cache"))
    fn = _function("clfgmr_test_jit_kept", scale=1.3)
    fast = _jit.compiled(fn)
    assert fast is not fn and len(list((tmp_path / "cache").glob("*.so"))) == 1
    script = (
        "import numpy as np, subprocess, sys\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from test_jit import _function\n"
        "from clfgmr import _jit\n"
        "run = subprocess.run\n"
        "def no_compiling(args, **kw):\n"
        "    assert '-shared' not in args, 'compiled again'\n"
        "    return run(args, **kw)\n"
        "subprocess.run = no_compiling\n"
        "fn = _function('clfgmr_test_jit_kept', scale=1.3)\n"
        "fast = _jit.compiled(fn)\n"
        "assert fast is not fn, 'not compiled'\n"
        "print(repr(float(fast(np.arange(3.0), np.ones(4))[0][0])))\n"
    )
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent)], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) == float(fn(np.arange(3.0), np.ones(4))[0][0])


@needs_cc
def test_a_cached_library_the_loader_refuses_is_compiled_again(monkeypatch, tmp_path, caplog):
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path))
    fn = _function("clfgmr_test_jit_spoilt", scale=1.7)
    key = _jit._key(_jit._source(fn), _jit.compiler())
    (tmp_path / f"{key}.so").write_text("not a library")
    with caplog.at_level(logging.WARNING, logger="clfgmr.jit"):
        fast = _jit.compiled(fn)
    assert fast is not fn and "could not be loaded" in caplog.text
    np.testing.assert_array_equal(np.asarray(fast(np.ones(3), np.ones(4))[0]), np.asarray(fn(np.ones(3), np.ones(4))[0]))
    assert (tmp_path / f"{key}.so").read_bytes()[:4] == b"\x7fELF"  # replaced by the real one


@needs_cc
def test_a_cache_folder_others_may_write_to_is_not_used(monkeypatch, tmp_path, caplog):
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv(_jit.CACHE_ENV, str(shared))
    with caplog.at_level(logging.WARNING, logger="clfgmr.jit"):
        assert _jit.cache_folder() is None
        fast = _jit.compiled(_function("clfgmr_test_jit_shared", scale=1.9))
        assert _jit.cache_folder() is None
    assert fast.name() == "clfgmr_test_jit_shared" and list(shared.iterdir()) == []
    assert caplog.text.count("others may write") == 1  # said once


def test_the_cache_folder_by_default_and_off(monkeypatch, tmp_path):
    monkeypatch.delenv(_jit.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert _jit.cache_folder() == tmp_path / "clfgmr" / "jit"
    assert (tmp_path / "clfgmr" / "jit").stat().st_mode & 0o077 == 0
    monkeypatch.setenv(_jit.CACHE_ENV, "0")
    assert _jit.cache_folder() is None


@needs_cc
def test_the_cache_folder_drops_the_least_recently_used_libraries_beyond_its_size(monkeypatch, tmp_path):
    import os

    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path))
    _jit.compiled(_function("clfgmr_test_jit_old", scale=2.1))
    (old,) = tmp_path.glob("*.so")
    os.utime(old, (1, 1))  # used long ago
    monkeypatch.setattr(_jit, "CACHE_MAX_BYTES", int(1.5 * old.stat().st_size))
    dead, writing = tmp_path / ".dead.1.2.partial", tmp_path / ".busy.3.4.partial"  # a dead and a live writer's
    dead.write_text("half")
    writing.write_text("half")
    os.utime(dead, (1, 1))
    _jit.compiled(_function("clfgmr_test_jit_new", scale=2.3))
    (kept,) = tmp_path.glob("*.so")
    assert kept != old
    assert sorted(tmp_path.glob(".*partial")) == [writing]


def _wait(ready, timeout=120.0):
    """Poll ``ready()`` until it is true (the background compiler finished) or ``timeout`` s."""
    import time

    end = time.monotonic() + timeout
    while not ready():
        assert time.monotonic() < end, "the optimised compilation did not finish"
        time.sleep(0.05)


@needs_cc
def test_a_long_function_comes_in_two_tiers_that_compute_the_same_doubles(monkeypatch, tmp_path):
    """tiered(): the quick library at once (compiled with QUICK_FLAGS), the optimised one from a
    background compiler; the virtual machine, both tiers and what compiled() returns after agree
    bit for bit, the optimised library is the one kept, and asked again nothing compiles."""
    import subprocess

    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(_jit, "TIERED_MIN_INSTRUCTIONS", 1)
    fn = _function("clfgmr_test_jit_tiers", scale=2.7)
    commands = []
    run, popen = subprocess.run, subprocess.Popen
    monkeypatch.setattr(subprocess, "run", lambda args, **kw: commands.append(("now", args[1])) or run(args, **kw))
    monkeypatch.setattr(subprocess, "Popen", lambda args, **kw: commands.append(("background", args[1])) or popen(args, **kw))
    quick, ready = _jit.tiered(fn)
    assert ready is not None and quick is not fn and quick.name() == fn.name()
    # subprocess.run starts a Popen too: the optimised level is compiled by a Popen alone
    assert [c for c in commands if c[0] == "now" and c[1].startswith("-O")] == [("now", _jit.QUICK_FLAGS[0])]
    assert [c for c in commands if c[1] == _jit.FLAGS[0]] == [("background", _jit.FLAGS[0])]
    _wait(ready)
    commands.clear()
    optimised = _jit.compiled(fn)
    assert optimised is not quick and optimised is not fn and not [c for c in commands if c[1].startswith("-O")]
    assert len(list(tmp_path.glob("*.so"))) == 1  # the optimised library, not the quick one
    assert _jit.tiered(fn) == (optimised, None)
    rng = np.random.default_rng(1)
    xs, ps = rng.normal(size=(3, 300)) * 3, rng.normal(size=(4, 300)) * 2
    reference = [np.asarray(a) for a in fn.map(300)(xs, ps)]
    for tier in (quick, optimised):
        for a, b in zip(reference, tier.map(300, "thread", 2)(xs, ps)):
            np.testing.assert_array_equal(a, np.asarray(b))


@needs_cc
def test_a_short_use_of_a_long_function_gets_the_quick_tier_alone(monkeypatch, tmp_path):
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(_jit, "TIERED_MIN_INSTRUCTIONS", 1)
    fn = _function("clfgmr_test_jit_quick_only", scale=2.9)
    quick, ready = _jit.tiered(fn, optimise=False)
    assert quick is not fn and ready is None
    assert _jit._key(_jit._source(fn), _jit.compiler()) not in _jit._PENDING  # no background compiler
    assert list(tmp_path.glob("*.so")) == []  # the quick library is not kept between processes
    monkeypatch.setattr(_jit, "TIERED_MIN_INSTRUCTIONS", 10**9)  # a short function: one tier, as compiled()
    short = _function("clfgmr_test_jit_one_tier", scale=3.1)
    one, none = _jit.tiered(short)
    assert none is None and one is _jit.compiled(short) and one is not short


@needs_cc
def test_when_the_optimised_compilation_fails_the_quick_tier_stays(monkeypatch, tmp_path, caplog):
    """A compiler that fails at FLAGS' optimisation level but not at QUICK_FLAGS': compiled()
    says so once and hands back the quick library (the same doubles), not the virtual machine."""
    import shutil

    real = shutil.which("cc") or shutil.which("gcc")
    _fake_compiler(monkeypatch, tmp_path, "half-cc",
                   f'if [ "$1" = "{_jit.FLAGS[0]}" ]; then echo "half-cc: will not optimise" >&2; exit 1; fi\n'
                   f'exec {real} "$@"\n')
    monkeypatch.setenv(_jit.CACHE_ENV, "0")
    monkeypatch.setattr(_jit, "TIERED_MIN_INSTRUCTIONS", 1)
    fn = _function("clfgmr_test_jit_half", scale=3.3)
    quick, ready = _jit.tiered(fn)
    assert quick is not fn and ready is not None
    _wait(ready)
    with caplog.at_level(logging.WARNING, logger="clfgmr.jit"):
        assert _jit.compiled(fn) is quick
        assert _jit.compiled(fn) is quick
    assert caplog.text.count("will not optimise") == 1 and "the unoptimised library evaluates it" in caplog.text


@needs_cc
def test_a_stage_switches_to_the_optimised_jacobian_when_its_compiler_is_done(monkeypatch):
    """A large stage with a long per-sample Jacobian starts on the quick tier and switches to the
    optimised library once the background compiler is done; the numbers never change."""
    import time

    from clfgmr.fit import _jacobian, _nlp
    from clfgmr.fit._layout import Layout
    from clfgmr.model import loop_settings
    from problems import toy

    from helpers import random_theta

    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, "0")
    monkeypatch.setattr(_jit, "TIERED_MIN_INSTRUCTIONS", 1)
    rng = np.random.default_rng(9)
    lay = Layout(2, 3, 1, True)
    n = -(-_jacobian.JIT_MIN_EVALUATIONS // _jacobian.EXPECTED_ITERATIONS["joint"])
    x, v = rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 2))
    settings = loop_settings(0.27, None, None, toy.random_model(2, 3, 1, seed=11).scaling, None)  # a source of its own
    factors = _nlp.residual_jacobian(lay, x, v, settings, None)
    assert factors.upgrade is not None and factors.upgrade.after == 0
    normal = _nlp.NormalEquations(factors, lay.size, n)
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    reference = _nlp.NormalEquations(_nlp.residual_jacobian(lay, x, v, settings, None), lay.size, n)
    monkeypatch.delenv(_jit.JIT_ENV)
    r = rng.normal(size=2 * n)
    end = time.monotonic() + 120
    evaluations = 0
    while normal.upgrade_pending or evaluations < 2:
        assert time.monotonic() < end, "never switched to the optimised library"
        theta = random_theta(lay, rng)
        h, g = normal.with_gradient(theta, r)
        h0, g0 = reference.with_gradient(theta, r)
        np.testing.assert_array_equal(h, h0)
        np.testing.assert_array_equal(g, g0)
        evaluations += 1


@needs_cc
def test_a_process_that_ends_stops_its_background_compiler_and_removes_its_folder(tmp_path):
    """A process that exits while the optimised compilation runs: the compiler is stopped (not
    left running, orphaned, in a folder being removed) and the private folder is gone."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = (
        "import sys\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from test_jit import _function\n"
        "from clfgmr import _jit\n"
        "_jit.TIERED_MIN_INSTRUCTIONS = 1\n"
        "quick, ready = _jit.tiered(_function('clfgmr_test_jit_exit', scale=3.7))\n"
        "(pending,) = _jit._PENDING.values()\n"
        "print(pending.process.pid, _jit._folder())\n"
    )
    env = {**os.environ, _jit.CACHE_ENV: "0"}
    env.pop(_jit.JIT_ENV, None)
    out = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent)], capture_output=True, text=True,
                         check=False, env=env)
    assert out.returncode == 0, out.stderr
    pid, folder = out.stdout.split()
    assert not Path(folder).exists()
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()


@needs_cc
def test_an_optimised_library_that_finished_unasked_is_kept_at_exit(monkeypatch, tmp_path):
    """A process whose background compilation finished but was never asked for (the stage ended
    first) leaves the optimised library in the cache folder at exit, and the next process loads
    it from there without compiling (that one still running at exit is stopped is the test above)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = (
        "import sys, time\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from test_jit import _function\n"
        "from clfgmr import _jit\n"
        "_jit.TIERED_MIN_INSTRUCTIONS = 1\n"
        "quick, ready = _jit.tiered(_function('clfgmr_test_jit_keep', scale=4.1))\n"
        "end = time.monotonic() + 120\n"
        "while not ready() and time.monotonic() < end:\n"
        "    time.sleep(0.05)\n"
        "print(ready())\n"
    )
    env = {**os.environ, _jit.CACHE_ENV: str(tmp_path)}
    env.pop(_jit.JIT_ENV, None)
    out = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent)], capture_output=True, text=True,
                         check=False, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True"]
    fn = _function("clfgmr_test_jit_keep", scale=4.1)
    cc = _jit.compiler()
    (kept,) = tmp_path.glob("*.so")
    assert kept.stem == _jit._key(_jit._source(fn), cc)  # the optimised level's key, not the quick one's
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(_jit, "TIERED_MIN_INSTRUCTIONS", 1)
    started = []
    monkeypatch.setattr(subprocess, "run", lambda *a, **kw: started.append(a))
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **kw: started.append(a))
    loaded, ready = _jit.tiered(fn)
    assert ready is None and loaded is not fn and not started
    rng = np.random.default_rng(2)
    xs, ps = rng.normal(size=(3, 50)) * 3, rng.normal(size=(4, 50)) * 2
    for a, b in zip(fn.map(50)(xs, ps), loaded.map(50)(xs, ps)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
