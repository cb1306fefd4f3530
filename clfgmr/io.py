"""User files: recorded logs (CSV) in; model files (JSON, schema-versioned, hashed) in and out.

No pickle anywhere. Logs: see :func:`read_log` and docs/usage.md.

Model file layout (``schema_version`` 1)::

    {
      "format": "clfgmr-model",
      "schema_version": 1,
      "sha256": "<hex digest of the canonical JSON of 'model'>",
      "model": {
        "n_dims": d, "n_gaussians": K, "n_asym": L, "rho0": ...,
        "scaling": {"position_scale": [d], "time_scale": c},
        "gmm": {"priors": [K], "means": [K][2d], "covariances": [K][2d][2d]},   # internal units
        "clf": {"p0": [d][d], "p_asym": [L][d][d], "mu_asym": [L][d]},           # internal units
        "metadata": {...},
        "fit_result": {...} | null
      }
    }

Loading checks the hash (a tampered or truncated file is refused), every shape, finiteness,
symmetry and positive definiteness, and never imports or evaluates anything named in the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .demos import Scaling
from .gmr import GMMParameters

__all__ = [
    "ModelFileError",
    "save_model",
    "load_model",
    "model_hash",
    "SCHEMA_VERSION",
    "InputError",
    "LogColumns",
    "LogTrack",
    "VesselLog",
    "read_log",
    "write_csv",
    "check_writable",
]

FloatArray = NDArray[np.float64]

SCHEMA_VERSION = 1
FORMAT = "clfgmr-model"


class ModelFileError(ValueError):
    """A model file is missing, unreadable, corrupt, tampered with or invalid."""


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _to_jsonable(value: Any, where: str = "model") -> Any:
    """Plain JSON types; a NaN or inf anywhere is refused (JSON has no such numbers, and writing
    ``null`` instead would change the content silently)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, dict) or hasattr(value, "items"):
        return {str(k): _to_jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"cannot save {where} = {value!r}: model files hold finite numbers only")
    return value


def _content(model: Any) -> dict[str, Any]:
    from dataclasses import asdict

    result = None
    if model.fit_result is not None:
        result = asdict(model.fit_result)
        result["stages"] = [{k: v for k, v in s.items() if k != "history"} for s in result["stages"]]
    return _to_jsonable(
        {
            "n_dims": model.n_dims,
            "n_gaussians": model.n_gaussians,
            "n_asym": model.n_asym,
            "rho0": model.rho0,
            "scaling": {
                "position_scale": model.scaling.position_scale,
                "time_scale": model.scaling.time_scale,
            },
            "gmm": {
                "priors": model.gmm.priors,
                "means": model.gmm.means,
                "covariances": model.gmm.covariances,
            },
            "clf": {"p0": model.p0, "p_asym": model.p_asym, "mu_asym": model.mu_asym},
            "metadata": dict(model.metadata),
            "fit_result": result,
        }
    )


def model_hash(model: Any) -> str:
    """sha256 hex digest of the model's canonical content."""
    return hashlib.sha256(_canonical(_content(model))).hexdigest()


def save_model(model: Any, path: str | os.PathLike[str], *, force: bool = False) -> None:
    """Write ``model`` to ``path`` as JSON; refuse to overwrite unless ``force``.

    The file is written to a temporary name beside ``path`` and renamed, so a crash never leaves
    a half-written model behind.
    """
    target = Path(path)
    if target.exists() and not force:
        raise FileExistsError(f"{target}: already exists (pass force=True / --force to overwrite)")
    content = _content(model)
    doc = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "sha256": hashlib.sha256(_canonical(content)).hexdigest(),
        "model": content,
    }
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def _array(doc: dict[str, Any], key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    if key not in doc:
        raise ModelFileError(f"{where}: missing '{key}'")
    try:
        arr = np.array(doc[key], dtype=float)
    except (TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: '{key}' is not a numeric array") from err
    if arr.size == 0 and math.prod(shape) == 0:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise ModelFileError(f"{where}: '{key}' has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelFileError(f"{where}: '{key}' contains NaN or inf")
    return arr


def load_model(path: str | os.PathLike[str]) -> Any:
    """Read and validate a model file. Raises :class:`ModelFileError` with the reason."""
    from .fit import FitResult
    from .model import GuidanceModel

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ModelFileError(f"{p}: no such model file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ModelFileError(f"{p}: cannot read ({err})") from err
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ModelFileError(f"{p}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{p}: not a clfgmr model file (no \"format\": \"{FORMAT}\")")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ModelFileError(f"{p}: schema_version {version!r} is not supported (this clfgmr reads {SCHEMA_VERSION})")
    content = doc.get("model")
    if not isinstance(content, dict):
        raise ModelFileError(f"{p}: 'model' is missing or not an object")
    digest = hashlib.sha256(_canonical(content)).hexdigest()
    if doc.get("sha256") != digest:
        raise ModelFileError(f"{p}: content hash mismatch: the file was modified or corrupted after it was saved")

    where = str(p)
    try:
        d = int(content["n_dims"])
        k = int(content["n_gaussians"])
        l = int(content["n_asym"])
        rho0 = float(content["rho0"])
        sc = content["scaling"]
        gmm_doc = content["gmm"]
        clf_doc = content["clf"]
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: missing or malformed field {err}") from err
    if d < 1 or k < 1 or l < 0:
        raise ModelFileError(f"{where}: invalid sizes n_dims={d}, n_gaussians={k}, n_asym={l}")
    try:
        scaling = Scaling(_array(sc, "position_scale", (d,), where), float(sc["time_scale"]))
        gmm = GMMParameters(
            _array(gmm_doc, "priors", (k,), where),
            _array(gmm_doc, "means", (k, 2 * d), where),
            _array(gmm_doc, "covariances", (k, 2 * d, 2 * d), where),
        )
        p0 = _array(clf_doc, "p0", (d, d), where)
        p_asym = _array(clf_doc, "p_asym", (l, d, d), where)
        mu_asym = _array(clf_doc, "mu_asym", (l, d), where)
        result_doc = content.get("fit_result")
        result = None
        if result_doc is not None:
            result_doc = dict(result_doc)
            result_doc["stages"] = tuple(result_doc.get("stages", ()))
            result = FitResult(**result_doc)
        metadata = content.get("metadata") or {}
        if not isinstance(metadata, dict):
            raise ModelFileError(f"{where}: 'metadata' must be an object")
        return GuidanceModel(gmm, p0, p_asym, mu_asym, scaling, rho0, metadata, result)
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: invalid model: {err}") from err


# --- recorded logs (CSV) ----------------------------------------------------------------------

#: Fewest samples a demo in a log may have.
MIN_LOG_SAMPLES = 10


class InputError(ValueError):
    """A user's input file is unusable. The message names the file, line/column and the problem."""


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
    lines: NDArray[np.int64]
    t: NDArray[np.float64]
    lat: NDArray[np.float64] | None = None
    lon: NDArray[np.float64] | None = None
    x: NDArray[np.float64] | None = None
    y: NDArray[np.float64] | None = None
    heading_deg: NDArray[np.float64] | None = None

    @property
    def geodetic(self) -> bool:
        return self.lat is not None

    @property
    def n_samples(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class VesselLog:
    """Every track of one or more log files, with the files' sha256 (provenance)."""

    tracks: tuple[LogTrack, ...]
    sources: tuple[tuple[str, str], ...]

    @property
    def geodetic(self) -> bool:
        return self.tracks[0].geodetic

    @property
    def has_heading(self) -> bool:
        return self.tracks[0].heading_deg is not None


def _closest(name: str, options: Sequence[str]) -> str:
    import difflib

    match = difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _read_one(path: Path, columns: LogColumns) -> tuple[list[LogTrack], str]:
    import csv

    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a CSV file")
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})") from err
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror})") from err
    digest = hashlib.sha256(raw).hexdigest()
    rows = list(csv.reader(text.splitlines()))
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(cell.strip() for cell in r)]
    if not numbered:
        raise InputError(f"{path}: the file is empty (a header line and data rows are needed)")
    header_line, header = numbered[0]
    header = [h.strip() for h in header]
    data = numbered[1:]
    if not data:
        raise InputError(f"{path}: line {header_line}: only a header, no data rows")
    index = {h: i for i, h in enumerate(header)}
    if len(index) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise InputError(f"{path}: line {header_line}: column {dup!r} appears twice in the header")

    def need(name: str, role: str) -> int:
        if name not in index:
            raise InputError(f"{path}: line {header_line}: no column {name!r} ({role}){_closest(name, header)}; "
                             f"the header has {', '.join(repr(h) for h in header)}")
        return index[name]

    geodetic = columns.lat in index or columns.lon in index
    metric = columns.x in index or columns.y in index
    if geodetic and metric:
        raise InputError(f"{path}: line {header_line}: both {columns.lat!r}/{columns.lon!r} and "
                         f"{columns.x!r}/{columns.y!r} columns; keep one pair (or rename with the column flags)")
    if not geodetic and not metric:
        hint = _closest(columns.lat, header) or _closest(columns.x, header)
        raise InputError(f"{path}: line {header_line}: no position columns: need {columns.lat!r} and {columns.lon!r} "
                         f"(degrees) or {columns.x!r} and {columns.y!r} (metres){hint}; the header has "
                         f"{', '.join(repr(h) for h in header)}")
    i_t = need(columns.t, "time in seconds")
    if geodetic:
        i_a, i_b = need(columns.lat, "latitude in degrees"), need(columns.lon, "longitude in degrees")
    else:
        i_a, i_b = need(columns.x, "east in metres"), need(columns.y, "north in metres")
    i_h = index.get(columns.heading)
    i_d = index.get(columns.demo)
    numeric = [(i_t, columns.t), (i_a, columns.lat if geodetic else columns.x), (i_b, columns.lon if geodetic else columns.y)]
    if i_h is not None:
        numeric.append((i_h, columns.heading))

    groups: dict[str, list[tuple[int, list[float]]]] = {}
    for line, row in data:
        if len(row) != len(header):
            raise InputError(f"{path}: line {line}: {len(row)} fields, the header has {len(header)}")
        values = []
        for i, name in numeric:
            cell = row[i].strip()
            try:
                value = float(cell)
            except ValueError:
                raise InputError(f"{path}: line {line}, column {name!r}: {cell!r} is not a number") from None
            if not math.isfinite(value):
                raise InputError(f"{path}: line {line}, column {name!r}: {cell!r} is not a finite number")
            values.append(value)
        if geodetic:
            if not -90.0 <= values[1] <= 90.0:
                raise InputError(f"{path}: line {line}, column {columns.lat!r}: latitude {values[1]!r} is outside [-90, 90]")
            if not -180.0 <= values[2] <= 180.0:
                raise InputError(f"{path}: line {line}, column {columns.lon!r}: longitude {values[2]!r} is outside [-180, 180]")
        label = row[i_d].strip() if i_d is not None else path.stem
        if i_d is not None and not label:
            raise InputError(f"{path}: line {line}, column {columns.demo!r}: empty demo label")
        groups.setdefault(label, []).append((line, values))

    tracks = []
    for label, items in groups.items():
        lines = np.array([ln for ln, _ in items], dtype=np.int64)
        arr = np.array([v for _, v in items], dtype=float)
        who = f"{path}: demo {label!r}"
        t = arr[:, 0]
        steps = np.diff(t)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0)) + 1
            what = "repeats" if steps[k - 1] == 0 else "goes backwards from"
            raise InputError(f"{path}: line {lines[k]}, column {columns.t!r}: demo {label!r}: time {t[k]!r} {what} "
                             f"{t[k - 1]!r} (line {lines[k - 1]}); a demo's rows must be in increasing time order")
        if t.size < MIN_LOG_SAMPLES:
            raise InputError(f"{who}: {t.size} samples (lines {lines[0]}-{lines[-1]}); at least {MIN_LOG_SAMPLES} are needed")
        a, b = arr[:, 1], arr[:, 2]
        if geodetic:
            north = (a - a[0]) * 111_320.0
            east = (b - b[0]) * 111_320.0 * math.cos(math.radians(float(a[0])))
        else:
            east, north = a - a[0], b - b[0]
        travel = float(np.max(np.hypot(east, north)))
        if travel < 1.0:
            raise InputError(f"{who}: the position never moves more than {travel:.2f} m from its first sample "
                             f"(lines {lines[0]}-{lines[-1]}): no motion to learn")
        heading = arr[:, 3] if i_h is not None else None
        if heading is not None:
            _check_heading_degrees(path, label, columns.heading, lines, t, east, north, heading)
        kwargs: dict[str, Any] = {"lat": a, "lon": b} if geodetic else {"x": a, "y": b}
        tracks.append(LogTrack(label, str(path), lines, t, heading_deg=heading, **kwargs))
    return tracks, digest


def _check_heading_degrees(path: Path, label: str, column: str, lines: NDArray[np.int64], t: FloatArray,
                           east: FloatArray, north: FloatArray, heading: FloatArray) -> None:
    """Refuse a heading column that holds radians: compare it, read as degrees and as radians,
    with the course over ground where the vessel moves (heading ~ course within the drift angle)."""
    if np.max(np.abs(heading)) > 2 * math.pi + 1e-9:
        return  # values beyond 2 pi cannot be radians of a compass heading
    de, dn = np.gradient(east, t), np.gradient(north, t)
    speed = np.hypot(de, dn)
    moving = speed > max(0.2, 0.3 * float(np.median(speed)))
    if np.count_nonzero(moving) < 5:
        return  # too little motion to compare the heading with a course
    course = np.arctan2(de[moving], dn[moving])  # clockwise from north

    def mismatch(h: FloatArray) -> float:
        return float(np.degrees(np.mean(np.abs(np.angle(np.exp(1j * (h[moving] - course)))))))

    as_degrees, as_radians = mismatch(np.radians(heading)), mismatch(heading)
    if as_radians < 30.0 and as_degrees > 2 * as_radians:
        raise InputError(
            f"{path}: lines {lines[0]}-{lines[-1]}, column {column!r}: demo {label!r}: the heading looks like radians "
            f"(all values within +-2 pi; read as radians it follows the track within {as_radians:.0f} deg on average, "
            f"read as degrees it is off by {as_degrees:.0f} deg); convert it to degrees"
        )


def read_log(paths: Sequence[str | os.PathLike[str]], columns: LogColumns | None = None) -> VesselLog:
    """Read one or more CSV logs (see docs/usage.md for the format) and validate them.

    Raises
    ------
    InputError
        With one line naming the file, the line/column and what is wrong.
    """
    columns = columns or LogColumns()
    if not paths:
        raise InputError("no input file given")
    tracks: list[LogTrack] = []
    sources: list[tuple[str, str]] = []
    seen: dict[str, str] = {}
    for p in paths:
        path = Path(p)
        file_tracks, digest = _read_one(path, columns)
        sources.append((str(path), digest))
        for tr in file_tracks:
            if tracks and tr.geodetic != tracks[0].geodetic:
                kind = "lat/lon" if tr.geodetic else "x/y"
                raise InputError(f"{path}: has {kind} positions but {tracks[0].source} does not; use one kind for all files")
            if tracks and (tr.heading_deg is None) != (tracks[0].heading_deg is None):
                raise InputError(f"{path}: column {columns.heading!r} is present in one file and missing in "
                                 f"{tracks[0].source if tr.heading_deg is None else path}; all files need the same columns")
            if tr.label in seen:
                if seen[tr.label] == tr.source:
                    raise InputError(f"{path}: demo {tr.label!r} appears twice")
                tr = LogTrack(f"{Path(tr.source).stem}/{tr.label}", tr.source, tr.lines, tr.t, tr.lat, tr.lon, tr.x, tr.y,
                              tr.heading_deg)
            seen[tr.label] = tr.source
            tracks.append(tr)
    return VesselLog(tuple(tracks), tuple(sources))


def check_writable(path: str | os.PathLike[str], force: bool) -> Path:
    """Refuse to overwrite an existing output without ``force``; the parent must exist."""
    p = Path(path)
    if p.exists() and not force:
        raise InputError(f"{p}: already exists (use --force to overwrite)")
    if p.is_dir():
        raise InputError(f"{p}: is a directory")
    if not p.parent.exists():
        raise InputError(f"{p}: directory {p.parent} does not exist")
    return p


def write_csv(path: str | os.PathLike[str], header: Sequence[str], rows: Sequence[Sequence[Any]], *, force: bool = False) -> None:
    """Write a CSV atomically (temporary file, then rename); refuse to overwrite unless ``force``."""
    import csv

    target = check_writable(path, force)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
