"""``clfgmr sign``: a signed copy of a model file (HMAC-SHA256 under a secret key)."""

from __future__ import annotations

import argparse
from typing import Any, TextIO

from ..errors import UsageError
from ..modelfile import sign_model_file
from ._common import EXIT_OK, KEY_ENV, key_from, parents

__all__ = ["add", "run"]


def add(sub: Any) -> None:
    p = sub.add_parser("sign", help="write a signed copy of a model file (HMAC-SHA256 with a secret key)",
                       description="Sign a model file so that export-c, simulate, evaluate and plot can refuse any "
                                   "file not signed with the key (--require-signature). The key is a secret file "
                                   "of at least 16 bytes, e.g. made with: head -c 32 /dev/urandom > model.key",
                       parents=[parents["force"], parents["quiet"]])
    p.add_argument("model", help="model file (JSON) to sign")
    p.add_argument("-o", "--output", required=True, help="signed model file to write")
    p.add_argument("--key-file", metavar="FILE", default=None, help=f"secret key (default: ${KEY_ENV})")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    key = key_from(args)
    if key is None:
        raise UsageError(f"a key is needed: --key-file FILE or ${KEY_ENV}")
    path = sign_model_file(args.model, args.output, key, force=args.force)
    if not args.quiet:
        out.write(f"signed model written to {path}\n")
    return EXIT_OK
