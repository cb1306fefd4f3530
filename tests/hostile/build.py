#!/usr/bin/env python
"""Build the hostile-input corpus of tests/hostile/ (see README.md there).

    python tests/hostile/build.py            # rewrites logs/*.csv and models/*.json
    python tests/hostile/build.py --big DIR  # the large inputs (not committed) into DIR

Every file derives from the bundled example log, or from ``models/valid.json`` (a real fit of
``logs/valid.csv``), by one deliberate mutation. Model-file mutations carry a recomputed hash:
an attacker can recompute it (it is unkeyed), so the reader must hold without it.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from clfgmr._integrity import content_hash, identity_hash
from clfgmr.data import example_path

HERE = Path(__file__).resolve().parent
LOGS, MODELS = HERE / "logs", HERE / "models"


def _example_rows() -> tuple[str, list[str]]:
    lines = example_path("entry").read_text().splitlines()
    return lines[0], lines[1:]


def _cells(row: str) -> list[str]:
    return row.split(",")


def _with(rows: list[str], i: int, col: int, value: str) -> list[str]:
    out = list(rows)
    cells = _cells(out[i])
    cells[col] = value
    out[i] = ",".join(cells)
    return out


def log_cases() -> dict[str, str | bytes]:
    head, rows = _example_rows()
    small = rows[:150]
    text = lambda body, header=head: "\n".join([header, *body]) + "\n"  # noqa: E731
    shifted = [",".join([_cells(r)[0], f"{float(_cells(r)[1]) + 1e8:.2f}", *_cells(r)[2:]]) for r in small[75:]]
    return {
        "valid": text(small),
        "empty": "",
        "header_only": head + "\n",
        "binary": bytes(range(256)) * 4,
        "nul_byte": text(small).replace("run1", "ru\x00n1", 1),
        "latin1": text(small).encode("utf-8").replace(b"run1", b"r\xe9n1", 1),
        "ragged_row": text(small[:5] + [",".join(_cells(small[5])[:3])] + small[6:]),
        "extra_field": text(small[:5] + [small[5] + ",7"] + small[6:]),
        "time_text": text(_with(small, 5, 1, "abc")),
        "time_huge": text(_with(small, 5, 1, "1e308")),
        "time_backwards": text(_with(small, 5, 1, "0.0")),
        "time_repeated": text(_with(small, 5, 1, _cells(small[4])[1])),
        "time_gap_1e8": text(small[:75] + shifted),
        "lat_nan": text(_with(small, 5, 2, "nan")),
        "lat_inf": text(_with(small, 5, 2, "inf")),
        "lat_1e308": text([",".join([*_cells(r)[:2], "1e308", *_cells(r)[3:]]) for r in small]),
        "lat_95": text(_with(small, 5, 2, "95.0")),
        "lon_200": text(_with(small, 5, 3, "200.0")),
        "heading_text": text(_with(small, 7, 4, "north")),
        "heading_radians": text([",".join([*_cells(r)[:4], f"{float(_cells(r)[4]) * 3.14159265 / 180:.5f}"]) for r in small]),
        "latlon_swapped": text([",".join([_cells(r)[0], _cells(r)[1], _cells(r)[3], _cells(r)[2], _cells(r)[4]])
                                for r in rows[: 3646 : 10]]),  # all of run1 at 1 s: it turns
        "xy_1e308": "demo,t,x,y\n" + "".join(f"a,{0.1 * i:.1f},{1e308 if i % 2 else 0.0},{float(i)}\n" for i in range(150)),
        "no_position_columns": text([",".join(_cells(r)[:2] + _cells(r)[4:]) for r in small], "demo,t,heading_deg"),
        "both_position_kinds": text([r + ",1,2" for r in small], head + ",x,y"),
        "duplicate_column": text(small, "demo,t,lat,lat,heading_deg"),
        "too_few_samples": text(small[:5]),
        "no_motion": text([",".join([*_cells(r)[:2], _cells(small[0])[2], _cells(small[0])[3], _cells(r)[4]]) for r in small]),
        "empty_label": text(_with(small, 3, 0, "")),
        "quote_unclosed": text(small[:5] + ['"run1,' + ",".join(_cells(small[5])[1:])] + small[6:]),
    }


def big_cases() -> dict[str, str]:
    """Inputs too large to commit (file name -> content)."""
    head, rows = _example_rows()
    small = rows[:150]
    return {
        "field_200k.csv": "\n".join([head, *_with(small, 0, 0, "r" * 200_000)]) + "\n",
        "line_2m.csv": "\n".join([head, small[0] + "," * 2_000_000, *small[1:]]) + "\n",
        "nested_100k.json": '{"format": "clfgmr-model", "schema_version": 1, "model": ' + "[" * 100_000
                            + "]" * 100_000 + "}",
    }


def _valid_model() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((MODELS / "valid.json").read_text())
    return doc


def _rehash(doc: dict[str, Any]) -> dict[str, Any]:
    doc["sha256"] = content_hash(doc["model"])
    if "model_sha256" in doc:
        doc["model_sha256"] = identity_hash(doc["model"])
    return doc


def _mutated(fn: Callable[[dict[str, Any]], Any], rehash: bool = True) -> str:
    doc = copy.deepcopy(_valid_model())
    fn(doc["model"])
    return json.dumps(_rehash(doc) if rehash else doc)


def _set(*path_value: Any) -> Callable[[dict[str, Any]], None]:
    *path, value = path_value

    def apply(m: dict[str, Any]) -> None:
        node = m
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return apply


def model_cases() -> dict[str, str | bytes]:
    valid = json.dumps(_valid_model())
    return {
        "not_json": "{not json",
        "truncated": valid[: len(valid) // 2],
        "top_level_list": "[1, 2]",
        "wrong_format": json.dumps({**_valid_model(), "format": "something-else"}),
        "future_schema": json.dumps({**_valid_model(), "schema_version": 99}),
        "hash_mismatch": _mutated(_set("rho0", 0.2), rehash=False),
        "nan_literal": valid.replace('"rho0": 0.1', '"rho0": NaN'),
        "infinity_literal": valid.replace('"rho0": 0.1', '"rho0": Infinity'),
        "overflowing_number": valid.replace('"rho0": 0.1', '"rho0": 1e999'),
        "int_5000_digits": valid.replace('"n_dims": 2', '"n_dims": ' + "9" * 5000),
        "binary": b"\xff\xfe\x00\x01" * 64,
        "n_dims_float": _mutated(_set("n_dims", 2.9)),
        "n_dims_bool": _mutated(_set("n_dims", True)),
        "n_dims_huge": _mutated(_set("n_dims", 10**9)),
        "n_gaussians_zero": _mutated(_set("n_gaussians", 0)),
        "metadata_string": _mutated(_set("metadata", "oops")),
        "state_kind_list": _mutated(_set("metadata", "state", [1, 2])),
        "state_names_int": _mutated(_set("metadata", "state_names", 7)),
        "frame_string": _mutated(_set("metadata", "frame", "x")),
        "target_text": _mutated(_set("metadata", "frame", "target", "east", "far")),
        "fit_result_list": _mutated(_set("fit_result", [1])),
        "fit_result_unknown_key": _mutated(lambda m: m["fit_result"].update(evil=1)),
        "fit_result_stages_string": _mutated(lambda m: m["fit_result"].update(stages="abc")),
        "priors_text": _mutated(_set("gmm", "priors", "abc")),
        "priors_negative": _mutated(lambda m: m["gmm"]["priors"].__setitem__(0, -1.0)),
        "means_ragged": _mutated(lambda m: m["gmm"]["means"][0].pop()),
        "covariance_not_spd": _mutated(lambda m: m["gmm"]["covariances"][0][0].__setitem__(0, -5.0)),
        "p0_not_spd": _mutated(_set("clf", "p0", [[1.0, 0.0], [0.0, -1.0]])),
        "scale_zero": _mutated(_set("scaling", "position_scale", [0.0, 0.0])),
        "rho0_above_one": _mutated(_set("rho0", 5.0)),
        "v1_with_envelope": json.dumps(_rehash({**copy.deepcopy(_valid_model()), "schema_version": 1, "model": {
            **_valid_model()["model"], "envelope": {"groups": [[0, 1]], "limits": [1.0]}}})),
    }


def _write(folder: Path, suffix: str, cases: dict[str, str | bytes]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, content in cases.items():
        path = folder / f"{name}{suffix}"
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8", newline="")


def build_valid_model() -> None:
    """models/valid.json: a short real fit of logs/valid.csv (a vessel model with a frame)."""
    from clfgmr import save_model
    from clfgmr.vessel import OFF, fit_log, fit_options_for, read_log

    MODELS.mkdir(parents=True, exist_ok=True)
    here = os.getcwd()
    os.chdir(HERE)  # the model records its source as logs/valid.csv, not a path of this machine
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # the paper's plain method: a schema-1 file, the oldest form a reader must take
            plain = fit_options_for("xy", max_iter=5, rest_at_target=OFF, decay_rate=OFF, speed_envelope=OFF,
                                    disturbance_margin=OFF, corridor_offset=OFF)
            model, _ = fit_log(read_log(["logs/valid.csv"]), None, plain)
        save_model(model, MODELS / "valid.json", force=True)
    finally:
        os.chdir(here)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--big", type=Path, help="write the large inputs into this folder instead")
    args = parser.parse_args()
    if args.big is not None:
        args.big.mkdir(parents=True, exist_ok=True)
        _write(args.big, "", dict(big_cases()))
        return
    _write(LOGS, ".csv", log_cases())
    build_valid_model()
    _write(MODELS, ".json", model_cases())


if __name__ == "__main__":
    main()
