"""What every subcommand shares: the parser class, parent parsers for the shared flags, value
parsing, the live fit progress line, and the one place that maps error kinds to exit codes."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import Any, NoReturn, TextIO

from ..errors import ClfgmrError, FitError, OutputExistsError, UsageError
from ..fit import FitProgress
from ..model import GuidanceModel
from ..modelfile import load_model, read_key
from ..vessel import LogColumns

__all__ = ["EXIT_OK", "EXIT_INPUT", "EXIT_SOLVER", "Parser", "parents", "numbers", "interval", "columns",
           "optional", "Progress", "exit_code", "error_message", "load", "key_from", "KEY_ENV"]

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


def _columns_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("column names of the CSV logs")
    defaults = LogColumns()
    for name, helptext in (
        ("demo", "demo label (optional: without it, each file is one demo)"),
        ("t", "time in seconds"),
        ("lat", "latitude, degrees"),
        ("lon", "longitude, degrees"),
        ("x", "east, metres (instead of lat/lon)"),
        ("y", "north, metres"),
        ("heading", "true heading, degrees clockwise from north (optional)"),
    ):
        default = getattr(defaults, name)
        g.add_argument(f"--col-{name}", default=default, metavar="NAME", help=f"{helptext} (default: {default})")
    return p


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


#: Parent parsers of the shared flags (``argparse``'s ``parents=``).
parents = {
    "signature": _signature_parser(),
    "force": _flag_parser(("--force", "overwrite existing output files")),
    "quiet": _flag_parser(("--quiet", "print nothing but errors")),
    "json": _flag_parser(("--json", "print the result as JSON on stdout")),
    "columns": _columns_parser(),
}


def columns(args: argparse.Namespace) -> LogColumns:
    """The column mapping given by the ``--col-*`` flags."""
    return LogColumns(demo=args.col_demo, t=args.col_t, lat=args.col_lat, lon=args.col_lon, x=args.col_x,
                      y=args.col_y, heading=args.col_heading)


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


class Progress:
    """Live fit progress on a terminal (one rewritten line); a line every 10 s otherwise."""

    def __init__(self, stream: TextIO, enabled: bool) -> None:
        self.stream, self.enabled = stream, enabled
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.last = -math.inf
        self.dirty = False

    def __call__(self, p: FitProgress) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty and now - self.last >= 0.1:
            self.stream.write(f"\r  fitting: {p.stage:<16s} iteration {p.iteration:4d}  J = {p.objective:<11.5g} {p.elapsed:6.1f} s ")
            self.stream.flush()
            self.last, self.dirty = now, True
        elif not self.tty and now - self.last >= 10.0:
            self.stream.write(f"  fitting: {p.stage} iteration {p.iteration}, J = {p.objective:.5g}, {p.elapsed:.1f} s\n")
            self.stream.flush()
            self.last = now

    def done(self) -> None:
        if self.dirty:
            self.stream.write("\n")
            self.stream.flush()
            self.dirty = False
