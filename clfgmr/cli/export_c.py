"""``clfgmr export-c``: write the model as standalone C with a manifest."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, TextIO

from ..certify import stored_certificate
from ..codegen import export_c
from ..errors import UsageError
from ..vessel import local_frame, read_no_go
from ._common import EXIT_OK, load, no_go_clearance, parents

__all__ = ["add", "run"]


def add(sub: Any) -> None:
    p = sub.add_parser("export-c", help="write the model as standalone C with a manifest",
                       description="Write the model as standalone C99 (and a manifest). A model whose stored "
                                   "certificate failed (clfgmr fit runs the cheap part of clfgmr check) is refused "
                                   "unless --force. With --no-go FILE the export is refused unless the model keeps out "
                                   "of exactly those zones (same file contents and clearance): a check before the law "
                                   "goes on the boat (zones enter a model through clfgmr fit --no-go).",
                       parents=[parents["force"], parents["quiet"], parents["signature"], parents["no_go"]])
    p.add_argument("model", help="model file (JSON) written by clfgmr fit")
    p.add_argument("-o", "--output", default=None,
                   help="directory to write the C sources into (default: MODEL_c beside the model file)")
    p.add_argument("--name", default="clfgmr_model", metavar="PREFIX", help="C prefix (default: clfgmr_model)")
    p.set_defaults(run=run)


def _same_zones(args: argparse.Namespace, model: Any) -> None:
    """Refuse a model that does not keep out of the zones of ``--no-go`` (with that clearance)."""
    zones = read_no_go(args.no_go, local_frame(model), clearance=no_go_clearance(args))
    term = model.no_go
    if term is None:
        raise UsageError(f"{args.model} keeps out of no zones; fit it with --no-go {args.no_go} to put them into its field")
    if term.sha256 != zones.sha256 or term.clearance != zones.clearance:
        raise UsageError(f"{args.model} keeps out of the zones of {term.source} (sha256 {term.sha256[:12]}..., clearance "
                         f"{term.clearance:g} m), not of {args.no_go} (sha256 {zones.sha256[:12]}..., clearance "
                         f"{zones.clearance:g} m); refit with --no-go {args.no_go}")


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    if args.output is None:
        args.output = str(Path(args.model).with_suffix("")) + "_c"
    model = load(args)
    cert = stored_certificate(model)
    if cert is not None and not cert["passed"] and not args.force:
        raise UsageError(f"{args.model}: its certificate failed ({', '.join(map(str, cert['failed']))}); run "
                         f"clfgmr check {args.model} for the worst states, or export anyway with --force")
    if args.no_go is not None:
        _same_zones(args, model)
    elif args.clearance is not None or args.beam is not None:
        raise UsageError("--clearance and --beam need --no-go FILE")
    result = export_c(model, args.output, prefix=args.name, force=args.force)
    if not args.quiet:
        out.write(f"C code for {args.name} written to {result.directory}:\n")
        for name in result.files:
            out.write(f"  {name}\n")
        out.write("  manifest.json\n")
        out.write(f"build the example with: make -C {result.directory}\n")
    return EXIT_OK
