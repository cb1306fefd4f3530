"""The shared pieces: validators as data, the atomic writer, error kinds and their exit codes."""

from __future__ import annotations

import csv
import io
import math
import os

import numpy as np
import pytest

from clfgmr import (
    ClfgmrError,
    DemonstrationError,
    ExportError,
    FitError,
    GeoError,
    InputFileError,
    ModelFileError,
    OutputExistsError,
    SimulationError,
    UsageError,
)
from clfgmr._checks import Interval, Options, check_spd, validate
from clfgmr._files import atomic_write, check_writable, jsonable, write_csv
from clfgmr.cli._common import error_message, exit_code


# --- validators ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("constraint", "good", "bad"),
    [
        (Interval(int, 1, None), [1, 7, np.int64(3)], [0, 2.5, True, "3", None]),
        (Interval(float, 0, 1, closed="neither"), [0.5, 1e-9, np.float64(0.999)], [0, 1, 1.0, math.nan, math.inf, False]),
        (Interval(float, 0, None), [0, 0.0, 3], [-1e-300, math.nan]),
        (Options(("uniform", "balanced")), ["uniform", "balanced"], ["Uniform", 1, None]),
    ],
)
def test_constraints_accept_and_reject(constraint, good, bad):
    for value in good:
        validate("p", value, constraint)
    for value in bad:
        with pytest.raises(ValueError, match=r"^p must be .*, got "):
            validate("p", value, constraint)


def test_messages_say_what_is_wanted_and_what_was_given():
    with pytest.raises(ValueError, match=r"^rho0 must be a number in \(0, 1\), got 1\.5$"):
        validate("rho0", 1.5, Interval(float, 0, 1, closed="neither"))
    with pytest.raises(ValueError, match=r"^seed must be an integer or None, got 'x'$"):
        validate("seed", "x", Interval(int, None, None), None)
    validate("seed", None, Interval(int, None, None), None)
    with pytest.raises(ValueError, match=r"^flag must be a bool, got 1$"):
        validate("flag", 1, bool)


def test_check_spd():
    a = np.array([[2.0, 1.0], [1.0 + 1e-13, 3.0]])
    np.testing.assert_array_equal(check_spd("a", a), 0.5 * (a + a.T))
    with pytest.raises(ValueError, match="a is not symmetric"):
        check_spd("a", [[2.0, 1.0], [0.0, 3.0]])
    with pytest.raises(ValueError, match="b is not positive definite"):
        check_spd("b", [[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3, -1
    with pytest.raises(ValueError, match="c contains NaN"):
        check_spd("c", [[math.nan, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="square"):
        check_spd("d", np.ones((2, 3)))


# --- files --------------------------------------------------------------------------------------
def test_atomic_write_refuses_to_overwrite_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "out.txt"
    atomic_write(path, "first")
    with pytest.raises(OutputExistsError, match="already exists") as info:
        atomic_write(path, "second")
    assert info.value.paths == (str(path),) and "force=True" in str(info.value)
    assert path.read_text() == "first"
    atomic_write(path, b"third", force=True)
    assert path.read_bytes() == b"third"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o666 & ~umask  # not mkstemp's 0600


def test_atomic_write_never_follows_a_planted_link(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out.txt"
    for name in (f".{out.name}.tmp", f".{out.name}.tmp-{os.getpid()}"):  # guessable temp names
        (tmp_path / name).symlink_to(victim)
    atomic_write(out, "data")
    assert victim.read_text() == "precious" and out.read_text() == "data" and not out.is_symlink()


def test_check_writable_explains(tmp_path):
    with pytest.raises(UsageError, match="is a directory"):
        check_writable(tmp_path, force=True)
    with pytest.raises(UsageError, match="does not exist"):
        check_writable(tmp_path / "missing" / "x.csv", force=False)


def test_write_csv_is_what_the_csv_module_writes(tmp_path):
    rows = [["a", 1.5, 'say "hi"'], ["b,c", 2, ""]]
    write_csv(tmp_path / "t.csv", ["name", "x", "note"], rows)
    expected = io.StringIO(newline="")
    writer = csv.writer(expected)
    writer.writerow(["name", "x", "note"])
    writer.writerows(rows)
    assert (tmp_path / "t.csv").read_bytes() == expected.getvalue().encode()


def test_jsonable_refuses_non_finite_numbers_and_names_them():
    assert jsonable({"a": np.arange(3), "b": (np.float64(1.5), None)}) == {"a": [0, 1, 2], "b": [1.5, None]}
    with pytest.raises(ValueError, match=r"model\.meta\.x\[1\] = inf"):
        jsonable({"meta": {"x": [1.0, math.inf]}}, "model")


# --- error kinds --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("error", "builtin", "code"),
    [
        (UsageError("u"), ValueError, 2),
        (OutputExistsError("x: already exists", ["x"]), FileExistsError, 2),
        (InputFileError("f"), ValueError, 2),
        (DemonstrationError("d"), InputFileError, 2),
        (GeoError("g"), InputFileError, 2),
        (ModelFileError("m"), ValueError, 2),
        (ExportError("e"), UsageError, 2),
        (SimulationError("s"), ArithmeticError, 2),
        (FitError("solver", "Restoration_Failed"), RuntimeError, 3),
    ],
)
def test_every_kind_is_a_clfgmr_error_with_its_exit_code(error, builtin, code):
    assert isinstance(error, ClfgmrError) and isinstance(error, builtin)
    assert exit_code(error) == code


def test_the_cli_names_its_own_flag_the_library_does_not():
    err = OutputExistsError("model.json: already exists", ["model.json"])
    assert "--force" not in str(err)
    assert error_message("fit", err) == "clfgmr fit: error: model.json: already exists (use --force to overwrite)"
    assert error_message("fit", FitError("Ipopt failed", "Restoration_Failed")) == \
        "clfgmr fit: solver failure (Restoration_Failed): Ipopt failed"
