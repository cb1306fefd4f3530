"""``clfgmr simulate``: roll the closed loop out from starts, with currents and engine-off drift."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .._files import check_writable, write_csv
from ..errors import InputFileError, SimulationError, UsageError
from ..simulate import Disturbance, simulate
from ..vessel import data_period, local_frame, options_for_model, prepare_log, read_log, start_state, trajectory_table
from ..zones import first_crossing
from ._common import EXIT_OK, dumps, interval, load, log_columns, numbers, parents, zones_of
from ._progress import Reporter

__all__ = ["add", "run"]


def add(sub: Any) -> None:
    p = sub.add_parser("simulate", help="roll the closed loop out from starts, with currents and engine-off drift",
                       parents=[parents["force"], parents["quiet"], parents["json"], parents["columns"], parents["signature"],
                                parents["no_go"]])
    p.add_argument("model", help="model file (JSON) written by clfgmr fit")
    g = p.add_argument_group("starts (at least one)")
    g.add_argument("--start", metavar="LAT,LON[,HDG]", help="a start in degrees (true heading in degrees), for a model "
                   "fitted on a lat/lon log")
    g.add_argument("--start-local", metavar="EAST,NORTH[,HDG]",
                   help="a start in metres east and north of the target (the east_m/north_m columns this command writes)")
    g.add_argument("--start-xy", metavar="X,Y[,HDG]", help="a start in the log's own x/y columns, for a model fitted on an x/y log")
    g.add_argument("--from-demos", metavar="DEMOS.csv", help="one run per demo of this log, from its first sample")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="seconds (default with --from-demos: 2x each demo)")
    p.add_argument("--dt", type=float, default=None, metavar="S",
                   help="integration step in s (default: twice the model's data period, else 0.5)")
    p.add_argument("--current", metavar="EAST,NORTH", help="a constant current in m/s (default: none)")
    p.add_argument("--current-variation", type=float, default=0.0, metavar="A",
                   help="relative amplitude of a slow variation of the current (default: 0)")
    p.add_argument("--current-period", type=float, default=300.0, metavar="S", help="period of that variation in s (default: 300)")
    p.add_argument("--engine-off", metavar="T0:T1", help="guidance off (drift) between T0 and T1 seconds")
    p.add_argument("--compensate-current", action="store_true",
                   help="the vessel tracks the guidance over ground: the current acts only while the guidance is off")
    p.add_argument("--tolerance", type=float, default=None, metavar="M",
                   help="settling radius in m (default: 1 %% of the start distance)")
    p.add_argument("-o", "--output", default=None,
                   help="trajectory CSV to write (default: MODEL.trajectories.csv beside the model file)")
    p.set_defaults(run=run)


def _no_go_line(entry: dict[str, Any] | None, clearance: float) -> str:
    if entry is None:
        return f"  keeps out of the no-go zones and their {clearance:g} m clearance\n"
    where = (f"lat {entry['lat']:.7f}, lon {entry['lon']:.7f}" if "lat" in entry
             else f"{entry['east_m']:.1f} m east, {entry['north_m']:.1f} m north")
    return f"  ENTERS a no-go zone or its {clearance:g} m clearance at t = {entry['t_s']:.1f} s ({where})\n"


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    if args.output is None:
        args.output = str(Path(args.model).with_suffix("")) + ".trajectories.csv"
    check_writable(args.output, args.force)
    model = load(args)
    zones, _ = zones_of(args, model)
    starts: list[tuple[str, np.ndarray, float | None]] = []
    if args.start:
        starts.append(("start", start_state(model, numbers(args.start, 2, 3, "--start"), frame="geodetic"), None))
    if args.start_local:
        starts.append(("start_local", start_state(model, numbers(args.start_local, 2, 3, "--start-local"), frame="local"),
                       None))
    if args.start_xy:
        starts.append(("start_xy", start_state(model, numbers(args.start_xy, 2, 3, "--start-xy"), frame="log"), None))
    if args.from_demos:
        with Reporter(err, not (args.quiet or args.json)).task("reading the log"):
            prep = prepare_log(read_log([args.from_demos], log_columns(args, model)), options_for_model(model))
        for label, p, t in zip(prep.demos.labels, prep.demos.positions, prep.demos.times):
            starts.append((label, p[0], float(t[-1] - t[0])))
    if not starts:
        raise UsageError("give a start: --start LAT,LON[,HDG], --start-local EAST,NORTH[,HDG], --start-xy X,Y[,HDG] "
                         "or --from-demos DEMOS.csv")
    current = numbers(args.current, 2, 2, "--current EAST,NORTH") if args.current else (0.0, 0.0)
    engine_off = interval(args.engine_off, "--engine-off") if args.engine_off else None
    try:
        dist = Disturbance(current=(current[0], current[1]), current_amplitude=args.current_variation,
                           current_period=args.current_period, engine_off=engine_off,
                           compensated=args.compensate_current)
    except ValueError as e:
        raise UsageError(str(e)) from e
    dt = args.dt
    if dt is None:
        # RK4 at a step much longer than the data's can get trapped in a discrete-time cycle
        # where Sontag's term switches on (measured on LASA CShape; see docs/benchmarks.md)
        period = data_period(model)
        dt = 2.0 * period if period else 0.5
    if not dt > 0 or not math.isfinite(dt):
        raise UsageError(f"--dt must be a number > 0, got {dt:g}")
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UsageError(f"--duration must be a number > 0, got {args.duration:g}")
    try:
        runs = []
        with Reporter(err, not (args.quiet or args.json)).steps(f"simulating {len(starts)} run(s)") as tick:
            for i, (label, x0, demo_duration) in enumerate(starts):
                duration = args.duration if args.duration is not None else (2.0 * demo_duration if demo_duration else None)
                if duration is None:
                    raise UsageError("--duration is needed with --start, --start-local or --start-xy")
                runs.append(simulate(model, x0, duration, dt, dist, tolerance=args.tolerance, label=label))
                tick(i + 1, len(starts))
    except ValueError as e:
        if isinstance(e, UsageError):
            raise
        raise InputFileError(f"{args.model}: {e}") from e
    for run_ in runs:
        if run_.diverged_at is not None:
            raise SimulationError(f"{args.model}: run {run_.label!r} diverged at t = {run_.diverged_at:.1f} s (its state stopped "
                                  f"being finite: a start far from the data, or a disturbance or step the model cannot "
                                  f"take at dt = {dt:g} s); nothing was written")
    header, rows = trajectory_table(model, runs, log_columns(args, model))
    write_csv(args.output, header, rows, force=args.force)
    report: list[dict[str, Any]] = [{"run": r.label, "duration_s": float(r.t[-1]), "final_distance_m": r.final_distance,
                                     "tolerance_m": r.tolerance, "settled_at_s": r.settled_at} for r in runs]
    if zones is not None and model.state.plane is not None:
        frame = local_frame(model)
        for run_, row in zip(runs, report):
            hit = first_crossing(zones, run_.states[:, list(model.state.plane)])
            entry: dict[str, Any] | None = None
            if hit is not None:
                entry = {"t_s": float(run_.t[hit.segment]), "east_m": hit.point[0], "north_m": hit.point[1]}
                if frame is not None:
                    lat, lon = frame.to_geodetic(np.array([hit.point]))
                    entry.update(lat=float(lat[0]), lon=float(lon[0]))
            row["enters_no_go"] = entry
    if args.json:
        out.write(dumps({"output": str(args.output), "runs": report}) + "\n")
    elif not args.quiet:
        for r in report:
            when = f"settles within {r['tolerance_m']:.2f} m at t = {r['settled_at_s']:.1f} s" if r["settled_at_s"] is not None \
                else f"does not settle within {r['tolerance_m']:.2f} m"
            out.write(f"{r['run']}: {r['duration_s']:.0f} s, ends {r['final_distance_m']:.2f} m from the target, {when}\n")
            if zones is not None:
                out.write(_no_go_line(r["enters_no_go"], zones.clearance))
        out.write(f"trajectories written to {args.output}\n")
    return EXIT_OK
