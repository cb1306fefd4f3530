"""``clfgmr sweep``: choose K, L and rho0 by leave-one-demo-out validation, the fits on Dask."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any, TextIO

from .._files import check_writable
from ..certify import FIT_POINTS, certify
from ..errors import FitError, UsageError
from ..fit import FitOptions
from ..modelfile import model_hash, save_model
from ..plot import save_figure, sweep_figure
from ..selection import RULE, Selection, grid, write_outputs
from ..vessel import ARRIVAL_TOLERANCE_M, read_log, select_log
from ._common import EXIT_OK, dumps, log_columns, parents, require_dask, rounded, scheduler_of
from ._options import add_common_arguments, fit_options_of, prep_options_of
from ._progress import Reporter, dashboard_message

__all__ = ["add", "run", "base_options", "parse_ints", "parse_floats"]

#: What the table, figure and model are called in the output folder.
OUTPUTS = ("sweep.csv", "sweep.md", "sweep.png", "model.json")


def add(sub: Any) -> None:
    p = sub.add_parser(
        "sweep", help="choose K, L and rho0 by leave-one-demo-out validation (fits on Dask)",
        description="Fit every configuration once per held-out demo (scored on it: SEA, DTW, arrival time, end "
                    "distance) and once on all demos (scored by random-start convergence); write the table "
                    f"(sweep.csv, sweep.md), a figure (sweep.png) and the chosen model (model.json) into DIR. Rule: {RULE}.",
        parents=[parents["force"], parents["quiet"], parents["json"], parents["columns"]])
    p.add_argument("demos", nargs="+", help="CSV log file(s), as for clfgmr fit")
    p.add_argument("-o", "--output", default=None, metavar="DIR",
                   help="output folder (default: LOG.sweep beside the first log); DIR/cache keeps every finished fit, "
                        "so a rerun resumes where an interrupted one stopped")
    p.add_argument("--gaussians", dest="k_values", default="3,5,8", metavar="SPEC",
                   help="values of K: A:B (every integer from A to B), A:B:STEP or a list A,B,C (default: 3,5,8)")
    p.add_argument("--asym", dest="l_values", default="0:2", metavar="SPEC", help="values of L, as --gaussians (default: 0:2)")
    p.add_argument("--rho0", dest="rho0_values", default="0.1", metavar="LIST", help="values of rho0, comma-separated (default: 0.1)")
    p.add_argument("--gmm-init", dest="init_values", default="1", metavar="SPEC",
                   help="EM runs of the GMM warm start, as --gaussians (default: 1)")
    p.add_argument("--scheduler", default=None, metavar="local|serial|tcp://HOST:PORT",
                   help="local: a Dask LocalCluster of one single-threaded process per core (default, unless "
                        "$DASK_SCHEDULER_ADDRESS is set); an address: an existing Dask cluster; serial: this process")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="processes of the local cluster (default: one per core)")
    p.add_argument("--starts", type=int, default=1000, metavar="N",
                   help="random starts of each full fit's convergence check (default: 1000)")
    add_common_arguments(p)
    p.set_defaults(run=run)


def parse_ints(text: str, flag: str, low: int) -> list[int]:
    """``A:B``, ``A:B:STEP`` or ``A,B,C`` -> the integers (each >= ``low``), in order, without repeats."""
    try:
        if ":" in text:
            parts = [int(p) for p in text.split(":")]
            if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] < 1) or parts[0] > parts[1]:
                raise ValueError
            values = list(range(parts[0], parts[1] + 1, parts[2] if len(parts) == 3 else 1))
        else:
            values = [int(p) for p in text.split(",")]
    except ValueError:
        raise UsageError(f"{flag}: {text!r} is not A:B, A:B:STEP or a list A,B,C of integers (A <= B)") from None
    bad = [v for v in values if v < low]
    if bad:
        raise UsageError(f"{flag}: {bad[0]} is below {low}")
    return list(dict.fromkeys(values))


def parse_floats(text: str, flag: str) -> list[float]:
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise UsageError(f"{flag}: {text!r} is not a comma-separated list of numbers") from None
    return list(dict.fromkeys(values))


def _units(state_units: str) -> str:
    return (f"Units: SEA in {state_units}², distances in {state_units}, times in s; arrival within "
            f"{ARRIVAL_TOLERANCE_M:g} m; convergence: the fraction of random starts in the data box + 20 % within "
            f"{ARRIVAL_TOLERANCE_M:g} m after 5x the longest demo.")


def summary(selection: Selection, directory: Path, written: dict[str, str], scheduler: str) -> dict[str, Any]:
    rows = [dict(r) for r in selection.rows]
    return {"directory": str(directory), "scheduler": scheduler, "rule": selection.rule,
            "note": selection.note or None, "score": selection.score_name, "score_unit": "m2" if selection.score_name == "SEA" else "m",
            "chosen": selection.chosen_config, "configurations": rows,
            "tasks": len(selection.records), "tasks_from_cache": selection.from_cache,
            "wall_time_s": selection.wall_time_s, "outputs": written}


def base_options(args: argparse.Namespace, state: str, axes: dict[str, list[Any]]) -> FitOptions:
    """The options every configuration starts from: ``fit``'s flags, and k-means as the EM start
    when the grid has an EM-runs axis (``--gmm-init``: restarts are k-means restarts) and no
    ``--gmm-seeding`` was given."""
    base = fit_options_of(args, state)
    if "gmm_init" in axes and args.gmm_seeding is None:
        base = dataclasses.replace(base, gmm_seeding="kmeans")
    return base


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    t0 = time.perf_counter()
    directory = Path(args.output) if args.output else Path(str(Path(args.demos[0]).with_suffix("")) + ".sweep")
    if directory.exists() and not directory.is_dir():
        raise UsageError(f"{directory}: exists and is not a folder")
    axes: dict[str, list[Any]] = {"n_gaussians": parse_ints(args.k_values, "--gaussians", 1),
                                     "n_asym": parse_ints(args.l_values, "--asym", 0),
                                     "rho0": parse_floats(args.rho0_values, "--rho0")}
    inits = parse_ints(args.init_values, "--gmm-init", 1)
    if inits != [1]:
        axes["gmm_init"] = inits
    if not all(0 < r < 1 for r in axes["rho0"]):
        raise UsageError(f"--rho0: every value must be in (0, 1), got {args.rho0_values!r}")
    if not 1 <= args.starts <= 100_000:
        raise UsageError(f"--starts: {args.starts} is not within 1..100000")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers: {args.workers} is not a positive number of processes")
    scheduler = scheduler_of(args)
    require_dask(scheduler, "clfgmr sweep")
    if not directory.is_dir() and not directory.parent.is_dir():
        raise UsageError(f"{directory}: its parent folder {directory.parent} does not exist")
    directory.mkdir(exist_ok=True)
    for name in OUTPUTS:  # refuse before any fit, not after an hour of them
        check_writable(directory / name, args.force)
    prep_opts = prep_options_of(args)
    base = base_options(args, prep_opts.state, axes)
    configs = grid(**axes)
    show = not (args.quiet or args.json)
    reporter = Reporter(err, show)
    with reporter.task("reading the log"):
        log = read_log(args.demos, log_columns(args))
    with reporter.steps(f"sweep ({len(configs)} configurations)") as bar:
        selection, prep = select_log(
            log, configs, prep_opts, base, scheduler=scheduler, n_workers=args.workers,
            cache_dir=directory / "cache", n_starts=args.starts, progress=bar,
            on_client=None if args.quiet or args.json else lambda c: err.write(dashboard_message(c) + "\n"))
    unit = prep.state.units[0] if prep.state.units else "m"
    written = {k: str(v) for k, v in write_outputs(selection, directory, force=args.force, units=_units(unit)).items()}
    fig = sweep_figure(selection, unit=f"{unit}²" if selection.score_name == "SEA" else unit)
    written["figure"] = str(save_figure(fig, directory / "sweep.png", force=args.force))
    result = summary(selection, directory, written, scheduler)
    model = selection.model
    if model is None:
        result["wall_time_s"] = time.perf_counter() - t0
        if args.json:
            out.write(dumps(rounded(result)) + "\n")
        else:
            _print(result, selection, out)
        raise FitError(f"no configuration could be chosen ({selection.note or 'see ' + written['markdown']})",
                       "Selection_Failed")
    cert = certify(model, n_points=FIT_POINTS)
    model = dataclasses.replace(model, metadata={**dict(model.metadata), "certificate": cert.record()})
    written["model"] = str(save_model(model, directory / "model.json", force=args.force))
    result.update(model_sha256=model_hash(model), certificate=cert.record(), outputs=written,
                  wall_time_s=time.perf_counter() - t0)
    if args.json:
        out.write(dumps(rounded(result)) + "\n")
    elif not args.quiet:
        _print(result, selection, out)
    if not cert.passed and not args.quiet:
        err.write(f"clfgmr: warning: the chosen model's certificate failed ({', '.join(c.name for c in cert.failed)}): "
                  "export-c refuses it without --force\n")
    return EXIT_OK


def _print(result: dict[str, Any], selection: Selection, out: TextIO) -> None:
    unit = "m²" if result["score"] == "SEA" else "m"
    out.write(f"{len(selection.rows)} configurations, {result['tasks']} fits ({result['tasks_from_cache']} from the "
              f"cache) in {result['wall_time_s']:.0f} s on {result['scheduler']}\n")
    init = "gmm_init" in selection.rows[0]
    out.write(f"   K   L   rho0{'  init' if init else ''}   held-out {result['score']} [{unit}] mean (min-max)   "
              "convergence   error\n")
    for i, r in enumerate(selection.rows):
        mark = "*" if i == selection.chosen else " "
        extra = f"{r['gmm_init']:6d}" if init else ""
        score = ("     failed" if r["heldout_score_mean"] is None else
                 f"{r['heldout_score_mean']:11.4g} ({r['heldout_score_min']:.3g}-{r['heldout_score_max']:.3g})")
        conv = "" if r["convergence"] is None else f"{r['convergence']:.1%}"
        out.write(f" {mark}{r['n_gaussians']:3d} {r['n_asym']:3d} {r['rho0']:6.3g}{extra}   {score:<34s} {conv:>11s}   "
                  f"{(r['error'] or '')[:60]}\n")
    out.write(f"rule: {result['rule']}\n")
    if result["note"]:
        out.write(f"note: {result['note']}\n")
    if result["chosen"] is not None:
        c = result["chosen"]
        out.write(f"chosen: K = {c['n_gaussians']}, L = {c['n_asym']}, rho0 = {c['rho0']:g}"
                  + (f", GMM warm start best of {c['gmm_init']}" if "gmm_init" in c else "") + "\n")
    for name, path in result["outputs"].items():
        out.write(f"  {name}: {path}\n")
