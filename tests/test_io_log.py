"""Reading recorded logs: every bad input gives one clear line (file, line/column, problem)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from clfgmr import InputFileError
from clfgmr.cli import main
from clfgmr.vessel import LogColumns, read_log


def _track(n=60, heading=True, label="a", t0=0.0, radians=False, lat0=35.89, lon0=-5.31):
    t = t0 + 0.5 * np.arange(n)
    lat = lat0 + 2e-6 * np.sin(0.1 * np.arange(n))
    lon = lon0 + 1.2e-5 * np.arange(n)  # ~1.1 m per sample, heading east
    rows = []
    for i in range(n):
        h = 90.0 + 3 * math.sin(0.05 * i)  # degrees, about east
        if radians:
            h = math.radians(h) % (2 * math.pi)
        rows.append(f"{label},{t[i]:.2f},{lat[i]:.8f},{lon[i]:.8f}" + (f",{h:.4f}" if heading else ""))
    return rows


def with_cell(rows, row, column, value):
    """A copy of ``rows`` with one cell (0-based data row, column index) replaced."""
    out = list(rows)
    parts = out[row].split(",")
    parts[column] = value
    out[row] = ",".join(parts)
    return out


def write(tmp_path, name, lines, header="demo,t,lat,lon,heading_deg"):
    p = tmp_path / name
    p.write_text("\n".join(([header] if header else []) + lines) + "\n")
    return p


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    code = main(list(argv), stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def assert_bad(tmp_path, csv_path, *needles, extra=()):
    """Exit 2, one line naming the problem, no traceback, and no model written."""
    model = tmp_path / "model.json"
    code, out, err = run_cli("fit", str(csv_path), "-o", str(model), "--quiet", *extra)
    assert code == 2, (code, out, err)
    lines = [ln for ln in err.strip().split("\n") if ln]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert not model.exists()
    return lines[0]


def test_a_valid_log_is_read_with_line_numbers(tmp_path):
    p = write(tmp_path, "ok.csv", _track(label="a") + _track(label="b", lat0=35.8901))
    log = read_log([p])
    assert [t.label for t in log.tracks] == ["a", "b"]
    assert log.geodetic and log.has_heading
    assert log.tracks[0].lines[0] == 2 and log.tracks[1].lines[0] == 62
    assert log.sources[0][0] == str(p) and len(log.sources[0][1]) == 64


def test_interleaved_demos_and_several_files(tmp_path):
    a, b = _track(label="a"), _track(label="b", lat0=35.8901)
    p = write(tmp_path, "mixed.csv", [r for pair in zip(a, b) for r in pair])
    q = write(tmp_path, "more.csv", _track(label="a", lat0=35.8902))
    log = read_log([p, q])
    assert [t.label for t in log.tracks] == ["a", "b", "more/a"]
    assert all(t.n_samples == 60 for t in log.tracks)


def test_missing_file(tmp_path):
    assert_bad(tmp_path, tmp_path / "nope.csv", "nope.csv", "no such file")


def test_empty_file(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    assert_bad(tmp_path, p, "empty.csv", "empty")
    header_only = write(tmp_path, "header.csv", [])
    assert_bad(tmp_path, header_only, "header.csv", "line 1", "no data rows")


def test_misspelt_column_is_named_with_a_suggestion(tmp_path):
    p = write(tmp_path, "typo.csv", [r for r in _track()], header="demo,time,lat,lon,heading_deg")
    assert_bad(tmp_path, p, "typo.csv", "line 1", "'t'")
    p = write(tmp_path, "typo2.csv", _track(), header="demo,t,latitude,lon,heading_deg")
    line = assert_bad(tmp_path, p, "typo2.csv", "line 1")
    assert "lat" in line


def test_column_flags_rename(tmp_path):
    p = write(tmp_path, "renamed.csv", _track(), header="run,time,lat,lon,hdg")
    log = read_log([p], LogColumns(demo="run", t="time", heading="hdg"))
    assert log.tracks[0].heading_deg is not None


def test_non_numeric_cell_names_line_and_column(tmp_path):
    p = write(tmp_path, "text.csv", with_cell(_track(), 6, 2, "35.8x"))
    assert_bad(tmp_path, p, "text.csv", "line 8", "'lat'", "'35.8x' is not a number")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_nan_and_inf_cells(tmp_path, bad):
    p = write(tmp_path, "nan.csv", with_cell(_track(), 3, 4, bad))
    assert_bad(tmp_path, p, "nan.csv", "line 5", "'heading_deg'", "not a finite number")


def test_latitude_and_longitude_out_of_range(tmp_path):
    lat = write(tmp_path, "lat.csv", with_cell(_track(), 9, 2, "95.0"))
    assert_bad(tmp_path, lat, "lat.csv", "line 11", "latitude 95.0", "[-90, 90]")
    lon = write(tmp_path, "lon.csv", with_cell(_track(), 2, 3, "-181.5"))
    assert_bad(tmp_path, lon, "lon.csv", "line 4", "longitude -181.5")


def test_duplicate_and_backwards_timestamps(tmp_path):
    rows = _track()
    dup = write(tmp_path, "dup.csv", with_cell(rows, 12, 1, rows[11].split(",")[1]))
    assert_bad(tmp_path, dup, "dup.csv", "line 14", "'t'", "repeats")
    back = write(tmp_path, "back.csv", with_cell(rows, 20, 1, "1.0"))
    assert_bad(tmp_path, back, "back.csv", "line 22", "goes backwards")


def test_too_few_samples_and_no_motion(tmp_path):
    assert_bad(tmp_path, write(tmp_path, "short.csv", _track(n=7)), "short.csv", "demo 'a'", "7 samples", "at least 10")
    still = [f"a,{0.5 * i:.1f},35.89,-5.31,10.0" for i in range(40)]
    assert_bad(tmp_path, write(tmp_path, "still.csv", still), "still.csv", "demo 'a'", "no motion")


def test_heading_in_radians_is_refused(tmp_path):
    p = write(tmp_path, "rad.csv", _track(radians=True))
    assert_bad(tmp_path, p, "rad.csv", "'heading_deg'", "looks like radians")
    # the same track in degrees is fine (the check compares with the course over ground)
    read_log([write(tmp_path, "deg.csv", _track())])


def test_existing_output_is_not_overwritten_without_force(tmp_path):
    p = write(tmp_path, "ok.csv", _track())
    model = tmp_path / "model.json"
    model.write_text("precious")
    code, _, err = run_cli("fit", str(p), "-o", str(model), "--quiet")
    assert code == 2 and "already exists" in err and "--force" in err
    assert model.read_text() == "precious"


def test_mixed_position_kinds_and_bad_flags(tmp_path):
    p = write(tmp_path, "ok.csv", _track())
    q = write(tmp_path, "xy.csv", [f"b,{i:.1f},{i * 1.0:.1f},{i * 0.5:.1f}" for i in range(30)], header="demo,t,x,y")
    with pytest.raises(InputFileError, match="x/y positions but"):
        read_log([p, q])
    assert_bad(tmp_path, p, "--target", extra=("--target", "35.8,abc"))
    assert_bad(tmp_path, p, "heading", extra=("--state", "xyh", "--col-heading", "nothere"))
    code, _, err = run_cli("fit", str(p), "-o", str(tmp_path / "m.json"), "--state", "sideways")
    assert code == 2 and "invalid choice" in err


def test_a_steady_heading_offset_is_a_warning_and_a_true_heading_is_not(tmp_path):
    from clfgmr.data import example_path

    lines = example_path("entry").read_text().splitlines()
    rows = lines[1:400]
    assert read_log([example_path("entry")]).warnings == ()
    magnetic = [",".join([*r.split(",")[:4], f"{(float(r.split(',')[4]) + 35.0) % 360:.2f}"]) for r in rows]
    log = read_log([write(tmp_path, "magnetic.csv", magnetic, header=lines[0])])
    assert len(log.warnings) == 1 and "magnetic.csv" in log.warnings[0]
    offset = int(log.warnings[0].split("steady ")[1].split(" deg")[0])
    assert 25 <= offset <= 45  # 35 deg, plus or minus the drift angle of this stretch
