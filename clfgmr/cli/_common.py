"""What every subcommand shares: the parser class, parent parsers for the shared flags, value
parsing, and the one place that maps error kinds to exit codes."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

from ..demos import Demonstrations
from ..errors import ClfgmrError, FitError, InputFileError, OutputExistsError, UsageError
from ..model import GuidanceModel
from ..modelfile import load_model, read_key
from ..vessel import DEFAULT_BEAM_M, DEFAULT_MARGIN_M, LogColumns, check_zones, default_clearance, local_frame, model_columns, read_no_go
from ..zones import NoGoZones

__all__ = ["EXIT_OK", "EXIT_INPUT", "EXIT_SOLVER", "Parser", "parents", "numbers", "interval", "log_columns",
           "optional", "exit_code", "error_message", "load", "key_from", "KEY_ENV",
           "unit_slug", "rounded", "dumps", "scheduler_of", "require_dask", "SCHEDULER_ENV", "zones_of", "no_go_clearance"]

EXIT_OK, EXIT_INPUT, EXIT_SOLVER = 0, 2, 3


def exit_code(err: ClfgmrError) -> int:
    """The exit code of an error kind: 3 for a solver failure, 2 for everything else (bad input
    or usage; nothing was written)."""
    return EXIT_SOLVER if isinstance(err, FitError) else EXIT_INPUT


def error_message(command: str, err: ClfgmrError) -> str:
    """The one line printed on stderr for ``err`` (the CLI names its own flags here)."""
    if isinstance(err, FitError):
        return f"clfgmr {command}: solver failure ({err.status}): {err}"
    if isinstance(err, OutputExistsError):
        return f"clfgmr {command}: error: {err.reason} (use --force to overwrite)"
    return f"clfgmr {command}: error: {err}"


class Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and the usage line for its own errors."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message}\n")


def _flag_parser(*flags: tuple[str, str]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    for name, helptext in flags:
        p.add_argument(name, action="store_true", help=helptext)
    return p


_COLUMN_ROLES = (
    ("demo", "demo label (optional: without it, each file is one demo)"),
    ("t", "time in seconds"),
    ("lat", "latitude, degrees"),
    ("lon", "longitude, degrees"),
    ("x", "east, metres (instead of lat/lon)"),
    ("y", "north, metres"),
    ("heading", "true heading, degrees clockwise from north (optional)"),
)


def _columns_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("column names of the CSV logs (default: the mapping the model was fitted with, "
                             "else the names below)")
    g.add_argument("--columns", metavar="FILE", default=None,
                   help='JSON file mapping roles to column names, e.g. {"lat": "Latitude", "t": "time_s"}')
    defaults = LogColumns()
    for name, helptext in _COLUMN_ROLES:
        g.add_argument(f"--col-{name}", default=None, metavar="NAME", help=f"{helptext} (default: {getattr(defaults, name)})")
    return p


def _columns_file(path: str) -> dict[str, str]:
    roles = [r for r, _ in _COLUMN_ROLES]
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputFileError(f"{path}: cannot read the column mapping ({e})") from e
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputFileError(f"{path}: line {e.lineno}, column {e.colno}: not valid JSON ({e.msg})") from e
    if not isinstance(doc, dict):
        raise InputFileError(f"{path}: a column mapping is a JSON object of role: column name ({', '.join(roles)})")
    for k, v in doc.items():
        if k not in roles:
            raise InputFileError(f"{path}: unknown role {k!r}; the roles are {', '.join(roles)}")
        if not (isinstance(v, str) and v.strip()):
            raise InputFileError(f"{path}: role {k!r}: the column name must be a non-empty string, got {v!r:.60}")
    return {k: v.strip() for k, v in doc.items()}


def log_columns(args: argparse.Namespace, model: GuidanceModel | None = None) -> LogColumns:
    """The column mapping of a command: its ``--col-*`` flags over its ``--columns FILE`` over the
    mapping stored in ``model`` (the one it was fitted with) over the defaults."""
    base = model_columns(model) if model is not None else None
    values = dataclasses.asdict(base or LogColumns())
    if getattr(args, "columns", None):
        values.update(_columns_file(args.columns))
    for role, _ in _COLUMN_ROLES:
        flag = getattr(args, f"col_{role}", None)
        if flag is not None:
            values[role] = flag
    return LogColumns(**values)


#: Environment variable naming the signing key file (instead of ``--key-file``).
KEY_ENV = "CLFGMR_KEY_FILE"


def _signature_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("model signature")
    g.add_argument("--key-file", metavar="FILE", default=None,
                   help=f"secret key to verify the model file's HMAC-SHA256 signature with (default: ${KEY_ENV})")
    g.add_argument("--require-signature", action="store_true",
                   help="refuse a model file that is not signed with the key")
    return p


def key_from(args: argparse.Namespace) -> bytes | None:
    """The signing key of ``--key-file`` (or the file named by ``$CLFGMR_KEY_FILE``), or None."""
    path = getattr(args, "key_file", None) or os.environ.get(KEY_ENV) or None
    return None if path is None else read_key(path)


def load(args: argparse.Namespace) -> GuidanceModel:
    """``args.model`` loaded, its signature verified as the signature flags ask."""
    key = key_from(args)
    required = bool(getattr(args, "require_signature", False))
    if required and key is None:
        raise UsageError(f"--require-signature needs a key: --key-file FILE or ${KEY_ENV}")
    return load_model(args.model, key=key, require_signature=required)


#: Environment variable Dask itself reads for the scheduler's address (``tcp://HOST:PORT``).
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"


def scheduler_of(args: argparse.Namespace) -> str:
    """Where a command's fits run: ``--scheduler``, else ``$DASK_SCHEDULER_ADDRESS``, else
    ``"local"`` (a LocalCluster of one process per core)."""
    value = getattr(args, "scheduler", None) or os.environ.get(SCHEDULER_ENV) or "local"
    value = value.strip()
    if value not in ("local", "serial") and "://" not in value:
        raise UsageError(f"--scheduler: {value!r} is not 'local', 'serial' or an address such as tcp://HOST:8786")
    return value


def require_dask(scheduler: str, what: str) -> None:
    """A clear error, before any work, when ``scheduler`` needs Dask and it is not installed."""
    if scheduler == "serial":
        return
    import importlib.util  # standard library; only this check needs it

    if importlib.util.find_spec("distributed") is None:
        raise UsageError(f"{what} runs its fits on Dask, which is not installed: pip install 'clfgmr[sweep]' "
                         "(or --scheduler serial to run them one after the other in this process)")


def _no_go_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("no-go zones (land, breakwaters: drawn, and rollouts that enter them reported)")
    g.add_argument("--no-go", metavar="FILE", default=None,
                   help="GeoJSON (lon/lat Polygons/MultiPolygons, holes allowed) or CSV (zone,lat,lon[,ring]) of areas "
                        "the boat must keep out of")
    g.add_argument("--beam", metavar="METRES", type=float, default=None,
                   help=f"the boat's beam: the clearance is half of it plus {DEFAULT_MARGIN_M:g} m (default {DEFAULT_BEAM_M:g} m)")
    g.add_argument("--clearance", metavar="METRES", type=float, default=None,
                   help="how far to keep from the zones, instead of the one --beam gives "
                        f"(default {default_clearance():g} m); near the berth only the zones themselves count")
    return p


def no_go_clearance(args: argparse.Namespace) -> float | None:
    """The clearance ``--clearance`` or ``--beam`` give (None: the default)."""
    if args.clearance is not None and args.beam is not None:
        raise UsageError("give --clearance or --beam, not both")
    try:
        return args.clearance if args.clearance is not None else (
            default_clearance(args.beam) if args.beam is not None else None)
    except ValueError as e:
        raise UsageError(f"--beam: {e}") from e


def zones_of(args: argparse.Namespace, model: GuidanceModel, demos: Demonstrations | None = None) -> tuple[NoGoZones | None, list[str]]:
    """The zones of ``--no-go`` in the model's frame, else the ones the model keeps out of (None
    if neither), and the warnings of checking them against ``demos`` (a zone containing the
    berth is an error; demonstrations that enter a zone or its clearance are warnings: these may
    be rollouts)."""
    path = getattr(args, "no_go", None)
    if path is None:
        if getattr(args, "clearance", None) is not None or getattr(args, "beam", None) is not None:
            raise UsageError("--clearance and --beam need --no-go FILE")
        zones = NoGoZones.of_model(model)
        return zones, []
    if model.state.plane is None:
        raise UsageError(f"--no-go needs a model with an east/north plane; a {model.state.kind!r} state has none")
    clearance = no_go_clearance(args)
    frame = local_frame(model)
    zones = read_no_go(path, frame, clearance=clearance)
    warnings: list[str] = []
    if demos is not None and frame is not None:
        warnings = check_zones(zones, demos, frame, model.state.plane, strict=False)
    return zones, warnings


#: Parent parsers of the shared flags (``argparse``'s ``parents=``).
parents = {
    "no_go": _no_go_parser(),
    "signature": _signature_parser(),
    "force": _flag_parser(("--force", "overwrite existing output files")),
    "quiet": _flag_parser(("--quiet", "print nothing but errors")),
    "json": _flag_parser(("--json", "print the result as JSON on stdout")),
    "columns": _columns_parser(),
}


def numbers(text: str, n_min: int, n_max: int, what: str) -> tuple[float, ...]:
    """``"a,b[,c]"`` -> finite numbers, between ``n_min`` and ``n_max`` of them."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{what}: {text!r} is not {n_min} to {n_max} comma-separated numbers") from None
    if not n_min <= len(values) <= n_max or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{what}: {text!r} must be {n_min}" + (f" or {n_max}" if n_max != n_min else "")
                         + " finite comma-separated numbers")
    return values


def interval(text: str, what: str) -> tuple[float, float]:
    """``"T0:T1"`` -> (T0, T1) with 0 <= T0 < T1."""
    parts = text.split(":")
    try:
        t0, t1 = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{what}: {text!r} is not T0:T1 (seconds)") from None
    if not (0 <= t0 < t1):
        raise UsageError(f"{what}: need 0 <= T0 < T1, got {text!r}")
    return t0, t1


def optional(**values: Any) -> dict[str, Any]:
    """The keyword arguments that were given (None = not given: the library default applies)."""
    return {k: v for k, v in values.items() if v is not None}


def unit_slug(unit: str | None) -> str:
    """The suffix a JSON key gets for a unit: ``m`` -> ``m``, ``m/s`` -> ``mps``, ``rad/s`` -> ``radps``."""
    if not unit:
        return "units"
    return unit.replace("/", "p").replace("²", "2").replace(" ", "")


def rounded(value: Any, digits: int = 10, *, angle: bool = False) -> Any:
    """A JSON-able copy of ``value`` with floats kept to ``digits`` significant digits: float
    noise such as ``0.09999999999999432`` goes, projected coordinates keep their millimetres.
    Latitudes and longitudes (keys ``lat``, ``lon``, ``..._latlon`` and the like, lists under
    them too) keep 9 decimals (0.1 mm); integers, strings and hashes are untouched; non-finite
    floats become None."""
    if isinstance(value, dict):
        return {k: rounded(v, digits, angle=_angle_key(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits, angle=angle) for v in value]
    if isinstance(value, float):
        if not math.isfinite(value):
            return None
        return round(value, 9) if angle else float(f"{value:.{digits}g}")
    return value


def _angle_key(key: Any) -> bool:
    if not isinstance(key, str):
        return False
    k = key.lower()
    return k in ("lat", "lon", "latitude", "longitude") or k.endswith(("_lat", "_lon", "latlon")) or \
        k.startswith(("lat_", "lon_"))


def dumps(value: Any) -> str:
    """The JSON every command prints or writes: rounded (see :func:`rounded`), strict (no NaN)."""
    return json.dumps(rounded(value), indent=1, allow_nan=False)
