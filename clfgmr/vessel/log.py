"""Recorded vessel logs (CSV) in: validated tracks, in the file's own units.

See docs/usage.md for the format. Every problem is an :class:`~clfgmr.errors.InputFileError`
whose one-line message names the file, the line/column and what is wrong.
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._typing import FloatArray, IntArray
from ..errors import InputFileError

__all__ = ["LogColumns", "LogLimits", "LogTrack", "VesselLog", "read_log", "MIN_LOG_SAMPLES", "InputFileError"]


#: Fewest samples a demo in a log may have (read, and after resampling).
MIN_LOG_SAMPLES = 10


@dataclass(frozen=True)
class LogLimits:
    """Sanity limits of a log, checked before (or while) reading it; each is overridable.

    The defaults take a day of 10 Hz logging with room to spare (864 000 rows, ~43 MB, read in
    ~8 s with ~1 GB of memory here) and
    refuse what no GNSS box writes: ``max_bytes`` per file, ``max_rows`` per file,
    ``max_line`` characters per line, ``max_field`` characters per field, ``max_abs_time``
    seconds (Unix times of this century are ~2e9), ``max_abs_xy`` metres for x/y logs (UTM
    northings are below 1e7), ``max_gap`` seconds between consecutive samples of one demo
    (interpolating across a longer gap would invent the track).
    """

    max_bytes: int = 128 * 2**20
    max_rows: int = 2_000_000
    max_line: int = 4096
    max_field: int = 256
    max_abs_time: float = 1e10
    max_abs_xy: float = 2e7
    max_gap: float = 300.0


@dataclass(frozen=True)
class LogColumns:
    """Column names of a recorded log (each overridable from the command line)."""

    demo: str = "demo"
    t: str = "t"
    lat: str = "lat"
    lon: str = "lon"
    x: str = "x"
    y: str = "y"
    heading: str = "heading_deg"


@dataclass(frozen=True)
class LogTrack:
    """One demonstration as read from a log, in the file's units.

    ``lines`` are the file line numbers (the header is line 1) of each sample, for messages.
    Exactly one of (lat, lon) and (x, y) is set; ``heading_deg`` is optional.
    """

    label: str
    source: str
    lines: IntArray
    t: FloatArray
    lat: FloatArray | None = None
    lon: FloatArray | None = None
    x: FloatArray | None = None
    y: FloatArray | None = None
    heading_deg: FloatArray | None = None

    @property
    def geodetic(self) -> bool:
        return self.lat is not None

    @property
    def n_samples(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class VesselLog:
    """Every track of one or more log files, with the files' sha256 (provenance) and warnings
    about likely unit mistakes that are not errors (e.g. a steady heading offset)."""

    tracks: tuple[LogTrack, ...]
    sources: tuple[tuple[str, str], ...]
    warnings: tuple[str, ...] = ()
    columns: LogColumns = field(default_factory=lambda: LogColumns())

    @property
    def geodetic(self) -> bool:
        return self.tracks[0].geodetic

    @property
    def has_heading(self) -> bool:
        return self.tracks[0].heading_deg is not None


def _closest(name: str, options: Sequence[str]) -> str:
    low = name.lower()
    # a header that starts with the name ('Latitude' for 'lat') first, then a close spelling
    starts = [o for o in options if o.lower() != low and o.lower().startswith(low)] if len(low) >= 3 else []
    match = starts or difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _read_one(path: Path, columns: LogColumns, limits: LogLimits) -> tuple[list[LogTrack], str, list[str]]:
    if not path.exists():
        raise InputFileError(f"{path}: no such file")
    if path.is_dir():
        raise InputFileError(f"{path}: is a directory, not a CSV file")
    try:
        size = path.stat().st_size
        if size > limits.max_bytes:
            raise InputFileError(f"{path}: {size} bytes, more than the {limits.max_bytes} a log may have "
                                 f"(LogLimits.max_bytes)")
        raw = path.read_bytes()
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputFileError(f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})") from err
    except OSError as err:
        raise InputFileError(f"{path}: cannot read ({err.strerror})") from err
    digest = hashlib.sha256(raw).hexdigest()
    text_lines = text.splitlines()
    if len(text_lines) > limits.max_rows + 1:
        raise InputFileError(f"{path}: {len(text_lines)} lines, more than the {limits.max_rows} rows a log may have "
                             f"(LogLimits.max_rows)")
    long = next((i for i, ln in enumerate(text_lines) if len(ln) > limits.max_line), None)
    if long is not None:
        raise InputFileError(f"{path}: line {long + 1}: {len(text_lines[long])} characters, more than the "
                             f"{limits.max_line} a log line may have (LogLimits.max_line)")
    if "\x00" in text:
        line = text[: text.index("\x00")].count("\n") + 1
        raise InputFileError(f"{path}: line {line}: a NUL character (binary data in a text log)")
    reader = csv.reader(text_lines)
    try:
        rows = list(reader)
    except csv.Error as err:
        raise InputFileError(f"{path}: line {reader.line_num}: not valid CSV ({err})") from err
    numbered = [(i + 1, r) for i, r in enumerate(rows) if "".join(r).strip()]
    if not numbered:
        raise InputFileError(f"{path}: the file is empty (a header line and data rows are needed)")
    header_line, header = numbered[0]
    header = [h.strip() for h in header]
    data = numbered[1:]
    if not data:
        raise InputFileError(f"{path}: line {header_line}: only a header, no data rows")
    index = {h: i for i, h in enumerate(header)}
    if len(index) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise InputFileError(f"{path}: line {header_line}: column {dup!r} appears twice in the header")

    def need(name: str, role: str, key: str) -> int:
        if name not in index:
            raise InputFileError(f"{path}: line {header_line}: no column {name!r} ({role}){_closest(name, header)}; "
                                 f"the header has {', '.join(repr(h) for h in header)} (name the column with "
                                 f"--col-{key} or --columns FILE; LogColumns({key}=...) in Python)")
        return index[name]

    geodetic = columns.lat in index or columns.lon in index
    metric = columns.x in index or columns.y in index
    if geodetic and metric:
        raise InputFileError(f"{path}: line {header_line}: both {columns.lat!r}/{columns.lon!r} and "
                         f"{columns.x!r}/{columns.y!r} columns; keep one pair "
                             f"(or name the ones to use with --col-lat/--col-lon or --col-x/--col-y)")
    if not geodetic and not metric:
        hint = _closest(columns.lat, header) or _closest(columns.x, header)
        raise InputFileError(f"{path}: line {header_line}: no position columns: need {columns.lat!r} and {columns.lon!r} "
                             f"(degrees; --col-lat/--col-lon) or {columns.x!r} and {columns.y!r} (metres; --col-x/--col-y)"
                             f"{hint}; the header has {', '.join(repr(h) for h in header)} (--columns FILE names them all)")
    i_t = need(columns.t, "time in seconds", "t")
    if geodetic:
        i_a, i_b = need(columns.lat, "latitude in degrees", "lat"), need(columns.lon, "longitude in degrees", "lon")
    else:
        i_a, i_b = need(columns.x, "east in metres", "x"), need(columns.y, "north in metres", "y")
    i_h = index.get(columns.heading)
    i_d = index.get(columns.demo)
    numeric = [(i_t, columns.t), (i_a, columns.lat if geodetic else columns.x), (i_b, columns.lon if geodetic else columns.y)]
    if i_h is not None:
        numeric.append((i_h, columns.heading))

    for line, row in [(header_line, header), *data]:
        if max(map(len, row), default=0) > limits.max_field:
            wide = next(j for j, cell in enumerate(row) if len(cell) > limits.max_field)
            raise InputFileError(f"{path}: line {line}, field {wide + 1}: {len(row[wide])} characters, more than the "
                                 f"{limits.max_field} a field may have (LogLimits.max_field)")
    bad = next(((line, row) for line, row in data if len(row) != len(header)), None)
    if bad is not None:
        raise InputFileError(f"{path}: line {bad[0]}: {len(bad[1])} fields, the header has {len(header)}")
    line_of = np.array([line for line, _ in data], dtype=np.int64)
    try:  # all cells at once (numpy parses like float(): surrounding blanks allowed)
        values = np.array([[row[i] for i, _ in numeric] for _, row in data], dtype=float)
    except ValueError:  # find the first bad cell, row by row, to name it
        for line, row in data:
            for i, name in numeric:
                cell = row[i].strip()
                try:
                    float(cell)
                except ValueError:
                    raise InputFileError(f"{path}: line {line}, column {name!r}: {cell!r} is not a number") from None
        raise InputFileError(f"{path}: a cell of the columns {', '.join(repr(n) for _, n in numeric)} is not a number") from None
    names = [name for _, name in numeric]

    def first(mask: Any) -> int | None:
        hit = np.flatnonzero(mask)
        return int(hit[0]) if hit.size else None

    nonfinite = ~np.isfinite(values)
    k = first(nonfinite.any(axis=1))
    if k is not None:
        j = int(np.argmax(nonfinite[k]))
        raise InputFileError(f"{path}: line {line_of[k]}, column {names[j]!r}: {data[k][1][numeric[j][0]].strip()!r} "
                             f"is not a finite number")
    k = first(np.abs(values[:, 0]) > limits.max_abs_time)
    if k is not None:
        raise InputFileError(f"{path}: line {line_of[k]}, column {columns.t!r}: time {values[k, 0]:g} s is beyond "
                             f"+-{limits.max_abs_time:g} s (LogLimits.max_abs_time)")
    if not geodetic:
        far = np.abs(values[:, 1:3]) > limits.max_abs_xy
        k = first(far.any(axis=1))
        if k is not None:
            j = 1 + int(np.argmax(far[k]))
            raise InputFileError(f"{path}: line {line_of[k]}, column {names[j]!r}: {values[k, j]:g} m is beyond "
                                 f"+-{limits.max_abs_xy:g} m (LogLimits.max_abs_xy): not a position in metres")
    else:
        k = first(~((values[:, 1] >= -90.0) & (values[:, 1] <= 90.0)))
        if k is not None:
            raise InputFileError(f"{path}: line {line_of[k]}, column {columns.lat!r}: latitude {float(values[k, 1])!r} is "
                                 f"outside [-90, 90]")
        k = first(~((values[:, 2] >= -180.0) & (values[:, 2] <= 180.0)))
        if k is not None:
            raise InputFileError(f"{path}: line {line_of[k]}, column {columns.lon!r}: longitude {float(values[k, 2])!r} is "
                                 f"outside [-180, 180]")
    rows_of: dict[str, list[int]] = {}
    if i_d is None:
        rows_of[path.stem] = list(range(len(data)))
    else:
        for n, (line, row) in enumerate(data):
            label = row[i_d].strip()
            if not label:
                raise InputFileError(f"{path}: line {line}, column {columns.demo!r}: empty demo label")
            rows_of.setdefault(label, []).append(n)
    groups = {label: (line_of[idx], values[idx]) for label, idx in ((lab, np.array(ix)) for lab, ix in rows_of.items())}

    tracks = []
    notes: list[str] = []
    for label, (lines, arr) in groups.items():
        who = f"{path}: demo {label!r}"
        t = arr[:, 0]
        steps = np.diff(t)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0)) + 1
            what = "repeats" if steps[k - 1] == 0 else "goes backwards from"
            raise InputFileError(f"{path}: line {lines[k]}, column {columns.t!r}: demo {label!r}: time {float(t[k])!r} "
                                 f"{what} {float(t[k - 1])!r} (line {lines[k - 1]}); a demo's rows must be in "
                                 f"increasing time order")
        if steps.size and float(np.max(steps)) > limits.max_gap:
            k = int(np.argmax(steps)) + 1
            raise InputFileError(f"{path}: lines {lines[k - 1]}-{lines[k]}, column {columns.t!r}: demo {label!r}: a gap of "
                                 f"{float(steps[k - 1]):g} s between samples, more than {limits.max_gap:g} s "
                                 f"(LogLimits.max_gap); split the demo there or fill the gap")
        if t.size < MIN_LOG_SAMPLES:
            raise InputFileError(f"{who}: {t.size} samples (lines {lines[0]}-{lines[-1]}); at least {MIN_LOG_SAMPLES} are needed")
        a, b = arr[:, 1], arr[:, 2]
        if geodetic:
            north = (a - a[0]) * 111_320.0
            east = (b - b[0]) * 111_320.0 * math.cos(math.radians(float(a[0])))
        else:
            east, north = a - a[0], b - b[0]
        travel = float(np.max(np.hypot(east, north)))
        if travel < 1.0:
            raise InputFileError(f"{who}: the position never moves more than {travel:.2f} m from its first sample "
                             f"(lines {lines[0]}-{lines[-1]}): no motion to learn")
        heading = arr[:, 3] if i_h is not None else None
        if heading is not None:
            note = _check_heading_degrees(path, label, columns.heading, lines, t, east, north, heading, geodetic)
            if note is not None:
                notes.append(note)
        kwargs: dict[str, Any] = {"lat": a, "lon": b} if geodetic else {"x": a, "y": b}
        tracks.append(LogTrack(label, str(path), lines, t, heading_deg=heading, **kwargs))
    return tracks, digest, notes


def _check_heading_degrees(path: Path, label: str, column: str, lines: IntArray, t: FloatArray,
                           east: FloatArray, north: FloatArray, heading: FloatArray, geodetic: bool) -> str | None:
    """Compare the heading column with the course over ground where the vessel moves (a heading
    follows the course within the drift angle) to catch unit mistakes: refuse a heading in
    radians and (lat/lon logs) swapped latitude and longitude columns; return a warning for a
    heading off the course by a steady offset (magnetic instead of true, a mounting offset)."""
    # course over ground from the displacement over ~3 s (GNSS noise makes a sample-to-sample
    # course meaningless at 10 Hz), compared with the heading at the middle of each span
    lag = max(1, int(round(3.0 / max(float(np.median(np.diff(t))), 1e-9))))
    if t.size <= lag + 5:
        return None
    de, dn, dt = east[lag:] - east[:-lag], north[lag:] - north[:-lag], t[lag:] - t[:-lag]
    speed = np.hypot(de, dn) / dt
    fast = speed > max(0.2, 0.3 * float(np.median(speed)))
    if np.count_nonzero(fast) < 5:
        return None  # too little motion to compare the heading with a course
    middle = (np.arange(t.size - lag) + lag // 2)[fast]
    course = np.arctan2(de[fast], dn[fast])  # clockwise from north
    swapped_course = np.arctan2(dn[fast], de[fast])  # the course if the position columns are swapped
    where = f"{path}: lines {lines[0]}-{lines[-1]}, column {column!r}: demo {label!r}"

    def mismatch(h: FloatArray, c: FloatArray = course) -> float:
        return float(np.degrees(np.mean(np.abs(np.angle(np.exp(1j * (h[middle] - c)))))))

    as_degrees = mismatch(np.radians(heading))
    if np.max(np.abs(heading)) <= 2 * math.pi + 1e-9:  # beyond 2 pi the values cannot be radians
        as_radians = mismatch(heading)
        if as_radians < 30.0 and as_degrees > 2 * as_radians:
            raise InputFileError(
                f"{where}: the heading looks like radians (all values within +-2 pi; read as radians it follows the "
                f"track within {as_radians:.0f} deg on average, read as degrees it is off by {as_degrees:.0f} deg); "
                "convert it to degrees")
    if geodetic:
        # exchanging east and north mirrors the course (c -> 90 deg - c): the heading then turns
        # against the course. Only a track that turns tells a mirror from an offset.
        turn_course = np.unwrap(course)
        turn_heading = np.unwrap(np.radians(heading[middle]))
        if np.ptp(turn_course) > math.radians(30.0) and np.std(turn_heading) > 0:
            r = float(np.corrcoef(turn_course, turn_heading)[0, 1])
            as_swapped = mismatch(np.radians(heading), swapped_course)
            if r < -0.8 and as_swapped < 30.0:
                raise InputFileError(
                    f"{where}: latitude and longitude look swapped (the heading turns against the course over "
                    f"ground, correlation {r:.2f}; with the columns exchanged it follows the track within "
                    f"{as_swapped:.0f} deg); check which column is which (--col-lat, --col-lon)")
    diff = np.exp(1j * (np.radians(heading[middle]) - course))
    offset, spread = float(np.degrees(np.angle(diff.mean()))), float(np.abs(diff.mean()))
    if abs(offset) > 20.0 and spread > 0.9:  # a steady offset, not a drift angle that varies along the track
        return (f"{where}: the heading differs from the course over ground by a steady {offset:+.0f} deg on "
                "average (a magnetic heading, or a compass mounting offset?); the heading must be true, degrees "
                "clockwise from north")
    return None


def read_log(paths: Sequence[str | os.PathLike[str]], columns: LogColumns | None = None,
             limits: LogLimits | None = None) -> VesselLog:
    """Read one or more CSV logs (see docs/usage.md for the format) and validate them against
    ``limits`` (:class:`LogLimits`, defaults that take a day of 10 Hz logging).

    Raises
    ------
    InputFileError
        With one line naming the file, the line/column and what is wrong.
    """
    columns = columns or LogColumns()
    limits = limits or LogLimits()
    if not paths:
        raise InputFileError("no input file given")
    tracks: list[LogTrack] = []
    sources: list[tuple[str, str]] = []
    notes: list[str] = []
    seen: dict[str, str] = {}
    for p in paths:
        path = Path(p)
        file_tracks, digest, file_notes = _read_one(path, columns, limits)
        notes += file_notes
        sources.append((str(path), digest))
        for tr in file_tracks:
            if tracks and tr.geodetic != tracks[0].geodetic:
                kind = "lat/lon" if tr.geodetic else "x/y"
                raise InputFileError(f"{path}: has {kind} positions but {tracks[0].source} does not; use one kind for all files")
            if tracks and (tr.heading_deg is None) != (tracks[0].heading_deg is None):
                raise InputFileError(f"{path}: column {columns.heading!r} is present in one file and missing in "
                                 f"{tracks[0].source if tr.heading_deg is None else path}; all files need the same columns")
            if tr.label in seen:
                if seen[tr.label] == tr.source:
                    raise InputFileError(f"{path}: demo {tr.label!r} appears twice")
                tr = LogTrack(f"{Path(tr.source).stem}/{tr.label}", tr.source, tr.lines, tr.t, tr.lat, tr.lon, tr.x, tr.y,
                              tr.heading_deg)
            seen[tr.label] = tr.source
            tracks.append(tr)
    return VesselLog(tuple(tracks), tuple(sources), tuple(notes), columns)
