"""The ``clfgmr`` command line: fit, sweep, simulate, evaluate, check, plot, export-c, sign, demo.

``main(argv=None) -> int``; each subcommand (one module each) parses its arguments and calls the
library. Exit codes (mapped from the error kinds in :mod:`._common`): 0 success, 2 bad input or
usage (one line on stderr naming the file/line/column, no traceback, nothing written), 3 solver
failure, 4 a failed check (``clfgmr check``), 130 interrupted, 141 a closed pipe.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from typing import TextIO

from .._version import __version__
from ..errors import ClfgmrError
from . import check, demo, evaluate, export_c, fit, plot, sign, simulate, sweep
from ._common import EXIT_INPUT, EXIT_OK, EXIT_SOLVER, Parser, error_message, exit_code

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_INPUT", "EXIT_SOLVER"]

_COMMANDS = (fit, sweep, simulate, evaluate, check, plot, export_c, sign, demo)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="clfgmr", description="Learn provably convergent guidance laws from recorded maneuvers.")
    parser.add_argument("--version", action="version", version=f"clfgmr {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in _COMMANDS:
        command.add(sub)
    return parser


def main(argv: Sequence[str] | None = None, *, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 2 bad input/usage, 3 solver failure)."""
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    parser = build_parser()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help, --version, or a usage error (already printed)
        return int(exit_.code or 0)
    try:
        return int(args.run(args, out, err))
    except ClfgmrError as e:
        err.write(error_message(args.command, e) + "\n")
        return exit_code(e)
    except KeyboardInterrupt:
        err.write(f"clfgmr {args.command}: interrupted\n")
        return 130
    except BrokenPipeError:  # the reader went away (clfgmr ... | head): stop quietly, as Unix tools do
        with contextlib.suppress(OSError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return 141
