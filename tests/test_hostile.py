"""The hostile-input corpus (tests/hostile/, see its README.md): every case exits 2 (or 3 for a
solver failure) with one line on stderr naming the file and the problem, no traceback, and
nothing written. Plus: ``load_model`` raises only ModelFileError for mutated files (hypothesis),
and the C of a model with hostile text compiles and runs clean under ASan and UBSan."""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clfgmr import ModelFileError, load_model
from clfgmr.cli import main
from clfgmr.codegen import STRICT_CFLAGS, compile_c, export_c, find_c_compiler

from helpers import rehash

HOSTILE = Path(__file__).resolve().parent / "hostile"
LOGS, MODELS = HOSTILE / "logs", HOSTILE / "models"
VALID_LOG, VALID_MODEL = str(LOGS / "valid.csv"), str(MODELS / "valid.json")
START = ("--start", "35.8978,-5.3066", "--duration", "30")

# (case, argv; {out} is an empty folder, {big} the generated large inputs), exit code, needles of the message
FIT = ("fit", "-o", "{out}/model.json")
LOG_CASES = {
    "empty": "the file is empty",
    "header_only": "only a header",
    "binary": "not a UTF-8 text file",
    "nul_byte": "NUL character",
    "latin1": "not a UTF-8 text file",
    "ragged_row": "line 7: 3 fields",
    "extra_field": "line 7: 6 fields",
    "time_text": "column 't': 'abc' is not a number",
    "time_huge": "1e+308 s is beyond",
    "time_backwards": "goes backwards",
    "time_repeated": "repeats",
    "time_gap_1e8": "a gap of 1e+08 s",
    "lat_nan": "'nan' is not a finite number",
    "lat_inf": "'inf' is not a finite number",
    "lat_1e308": "latitude 1e+308 is outside",
    "lat_95": "latitude 95.0 is outside",
    "lon_200": "longitude 200.0 is outside",
    "heading_text": "'north' is not a number",
    "heading_radians": "looks like radians",
    "xy_1e308": "not a position in metres",
    "latlon_swapped": "latitude and longitude look swapped",
    "no_position_columns": "no position columns",
    "both_position_kinds": "keep one pair",
    "duplicate_column": "appears twice",
    "too_few_samples": "at least 10 are needed",
    "no_motion": "no motion to learn",
    "empty_label": "empty demo label",
    "quote_unclosed": "line",
}
CASES: dict[str, tuple[tuple[str, ...], int, tuple[str, ...]]] = {
    **{f"log/{name}": ((FIT[0], str(LOGS / f"{name}.csv"), *FIT[1:]), 2, (f"{name}.csv", needle))
       for name, needle in LOG_CASES.items()},
    "log/field_200k": ((FIT[0], "{big}/field_200k.csv", *FIT[1:]), 2, ("field_200k.csv", "line 2: 200",
                                                                        "LogLimits.max_line")),
    "log/line_2m": ((FIT[0], "{big}/line_2m.csv", *FIT[1:]), 2, ("line_2m.csv", "LogLimits.max_line")),
    "log/missing": ((FIT[0], "{out}/nope.csv", *FIT[1:]), 2, ("nope.csv", "no such file")),
    "log/directory": ((FIT[0], "{out}", *FIT[1:]), 2, ("is a directory",)),
    # model files, through every command that reads one
    "model/not_json": (("export-c", str(MODELS / "not_json.json"), "-o", "{out}/c"), 2, ("not_json.json", "not valid JSON")),
    "model/truncated": (("simulate", str(MODELS / "truncated.json"), *START, "-o", "{out}/r.csv"), 2,
                        ("truncated.json", "not valid JSON")),
    "model/top_level_list": (("evaluate", str(MODELS / "top_level_list.json"), VALID_LOG), 2,
                             ("top_level_list.json", "not a clfgmr model file")),
    "model/wrong_format": (("plot", str(MODELS / "wrong_format.json"), "-o", "{out}/p.png"), 2,
                           ("wrong_format.json", "not a clfgmr model file")),
    "model/future_schema": (("export-c", str(MODELS / "future_schema.json"), "-o", "{out}/c"), 2,
                            ("future_schema.json", "schema_version 99")),
    "model/hash_mismatch": (("export-c", str(MODELS / "hash_mismatch.json"), "-o", "{out}/c"), 2,
                            ("hash_mismatch.json", "hash mismatch")),
    "model/nested_100k": (("export-c", "{big}/nested_100k.json", "-o", "{out}/c"), 2,
                          ("nested_100k.json", "nested too deeply")),
    "model/binary": (("export-c", str(MODELS / "binary.json"), "-o", "{out}/c"), 2, ("binary.json", "not a UTF-8")),
    "model/missing": (("export-c", "{out}/nope.json", "-o", "{out}/c"), 2, ("nope.json", "no such model file")),
    **{f"model/{name}": (("export-c", str(MODELS / f"{name}.json"), "-o", "{out}/c"), 2, (f"{name}.json", needle))
       for name, needle in {
           "nan_literal": "literal NaN", "infinity_literal": "literal Infinity", "overflowing_number": "overflows",
           "int_5000_digits": "5000 digits", "n_dims_float": "'n_dims' must be an integer",
           "n_dims_bool": "'n_dims' must be an integer", "n_dims_huge": "'position_scale' has shape",
           "n_gaussians_zero": "invalid sizes", "metadata_string": "'metadata' must be an object",
           "state_kind_list": "'state' must be a string", "state_names_int": "'state_names' must be a list",
           "frame_string": "'frame' must be an object", "target_text": "invalid state description",
           "fit_result_list": "'fit_result' must be an object", "fit_result_unknown_key": "unknown keys ['evil']",
           "fit_result_stages_string": "'stages' has the wrong type", "priors_text": "'priors' is not a numeric",
           "priors_negative": "priors must be > 0", "means_ragged": "'means'",
           "covariance_not_spd": "not positive definite", "p0_not_spd": "p0 is not positive definite",
           "scale_zero": "position_scale must be finite and > 0", "rho0_above_one": "rho0 must be",
           "v1_with_envelope": "a version 1 file cannot hold"}.items()},
    # arguments
    "arg/gaussians_5000": ((FIT[0], VALID_LOG, *FIT[1:], "--gaussians", "5000"), 2, ("cannot support 5000 Gaussians",)),
    "arg/target_xy_1e300": ((FIT[0], VALID_LOG, *FIT[1:], "--target-xy", "1e300,0"), 2, ("the target is 1e+300 m",)),
    "arg/target_nan": ((FIT[0], VALID_LOG, *FIT[1:], "--target", "nan,0"), 2, ("--target",)),
    "arg/output_missing_dir": ((FIT[0], VALID_LOG, "-o", "{out}/no/such/model.json"), 2, ("does not exist",)),
    "arg/output_under_file": ((FIT[0], VALID_LOG, "-o", f"{VALID_LOG}/model.json"), 2, ("is not a directory",)),
    "arg/output_is_dir": ((FIT[0], VALID_LOG, "-o", "{out}"), 2, ("is a directory",)),
    "arg/name_newline": (("export-c", VALID_MODEL, "-o", "{out}/c", "--name", "abc\n"), 2, ("C identifier",)),
    "arg/name_casadi": (("export-c", VALID_MODEL, "-o", "{out}/c", "--name", "casadi_law"), 2, ("reserved names",)),
    "arg/name_underscore": (("export-c", VALID_MODEL, "-o", "{out}/c", "--name", "_Model"), 2, ("reserved names",)),
    "arg/name_dash": (("export-c", VALID_MODEL, "-o", "{out}/c", "--name", "a-b"), 2, ("C identifier",)),
    "arg/dt_1e-9": (("simulate", VALID_MODEL, *START, "--dt", "1e-9", "-o", "{out}/r.csv"), 2, ("valid.json", "steps")),
    "arg/duration_1e12": (("simulate", VALID_MODEL, "--start", "35.8978,-5.3066", "--duration", "1e12", "-o",
                           "{out}/r.csv"), 2, ("steps",)),
    "arg/duration_0": (("simulate", VALID_MODEL, "--start", "35.8978,-5.3066", "--duration", "0", "-o", "{out}/r.csv"),
                       2, ("--duration must be a number > 0",)),
    "arg/dt_nan": (("simulate", VALID_MODEL, *START, "--dt", "nan", "-o", "{out}/r.csv"), 2, ("--dt must be",)),
    "arg/current_1e300": (("simulate", VALID_MODEL, *START, "--current", "1e300,0", "-o", "{out}/r.csv"), 2,
                          ("diverged at t =",)),
    "arg/start_lat_95": (("simulate", VALID_MODEL, "--start", "95,0", "--duration", "30", "-o", "{out}/r.csv"), 2,
                         ("start latitude 95",)),
    "arg/starts_negative": (("evaluate", VALID_MODEL, VALID_LOG, "--starts", "-5"), 2, ("--starts must be within",)),
    "arg/starts_1e9": (("evaluate", VALID_MODEL, VALID_LOG, "--starts", "1000000000"), 2, ("--starts must be within",)),
    "arg/key_file_missing": (("export-c", VALID_MODEL, "-o", "{out}/c", "--key-file", "{out}/no.key",
                              "--require-signature"), 2, ("no.key", "cannot read the key file")),
    "arg/key_too_short": (("export-c", VALID_MODEL, "-o", "{out}/c", "--key-file", str(LOGS / "empty.csv")), 2,
                          ("empty.csv", "at least 16 bytes")),
    "arg/signature_without_key": (("export-c", VALID_MODEL, "-o", "{out}/c", "--require-signature"), 2,
                                  ("--require-signature needs a key",)),
    "arg/unsigned_model_required": (("simulate", VALID_MODEL, *START, "-o", "{out}/r.csv", "--key-file", VALID_LOG,
                                     "--require-signature"), 2, ("valid.json", "not signed")),
    "arg/engine_off_reversed": (("simulate", VALID_MODEL, *START, "--engine-off", "20:10", "-o", "{out}/r.csv"), 2,
                                ("--engine-off",)),
}


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile_big")
    subprocess.run([sys.executable, str(HOSTILE / "build.py"), "--big", str(folder)], check=True)
    return folder


def test_the_corpus_is_large_enough():
    assert len(CASES) >= 40
    committed = {p.stem for p in LOGS.glob("*.csv")} - {"valid"}
    assert committed == set(LOG_CASES), "every committed log is a case"
    assert {p.stem for p in MODELS.glob("*.json")} - {"valid"} <= {c.split("/", 1)[1] for c in CASES if c.startswith("model/")}


@pytest.mark.parametrize("case", sorted(CASES))
def test_hostile_input_is_one_clear_line(case, tmp_path, big):
    argv, code, needles = CASES[case]
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    args = [a.replace("{out}", str(out_dir)).replace("{big}", str(big)) for a in argv]
    before = sorted(p.name for p in LOGS.parent.rglob("*"))
    stdout, stderr = io.StringIO(), io.StringIO()
    got = main(args, stdout=stdout, stderr=stderr)
    err = stderr.getvalue()
    assert got == code, (got, err[-2000:])
    lines = [ln for ln in err.strip().split("\n") if ln and not ln.startswith("usage:") and not ln.startswith(" ")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert list(out_dir.iterdir()) == [], "nothing is written"
    assert sorted(p.name for p in LOGS.parent.rglob("*")) == before


# --- load_model on mutated files (hypothesis) ----------------------------------------------------

_VALID = json.loads(Path(VALID_MODEL).read_text())
_JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**30, 10**30) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node[:3]):
            yield from _paths(v, (*prefix, i))


_ALL_PATHS = [p for p in _paths(_VALID["model"]) if p]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_load_model_raises_only_model_file_errors(tmp_path, data):
    """Type swaps, deletions, new keys, huge or odd values anywhere in the model (with the hash
    recomputed, as anyone can), and truncations of the text."""
    doc = copy.deepcopy(_VALID)
    path = data.draw(st.sampled_from(_ALL_PATHS))
    parent = doc["model"]
    for key in path[:-1]:
        parent = parent[key]
    action = data.draw(st.sampled_from(["replace", "delete", "add"]))
    if action == "replace":
        parent[path[-1]] = data.draw(_JSON_VALUES)
    elif action == "delete":
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[data.draw(st.text(max_size=8))] = data.draw(_JSON_VALUES)
    else:
        parent.append(data.draw(_JSON_VALUES))
    text = json.dumps(rehash(doc))
    if data.draw(st.booleans()):
        text = text[: data.draw(st.integers(0, len(text)))]
    target = tmp_path / "m.json"
    target.write_text(text)
    try:
        load_model(target)
    except ModelFileError as err:
        assert str(target) in str(err)


# --- generated C of hostile text, under the sanitizers --------------------------------------------

@pytest.mark.skipif(find_c_compiler() is None, reason="no C compiler")
def test_c_export_of_hostile_text_runs_clean_under_sanitizers(tmp_path):
    from clfgmr.state import Frame, StateSpace, Target

    model = load_model(VALID_MODEL)
    nasty = ("east */ int x = 1; /*", "north *\\\n/ system(\"id\");", "??/\n*/", "\u00e9\x00\x1b[2J\r\n#define X 1")
    state = dataclasses.replace(model.state, names=nasty[:2], units=nasty[2:],
                                frame=Frame(nasty[0], Target(1.0, 2.0, 35.9, -5.3, None), nasty[1]))
    hostile = dataclasses.replace(model, state=StateSpace(**{f.name: getattr(state, f.name)
                                                             for f in dataclasses.fields(state)}))
    export_c(hostile, tmp_path)
    assert 'system("id")' in (tmp_path / "clfgmr_model.h").read_text()  # kept, as text of a comment ...
    pre = subprocess.run([find_c_compiler(), "-E", "-P", "-trigraphs", str(tmp_path / "clfgmr_model.h")],
                         capture_output=True, text=True, check=True).stdout
    assert "system" not in pre and "int x" not in pre  # ... that the compiler never sees
    flags = [*STRICT_CFLAGS, "-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=all"]
    try:
        exe = compile_c([tmp_path / "main.c", tmp_path / "clfgmr_model.c"], tmp_path / "demo_san", flags=flags)
    except RuntimeError as err:
        pytest.skip(f"the compiler does not support ASan/UBSan here: {str(err)[:200]}")
    long_line = "1 " * 5000
    text = "3 4\n" + long_line + "\n-2.5, 1\n1e308 1e308\nnan 0\n" + "x" * 10000 + "\n"
    proc = subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=60, check=False)
    assert "runtime error" not in proc.stderr and "Sanitizer" not in proc.stderr, proc.stderr[:2000]
    assert proc.returncode == 1
    assert "line 2: longer than 4095 characters" in proc.stderr and "line 6: longer than" in proc.stderr
    rows = [list(map(float, ln.split())) for ln in proc.stdout.strip().split("\n")]
    assert len(rows) == 2, proc.stdout  # lines 1 and 3; 1e308 overflows V and NaN is refused
    expected = np.column_stack([hostile.velocity(np.array([[3.0, 4.0], [-2.5, 1.0]])),
                                hostile.energy(np.array([[3.0, 4.0], [-2.5, 1.0]]))])
    np.testing.assert_array_equal(np.array(rows), expected)
