"""``clfgmr check``: the model's certificate — structural facts and sampled checks (exit 4 on a failed check)."""

from __future__ import annotations

import argparse
import math
from typing import Any, TextIO

from .._files import check_writable, write_json
from ..certify import MIN_POINTS, certify, summary_lines
from ..errors import UsageError
from ._common import EXIT_OK, dumps, load, parents
from ._progress import Reporter

__all__ = ["add", "run", "EXIT_CHECK_FAILED"]

#: Exit code of a certificate with a failed check.
EXIT_CHECK_FAILED = 4


def add(sub: Any) -> None:
    p = sub.add_parser("check", help="certify a model: structural facts and sampled checks of V, dV/dt, rate, speed, step, C",
                       description="Evaluate the model on --points states over three times its data box and near "
                                   "the target and check what its structure promises (V > 0, dV/dt < 0, the decay "
                                   "rate, rest at the target, the speed envelope), the largest stable integration "
                                   "step, and with --c the generated C against the model. Exit 0 if every check "
                                   f"passes, {EXIT_CHECK_FAILED} naming the failed checks and their worst states.",
                       parents=[parents["force"], parents["quiet"], parents["json"], parents["signature"]])
    p.add_argument("model", help="model file (JSON) written by clfgmr fit")
    p.add_argument("--points", type=int, default=100_000, metavar="N",
                   help="sampled states over three times the data box (default: 100000; 10 %% more near the target)")
    p.add_argument("--period", type=float, default=None, metavar="S",
                   help="the boat's control period in s: check that explicit Euler at this step is stable (default: not checked)")
    p.add_argument("--c", dest="c_dir", default=None, metavar="DIR",
                   help="a folder written by clfgmr export-c: compile its example and compare with the model")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampled states (default: 0)")
    p.add_argument("-o", "--output", default=None, help="also write the certificate as JSON to this file")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    if args.points < MIN_POINTS:
        raise UsageError(f"--points must be at least {MIN_POINTS}, got {args.points}")
    if args.period is not None and not (math.isfinite(args.period) and args.period > 0):
        raise UsageError(f"--period must be a number > 0, got {args.period:g}")
    if args.output:
        check_writable(args.output, args.force)
    model = load(args)
    with Reporter(err, not (args.quiet or args.json)).task(f"checking {args.points} states"):
        cert = certify(model, n_points=args.points, seed=args.seed, control_period=args.period, c_dir=args.c_dir)
    report = {"model": str(args.model), **cert.to_dict()}
    if args.output:
        write_json(args.output, report, force=args.force, strict=False)
    if args.json:
        out.write(dumps(report) + "\n")
    elif not args.quiet:
        out.write(f"model {args.model}: {cert.n_points} states over 3x the data box and near the target\n")
        f = cert.facts
        out.write(f"structure: P0 eigenvalues {', '.join(f'{v:.3g}' for v in f['p0_eigenvalues'])}; "
                  f"rho0 {f['rho0']:g}" + (f" ({f['rho0_data']:g} on the data)" if f.get("rho0_data") is not None else "")
                  + f"; SPD {'yes' if f['spd'] else 'NO'}\n")
        for line in summary_lines(cert):
            out.write("  " + line + "\n")
        s = cert.extra["steps"]
        out.write(f"largest |df/dx|: {s['jacobian_norm_max']:.3g} 1/s -> stable steps up to {s['euler_stable_step_s']:.3g} s "
                  f"(Euler), {s['rk4_stable_step_s']:.3g} s (RK4)\n")
    if not cert.passed:
        names = ", ".join(c.name for c in cert.failed)
        err.write(f"clfgmr check: {len(cert.failed)} check(s) failed: {names}\n")
        return EXIT_CHECK_FAILED
    if not args.quiet and not args.json:
        out.write("all checks passed\n")
    return EXIT_OK
