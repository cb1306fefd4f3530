"""``clfgmr export-c``: write the model as standalone C with a manifest."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, TextIO

from ..certify import stored_certificate
from ..codegen import export_c
from ..errors import UsageError
from ._common import EXIT_OK, load, parents

__all__ = ["add", "run"]


def add(sub: Any) -> None:
    p = sub.add_parser("export-c", help="write the model as standalone C with a manifest",
                       description="Write the model as standalone C99 (and a manifest). A model whose stored "
                                   "certificate failed (clfgmr fit runs the cheap part of clfgmr check) is refused "
                                   "unless --force.",
                       parents=[parents["force"], parents["quiet"], parents["signature"]])
    p.add_argument("model", help="model file (JSON) written by clfgmr fit")
    p.add_argument("-o", "--output", default=None,
                   help="directory to write the C sources into (default: MODEL_c beside the model file)")
    p.add_argument("--name", default="clfgmr_model", metavar="PREFIX", help="C prefix (default: clfgmr_model)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    if args.output is None:
        args.output = str(Path(args.model).with_suffix("")) + "_c"
    model = load(args)
    cert = stored_certificate(model)
    if cert is not None and not cert["passed"] and not args.force:
        raise UsageError(f"{args.model}: its certificate failed ({', '.join(map(str, cert['failed']))}); run "
                         f"clfgmr check {args.model} for the worst states, or export anyway with --force")
    result = export_c(model, args.output, prefix=args.name, force=args.force)
    if not args.quiet:
        out.write(f"C code for {args.name} written to {result.directory}:\n")
        for name in result.files:
            out.write(f"  {name}\n")
        out.write("  manifest.json\n")
        out.write(f"build the example with: make -C {result.directory}\n")
    return EXIT_OK
