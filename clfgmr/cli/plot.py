"""``clfgmr plot``: draw the field, control effort, SEA areas, ..."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, TextIO

from .._files import check_writable
from ..errors import InputFileError, UsageError
from ..plot import FIGURE_KINDS, NEEDS_DEMOS, figure, save_figure
from ..vessel import options_for_model, prepare_log, read_log
from ._common import EXIT_OK, columns, load, parents

__all__ = ["add", "run"]


def add(sub: Any) -> None:
    p = sub.add_parser("plot", help="draw the field, control effort, SEA areas, ...",
                       parents=[parents["force"], parents["quiet"], parents["columns"], parents["signature"]])
    p.add_argument("model", help="model file (JSON)")
    p.add_argument("--demos", nargs="+", default=None, help="CSV log file(s) to draw with the field")
    p.add_argument("--kind", choices=FIGURE_KINDS, default="overview", help="which figure (default: overview)")
    p.add_argument("-o", "--output", required=True, help="figure file (.png, .svg or .pdf)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    check_writable(args.output, args.force)
    if Path(args.output).suffix.lower() not in (".png", ".svg", ".pdf"):
        raise UsageError(f"{args.output}: use a .png, .svg or .pdf file name")
    if args.kind in NEEDS_DEMOS and not args.demos:
        raise UsageError(f"the {args.kind!r} figure needs demonstrations (--demos)")
    model = load(args)
    demos = None
    if args.demos:
        demos = prepare_log(read_log(args.demos, columns(args)), options_for_model(model)).demos
    try:
        fig = figure(args.kind, model, demos)
    except ValueError as e:
        raise InputFileError(str(e)) from e
    save_figure(fig, args.output, force=args.force)
    if not args.quiet:
        out.write(f"figure written to {args.output}\n")
    return EXIT_OK
