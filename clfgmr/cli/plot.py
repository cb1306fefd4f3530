"""``clfgmr plot``: draw the field, control effort, SEA areas, ..."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, TextIO

from .._files import check_writable
from ..errors import InputFileError, UsageError
from ..plot import FIGURE_KINDS, NEEDS_DEMOS, figure, save_figure
from ..vessel import options_for_model, prepare_log, read_log
from ._common import EXIT_OK, load, log_columns, parents, zones_of
from ._progress import Reporter

__all__ = ["add", "run"]


def add(sub: Any) -> None:
    p = sub.add_parser("plot", help="draw the field, control effort, SEA areas, ...",
                       parents=[parents["force"], parents["quiet"], parents["columns"], parents["signature"], parents["no_go"]])
    p.add_argument("model", help="model file (JSON) written by clfgmr fit")
    p.add_argument("--demos", nargs="+", default=None,
                   help="CSV log file(s) to draw with the field: the fit's log, another log or simulate's output")
    p.add_argument("--kind", choices=FIGURE_KINDS, default="overview", help="which figure (default: overview)")
    p.add_argument("-o", "--output", default=None,
                   help="figure file, .png, .svg or .pdf (default: MODEL.KIND.png beside the model file)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    if args.output is None:
        args.output = f"{Path(args.model).with_suffix('')}.{args.kind}.png"
    check_writable(args.output, args.force)
    if Path(args.output).suffix.lower() not in (".png", ".svg", ".pdf"):
        raise UsageError(f"{args.output}: use a .png, .svg or .pdf file name")
    if args.kind in NEEDS_DEMOS and not args.demos:
        raise UsageError(f"the {args.kind!r} figure needs demonstrations (--demos)")
    model = load(args)
    demos = None
    if args.demos:
        with Reporter(err, not args.quiet).task("reading the log"):
            demos = prepare_log(read_log(args.demos, log_columns(args, model)), options_for_model(model)).demos
    zones, warnings = zones_of(args, model, demos)
    for w in warnings:
        err.write(f"clfgmr plot: warning: {w}\n")
    with Reporter(err, not args.quiet).stages(f"{args.kind} figure", ["drawing", "writing"]) as stage:
        stage("drawing")
        try:
            fig = figure(args.kind, model, demos, zones=zones)
        except ValueError as e:
            raise InputFileError(str(e)) from e
        stage("writing")
        save_figure(fig, args.output, force=args.force)
    if not args.quiet:
        out.write(f"figure written to {args.output}\n")
    return EXIT_OK
