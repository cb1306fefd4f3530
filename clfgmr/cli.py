"""The ``clfgmr`` command line: fit, simulate, evaluate, plot, export-c, demo.

``main(argv=None) -> int``; each subcommand is a thin shell around library calls. Exit codes:
0 success, 2 bad input or usage (one line on stderr naming the file/line/column, no traceback,
nothing written), 3 solver failure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn, TextIO

import numpy as np

EXIT_OK, EXIT_INPUT, EXIT_SOLVER = 0, 2, 3

#: Fit defaults of ``clfgmr fit`` by state: the paper's rho0 = 0.1 without the rest constraint
#: for all; loss weights balanced when the state has a heading (its internal rate is ~50x the
#: position rates on the bundled log). Measured on that log (xy, 200 random starts, integrated
#: at twice the data period): rho0 0.1 / no rest: 100 % converge, SEA 3496/2292/4035 m²;
#: rho0 0.3 / rest: 100 %, SEA 3761/2266/4446 m².
STATE_DEFAULTS: dict[str, dict[str, Any]] = {
    "position": {"rho0": 0.1, "rest": False, "weights": "uniform"},
    "heading": {"rho0": 0.1, "rest": False, "weights": "balanced"},
}


class UsageError(Exception):
    """A command-line value that cannot be used (reported with exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # argparse's own errors: exit 2 with usage
        self.print_usage(sys.stderr)
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message}\n")


# --- argument helpers -------------------------------------------------------------------------


def _numbers(text: str, n_min: int, n_max: int, what: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{what}: {text!r} is not {n_min} to {n_max} comma-separated numbers") from None
    if not n_min <= len(values) <= n_max or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{what}: {text!r} must be {n_min}" + (f" or {n_max}" if n_max != n_min else "")
                         + " finite comma-separated numbers")
    return values


def _interval(text: str, what: str) -> tuple[float, float]:
    parts = text.split(":")
    try:
        t0, t1 = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{what}: {text!r} is not T0:T1 (seconds)") from None
    if not (0 <= t0 < t1):
        raise UsageError(f"{what}: need 0 <= T0 < T1, got {text!r}")
    return t0, t1


def _add_columns(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("column names of the CSV logs")
    for name, default, helptext in (
        ("demo", "demo", "demo label (optional: without it, each file is one demo)"),
        ("t", "t", "time in seconds"),
        ("lat", "lat", "latitude, degrees"),
        ("lon", "lon", "longitude, degrees"),
        ("x", "x", "east, metres (instead of lat/lon)"),
        ("y", "y", "north, metres"),
        ("heading", "heading_deg", "true heading, degrees clockwise from north (optional)"),
    ):
        g.add_argument(f"--col-{name}", default=default, metavar="NAME", help=f"{helptext} (default: {default})")


def _columns(args: argparse.Namespace) -> Any:
    from .io import LogColumns

    return LogColumns(demo=args.col_demo, t=args.col_t, lat=args.col_lat, lon=args.col_lon, x=args.col_x,
                      y=args.col_y, heading=args.col_heading)


# --- progress ---------------------------------------------------------------------------------


class _Progress:
    """Live progress on a terminal (one rewritten line); a line every 10 s otherwise."""

    def __init__(self, stream: TextIO, enabled: bool) -> None:
        self.stream, self.enabled = stream, enabled
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.last = -math.inf
        self.dirty = False

    def __call__(self, p: Any) -> None:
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


# --- fit --------------------------------------------------------------------------------------


def _fit_options(args: argparse.Namespace, state: str) -> Any:
    from .fit import FitOptions

    heading = state in ("xyh", "polar")
    defaults = STATE_DEFAULTS["heading" if heading else "position"]
    weights = args.weights or defaults["weights"]
    rho0 = args.rho0 if args.rho0 is not None else defaults["rho0"]
    rest = args.rest if args.rest is not None else defaults["rest"]
    kw: dict[str, Any] = {"n_gaussians": args.gaussians, "n_asym": args.asym, "rho0": rho0,
                          "random_state": args.seed, "axis_weights": weights, "rest_at_target": rest}
    if args.max_iter is not None:
        kw["max_iter"] = args.max_iter
    try:
        return FitOptions(**kw)
    except ValueError as err:
        raise UsageError(str(err)) from err


def _prep_options(args: argparse.Namespace) -> Any:
    from .vessel import PrepOptions

    target = _numbers(args.target, 2, 3, "--target LAT,LON[,HEADING]") if args.target else None
    target_xy = _numbers(args.target_xy, 2, 3, "--target-xy X,Y[,HEADING]") if args.target_xy else None
    try:
        return PrepOptions(state=args.state, dt=args.dt, window_s=args.window, target_latlon=target,
                           target_xy=target_xy, crs=args.crs, blend_s=args.blend)
    except ValueError as err:
        raise UsageError(str(err)) from err


def _check_rollouts(model: Any, demos: Any) -> list[float]:
    """Distance to the target after 2x each demo's duration, from each demo's start."""
    from .metrics import distance_to_target, reproduce

    return [float(distance_to_target(model, r[-1])) for r in reproduce(model, demos, horizon=2.0)]


def fit_summary(model: Any, prep: Any, output: str, wall: float, final_distances: list[float]) -> dict[str, Any]:
    r = model.fit_result
    return {
        "model": output,
        "model_sha256": model.content_hash,
        "state": prep.state,
        "frame": {"crs": prep.frame.crs if prep.frame else None, "target_xy": list(prep.target_xy),
                  "target_latlon": [prep.frame.origin_lat, prep.frame.origin_lon] if prep.frame else None,
                  "target_heading_deg": prep.target_heading_deg},
        "demos": [
            {"label": lab, "raw_points": prep.raw_points[lab], "points": int(len(p)),
             "duration_s": float(t[-1] - t[0]), "end_correction_m": prep.corrections_m[lab],
             "end_heading_correction_deg": prep.heading_corrections_deg.get(lab),
             "rollout_final_distance_m": dist}
            for lab, p, t, dist in zip(prep.demos.labels, prep.demos.positions, prep.demos.times, final_distances)
        ],
        "dt_s": prep.dt,
        "n_gaussians": model.n_gaussians,
        "n_asym": model.n_asym,
        "rho0": model.rho0,
        "axis_weights": model.metadata.get("fit_options", {}).get("axis_weights"),
        "rest_at_target": model.metadata.get("fit_options", {}).get("rest_at_target"),
        "J_gmr_alone": r.objective_gmr,
        "J_warm_start": r.objective_warm_start,
        "J_final": r.objective,
        "ipopt_status": r.status,
        "ipopt_iterations": r.iterations,
        "fit_time_s": r.wall_time,
        "wall_time_s": wall,
        "warnings": list(prep.warnings),
    }


def _print_fit_summary(s: dict[str, Any], out: TextIO) -> None:
    frame = s["frame"]
    where = f"{frame['crs']}, target lat {frame['target_latlon'][0]:.6f} lon {frame['target_latlon'][1]:.6f}" \
        if frame["crs"] else f"x/y frame, target ({frame['target_xy'][0]:.2f}, {frame['target_xy'][1]:.2f})"
    if frame["target_heading_deg"] is not None:
        where += f", heading {frame['target_heading_deg']:.1f} deg"
    out.write(f"state {s['state']} in {where}; resampled at dt = {s['dt_s']:.3g} s\n")
    out.write("  demo            points (raw)   duration   end correction   rollout end (2x duration)\n")
    for d in s["demos"]:
        hc = f" / {d['end_heading_correction_deg']:.1f} deg" if d["end_heading_correction_deg"] is not None else ""
        out.write(f"  {d['label']:<14s} {d['points']:6d} ({d['raw_points']:6d}) {d['duration_s']:8.1f} s"
                  f"   {d['end_correction_m']:6.2f} m{hc:<10s}   {d['rollout_final_distance_m']:8.2f} m from the target\n")
    out.write(f"K = {s['n_gaussians']} Gaussians, L = {s['n_asym']} asymmetric terms, rho0 = {s['rho0']:g}, "
              f"rest at target {'on' if s['rest_at_target'] else 'off'}, axis weights {s['axis_weights']}\n")
    out.write(f"J (internal units): GMR alone {s['J_gmr_alone']:.5g}, warm start {s['J_warm_start']:.5g}, "
              f"final {s['J_final']:.5g}\n")
    out.write(f"Ipopt: {s['ipopt_status']} after {s['ipopt_iterations']} iterations, fit {s['fit_time_s']:.1f} s "
              f"(total {s['wall_time_s']:.1f} s)\n")
    out.write(f"model written to {s['model']} (sha256 {s['model_sha256'][:16]}...)\n")


def _fit_and_save(log: Any, prep_opts: Any, fit_opts: Any, output: Path, force: bool, err: TextIO,
                  show_progress: bool, quiet: bool) -> tuple[Any, Any, dict[str, Any]]:
    """Fit ``log``, check rollouts from the demo starts, save the model; returns (model,
    prepared log, summary). Warnings (e.g. large end-point corrections) go into the summary and,
    unless ``quiet``, to ``err``: they do not stop the fit."""
    from .vessel import fit_log

    progress = _Progress(err, enabled=show_progress)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model, prep = fit_log(log, prep_opts, fit_opts, progress)
        finally:
            progress.done()
    distances = _check_rollouts(model, prep.demos)
    model.save(output, force=force)
    summary = fit_summary(model, prep, str(output), time.perf_counter() - t0, distances)
    summary["warnings"] += [str(w.message) for w in caught]
    if not quiet:
        for w in summary["warnings"]:
            err.write(f"clfgmr: warning: {w}\n")
    return model, prep, summary


def cmd_fit(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .io import check_writable, read_log

    check_writable(args.output, args.force)
    prep_opts = _prep_options(args)
    fit_opts = _fit_options(args, prep_opts.state)
    log = read_log(args.demos, _columns(args))
    _, _, summary = _fit_and_save(log, prep_opts, fit_opts, Path(args.output), args.force, err,
                                  show_progress=not (args.quiet or args.json), quiet=args.quiet)
    if args.json:
        out.write(json.dumps(summary, indent=1) + "\n")
    elif not args.quiet:
        _print_fit_summary(summary, out)
    return EXIT_OK


# --- simulate ---------------------------------------------------------------------------------


def _model_frame(model: Any) -> Any:
    from .geo import LocalFrame

    frame = model.metadata.get("frame")
    if isinstance(frame, dict) and frame.get("crs"):
        return LocalFrame.from_dict(frame)
    return None


def _target_heading_grid_deg(model: Any) -> float | None:
    frame = model.metadata.get("frame") or {}
    heading = (frame.get("target") or {}).get("heading_deg")
    if heading is None:
        return None
    geo = _model_frame(model)
    return float(geo.target_grid_heading_deg) if geo is not None else float(heading)


def _start_state(model: Any, values: tuple[float, ...], geodetic: bool) -> np.ndarray:
    state = model.metadata.get("state")
    d = model.n_dims
    needs_heading = state in ("xyh", "polar") or (state is None and d == 3)
    if needs_heading and len(values) != 3:
        raise UsageError(f"this model's state includes the heading: give {'LAT,LON' if geodetic else 'X,Y'},HEADING_DEG")
    if not needs_heading and len(values) == 3:
        raise UsageError("this model has no heading state: give only the position")
    frame = model.metadata.get("frame") or {}
    target = frame.get("target") or {}
    if geodetic:
        geo = _model_frame(model)
        if geo is None:
            raise UsageError("--start LAT,LON needs a model fitted on a lat/lon log; use --start-xy")
        xy = geo.to_local(np.array([values[0]]), np.array([values[1]]))[0]
    else:
        if "east" in target:
            xy = np.array([values[0] - float(target["east"]), values[1] - float(target["north"])])
        else:
            xy = np.array(values[:2])
    if state is None and not needs_heading:
        return np.array(values[:d], dtype=float) if d != 2 else xy
    if not needs_heading:
        return xy
    grid_target = _target_heading_grid_deg(model) or 0.0
    heading_true = values[2]
    if geodetic:
        geo = _model_frame(model)
        heading_grid = float(geo.grid_heading_deg(heading_true, values[0], values[1]))
    else:
        heading_grid = heading_true
    rel = math.radians(((heading_grid - grid_target) + 180.0) % 360.0 - 180.0)
    if state == "polar":
        return np.array([float(np.linalg.norm(xy)), rel])
    return np.array([xy[0], xy[1], rel])


def cmd_simulate(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .io import InputError, check_writable, read_log, write_csv
    from .model import load_model
    from .simulate import Disturbance, simulate
    from .vessel import options_for_model, prepare_log

    check_writable(args.output, args.force)
    model = load_model(args.model)
    starts: list[tuple[str, np.ndarray, float | None]] = []
    if args.start:
        starts.append(("start", _start_state(model, _numbers(args.start, 2, 3, "--start"), True), None))
    if args.start_xy:
        starts.append(("start", _start_state(model, _numbers(args.start_xy, 2, 3, "--start-xy"), False), None))
    if args.from_demos:
        prep = prepare_log(read_log([args.from_demos], _columns(args)), options_for_model(model))
        for label, p, t in zip(prep.demos.labels, prep.demos.positions, prep.demos.times):
            starts.append((label, p[0], float(t[-1] - t[0])))
    if not starts:
        raise UsageError("give a start: --start LAT,LON[,HDG], --start-xy X,Y[,HDG] or --from-demos DEMOS.csv")
    current = _numbers(args.current, 2, 2, "--current EAST,NORTH") if args.current else (0.0, 0.0)
    engine_off = _interval(args.engine_off, "--engine-off") if args.engine_off else None
    try:
        dist = Disturbance(current=(current[0], current[1]), current_amplitude=args.current_variation,
                           current_period=args.current_period, engine_off=engine_off,
                           compensated=args.compensate_current)
    except ValueError as e:
        raise UsageError(str(e)) from e
    if args.dt is None:
        # RK4 at a step much longer than the data's can get trapped in a discrete-time cycle
        # where Sontag's term switches on (measured on LASA CShape; see docs/benchmarks.md)
        period = (model.metadata.get("preprocessing") or {}).get("dt")
        args.dt = 2.0 * float(period) if period else 0.5
    if args.dt <= 0:
        raise UsageError(f"--dt must be > 0, got {args.dt}")
    try:
        runs = []
        for label, x0, demo_duration in starts:
            duration = args.duration or (2.0 * demo_duration if demo_duration else None)
            if duration is None:
                raise UsageError("--duration is needed with --start/--start-xy")
            tol = args.tolerance
            runs.append(simulate(model, x0, duration, args.dt, dist, tolerance=tol, label=label))
    except ValueError as e:
        raise InputError(f"{args.model}: {e}") from e
    geo = _model_frame(model)
    state = model.metadata.get("state")
    names = ["x", "y"] if state in ("xy", "xyh", None) else ["distance"]
    has_heading = state in ("xyh", "polar")
    header = ["demo", "t", *names] + (["heading"] if has_heading else []) + ["guidance_on"]
    if geo is not None and state != "polar":
        header += ["lat", "lon"] + (["heading_deg"] if has_heading else [])
    rows = []
    grid_target = _target_heading_grid_deg(model) or 0.0
    for run in runs:
        s = run.states
        cols = [s[:, 0], s[:, 1]] if state != "polar" else [s[:, 0]]
        if has_heading:
            cols.append(s[:, -1])
        extra: list[np.ndarray] = []
        if geo is not None and state != "polar":
            lat, lon = geo.to_geodetic(s[:, :2])
            extra = [lat, lon]
            if has_heading:
                extra.append(geo.true_heading_deg(np.degrees(s[:, -1]) + grid_target, lat, lon))
        for k in range(len(run.t)):
            row: list[Any] = [run.label, f"{run.t[k]:.3f}"] + [f"{c[k]:.4f}" for c in cols] + [int(run.guidance_on[k])]
            if extra:
                row += [f"{extra[0][k]:.8f}", f"{extra[1][k]:.8f}"] + ([f"{extra[2][k]:.2f}"] if has_heading else [])
            rows.append(row)
    write_csv(args.output, header, rows, force=args.force)
    report = [{"run": r.label, "duration_s": float(r.t[-1]), "final_distance_m": r.final_distance,
               "tolerance_m": r.tolerance, "settled_at_s": r.settled_at} for r in runs]
    if args.json:
        out.write(json.dumps({"output": str(args.output), "runs": report}, indent=1) + "\n")
    elif not args.quiet:
        for r in report:
            when = f"settles within {r['tolerance_m']:.2f} m at t = {r['settled_at_s']:.1f} s" if r["settled_at_s"] is not None \
                else f"does not settle within {r['tolerance_m']:.2f} m"
            out.write(f"{r['run']}: {r['duration_s']:.0f} s, ends {r['final_distance_m']:.2f} m from the target, {when}\n")
        out.write(f"trajectories written to {args.output}\n")
    return EXIT_OK


# --- evaluate ---------------------------------------------------------------------------------


def evaluation(model: Any, demos: Any, n_starts: int, geodetic: bool) -> dict[str, Any]:
    from .metrics import convergence_from_random_starts, evaluate_demos

    scores = evaluate_demos(model, demos)
    conv = convergence_from_random_starts(model, demos, n_starts=n_starts)
    r = model.fit_result
    fit_part = None
    if r is not None:
        fit_part = {"J_gmr_alone": r.objective_gmr, "J_warm_start": r.objective_warm_start, "J_final": r.objective,
                    "ipopt_status": r.status, "iterations": r.iterations, "fit_time_s": r.wall_time}
    return {
        "model_sha256": model.content_hash,
        "state": model.metadata.get("state"),
        "demos": [
            {**dataclasses.asdict(s), **({"sea_km2": s.sea / 1e6} if geodetic and s.sea is not None else {})}
            for s in scores
        ],
        "convergence": {"n_starts": conv.n_starts, "fraction": conv.fraction, "tolerance": conv.tolerance,
                        "horizon_s": conv.horizon, "worst_final_distance": conv.worst_distance},
        "fit": fit_part,
    }


def cmd_evaluate(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .io import read_log
    from .model import load_model
    from .vessel import options_for_model, prepare_log

    model = load_model(args.model)
    prep = prepare_log(read_log(args.demos, _columns(args)), options_for_model(model))
    if args.starts < 1:
        raise UsageError(f"--starts must be >= 1, got {args.starts}")
    report = evaluation(model, prep.demos, args.starts, prep.frame is not None)
    if args.json:
        out.write(json.dumps(report, indent=1) + "\n")
        return EXIT_OK
    units = list(model.metadata.get("state_units") or ["m", "m"])
    u = units[0]
    out.write(f"model {args.model} (state {report['state']}, sha256 {report['model_sha256'][:12]}...)\n")
    out.write(f"  demo          SEA [{u}²]      SEA [km²]   Vrms [{u}/s]   DTW [{u}]   DTW/point   end (1x)   end (5x)\n")
    for d in report["demos"]:
        sea = f"{d['sea']:12.4g}" if d["sea"] is not None else f"{'-':>12s}"
        km2 = f"{d['sea_km2']:10.4g}" if "sea_km2" in d else f"{'-':>10s}"
        out.write(f"  {d['label']:<12s} {sea}   {km2}   {d['vrms']:10.4g}   {d['dtw']:9.4g}   {d['dtw_per_point']:9.4g}"
                  f"   {d['final_distance']:8.3g}   {d['final_distance_5x']:8.3g}\n")
    c = report["convergence"]
    out.write(f"random starts: {100 * c['fraction']:.1f} % of {c['n_starts']} starts (data box + 20 %) end within "
              f"{c['tolerance']:.3g} {u} (1 % of the workspace) after {c['horizon_s']:.0f} s; worst {c['worst_final_distance']:.3g} {u}\n")
    if report["fit"]:
        f = report["fit"]
        out.write(f"fit: J {f['J_gmr_alone']:.4g} (GMR alone) -> {f['J_final']:.4g}, Ipopt {f['ipopt_status']}, "
                  f"{f['iterations']} iterations, {f['fit_time_s']:.1f} s\n")
    return EXIT_OK


# --- plot -------------------------------------------------------------------------------------


def cmd_plot(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .io import InputError, check_writable, read_log
    from .model import load_model
    from .plot import figure, save_figure
    from .vessel import options_for_model, prepare_log

    check_writable(args.output, args.force)
    if Path(args.output).suffix.lower() not in (".png", ".svg", ".pdf"):
        raise UsageError(f"{args.output}: use a .png, .svg or .pdf file name")
    model = load_model(args.model)
    demos = None
    if args.demos:
        demos = prepare_log(read_log(args.demos, _columns(args)), options_for_model(model)).demos
    try:
        fig = figure(args.kind, model, demos)
    except ValueError as e:
        raise InputError(str(e)) from e
    save_figure(fig, args.output)
    if not args.quiet:
        out.write(f"figure written to {args.output}\n")
    return EXIT_OK


# --- export-c ---------------------------------------------------------------------------------


def cmd_export_c(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .codegen import export_c
    from .model import load_model

    model = load_model(args.model)
    result = export_c(model, args.output, prefix=args.name, force=args.force)
    if not args.quiet:
        out.write(f"C code for {args.name} written to {result.directory}:\n")
        for name in result.files:
            out.write(f"  {name}\n")
        out.write("  manifest.json\n")
        out.write(f"build the example with: make -C {result.directory}\n")
    return EXIT_OK


# --- demo -------------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .fit import FitOptions
    from .io import check_writable, read_log
    from .plot import overview_figure, save_figure
    from .problems.port import example_path
    from .vessel import PrepOptions

    folder = Path(args.output)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"{folder}: exists and is not a directory")
    files = {"model": folder / "model.json", "summary": folder / "summary.json", "figure": folder / "overview.png"}
    for p in files.values():
        if p.exists() and not args.force:
            raise UsageError(f"{p}: already exists (use --force to overwrite)")
    folder.mkdir(parents=True, exist_ok=True)
    for p in files.values():
        check_writable(p, True)
    source = example_path("entry")
    if not args.quiet:
        out.write(f"clfgmr demo: fitting the bundled SIMULATED harbour-entry log {source.name} "
                  "(3 pilot runs of a 10 m boat, lat/lon + heading, 10 Hz)\n")
    t0 = time.perf_counter()
    d = STATE_DEFAULTS["position"]
    fit_opts = FitOptions(n_gaussians=5, n_asym=1, rho0=d["rho0"], rest_at_target=d["rest"])
    model, prep, summary = _fit_and_save(read_log([source]), PrepOptions(state="xy"), fit_opts, files["model"], True,
                                         err, show_progress=not args.quiet, quiet=args.quiet)
    summary["evaluation"] = evaluation(model, prep.demos, 300, True)
    files["summary"].write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    fig = overview_figure(model, prep.demos, title="clfgmr demo: SIMULATED harbour entry (east/north metres from the berth)")
    save_figure(fig, files["figure"])
    if not args.quiet:
        _print_fit_summary(summary, out)
        conv = summary["evaluation"]["convergence"]
        out.write(f"random starts: {100 * conv['fraction']:.0f} % of {conv['n_starts']} reach the target "
                  f"(within {conv['tolerance']:.1f} m)\n")
        out.write(f"wrote {files['model']}, {files['summary']}, {files['figure']} in {time.perf_counter() - t0:.1f} s\n")
    return EXIT_OK


# --- parser -----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .plot import FIGURE_KINDS
    from .vessel import STATE_KINDS

    parser = _Parser(prog="clfgmr", description="Learn provably convergent guidance laws from recorded maneuvers.")
    parser.add_argument("--version", action="version", version=f"clfgmr {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("fit", help="fit a model to recorded demonstrations (CSV)")
    p.add_argument("demos", nargs="+", help="CSV log file(s)")
    p.add_argument("-o", "--output", required=True, help="model file to write (JSON)")
    p.add_argument("--state", choices=STATE_KINDS, default="xy",
                   help="xy: east/north; xyh: + heading; polar: distance + heading (default: xy)")
    p.add_argument("--gaussians", type=int, default=5, metavar="K", help="number of Gaussians (default: 5)")
    p.add_argument("--asym", type=int, default=1, metavar="L", help="asymmetric terms of the Lyapunov function (default: 1)")
    p.add_argument("--rho0", type=float, default=None,
                   help="Sontag's rho0 in (0, 1) (default: 0.1)")
    p.add_argument("--rest", action=argparse.BooleanOptionalAction, default=None,
                   help="constrain the learned field to rest at the target, v_gmr(0) = 0 (default: off)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the GMM warm start (default: 0)")
    p.add_argument("--max-iter", type=int, default=None, help="Ipopt iteration limit per stage")
    p.add_argument("--weights", choices=("uniform", "balanced"), default=None,
                   help="loss weights of the state components (default: balanced with a heading, else uniform)")
    p.add_argument("--target", metavar="LAT,LON[,HEADING]", help="target (default: mean of the demos' end points)")
    p.add_argument("--target-xy", metavar="X,Y[,HEADING]", help="target in the log's x/y (or projected) frame")
    p.add_argument("--crs", metavar="EPSG:NNNN", help="projected CRS (default: UTM zone of the data, ETRS89 in Europe)")
    p.add_argument("--dt", type=float, default=None, help="resampling step in s (default: median step of the data)")
    p.add_argument("--window", type=float, default=8.0, help="Savitzky-Golay smoothing window in s (default: 8)")
    p.add_argument("--blend", type=float, default=None, help="length in s of the end-point correction (default: 1/4 of each demo, <= 60 s)")
    p.add_argument("--force", action="store_true", help="overwrite the output file")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_columns(p)
    p.set_defaults(run=cmd_fit)

    p = sub.add_parser("simulate", help="roll the closed loop out from starts, with currents and engine-off drift")
    p.add_argument("model")
    g = p.add_argument_group("starts (at least one)")
    g.add_argument("--start", metavar="LAT,LON[,HDG]")
    g.add_argument("--start-xy", metavar="X,Y[,HDG]", help="in the log's x/y (or projected) frame")
    g.add_argument("--from-demos", metavar="DEMOS.csv", help="one run per demo, from its first sample")
    p.add_argument("--duration", type=float, default=None, help="seconds (default with --from-demos: 2x each demo)")
    p.add_argument("--dt", type=float, default=None,
                   help="integration step in s (default: twice the model's data period, else 0.5)")
    p.add_argument("--current", metavar="EAST,NORTH", help="current in m/s")
    p.add_argument("--current-variation", type=float, default=0.0, help="relative amplitude of a slow variation of the current")
    p.add_argument("--current-period", type=float, default=300.0, help="period of that variation in s (default: 300)")
    p.add_argument("--engine-off", metavar="T0:T1", help="guidance off (drift) between T0 and T1 seconds")
    p.add_argument("--compensate-current", action="store_true",
                   help="the vessel tracks the guidance over ground: the current acts only while the guidance is off")
    p.add_argument("--tolerance", type=float, default=None, help="settling radius in m (default: 1 %% of the start distance)")
    p.add_argument("-o", "--output", required=True, help="trajectory CSV to write")
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    _add_columns(p)
    p.set_defaults(run=cmd_simulate)

    p = sub.add_parser("evaluate", help="SEA, Vrms, DTW, final distances and random-start convergence")
    p.add_argument("model")
    p.add_argument("demos", nargs="+", help="CSV log file(s) to evaluate on")
    p.add_argument("--starts", type=int, default=1000, help="random starts for the convergence check (default: 1000)")
    p.add_argument("--json", action="store_true")
    _add_columns(p)
    p.set_defaults(run=cmd_evaluate)

    p = sub.add_parser("plot", help="draw the field, control effort, SEA areas, ...")
    p.add_argument("model")
    p.add_argument("--demos", nargs="+", default=None, help="CSV log file(s) to draw with the field")
    p.add_argument("--kind", choices=FIGURE_KINDS, default="overview", help="which figure (default: overview)")
    p.add_argument("-o", "--output", required=True, help="figure file (.png, .svg or .pdf)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")
    _add_columns(p)
    p.set_defaults(run=cmd_plot)

    p = sub.add_parser("export-c", help="write the model as standalone C with a manifest")
    p.add_argument("model")
    p.add_argument("-o", "--output", required=True, help="directory")
    p.add_argument("--name", default="clfgmr_model", metavar="PREFIX", help="C prefix (default: clfgmr_model)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=cmd_export_c)

    p = sub.add_parser("demo", help="fit the bundled example and write model, summary and figure")
    p.add_argument("-o", "--output", default="clfgmr-demo", help="folder (default: ./clfgmr-demo)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None, *, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 2 bad input/usage, 3 solver failure)."""
    from .codegen import ExportError
    from .demos import DemonstrationError
    from .fit import FitError
    from .geo import GeoError
    from .io import InputError, ModelFileError

    out = stdout or sys.stdout
    err = stderr or sys.stderr
    import contextlib

    parser = build_parser()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help, --version, or a usage error (already printed)
        return int(exit_.code or 0)
    try:
        return int(args.run(args, out, err))
    except (UsageError, InputError, ModelFileError, DemonstrationError, ExportError, GeoError, FileExistsError) as e:
        err.write(f"clfgmr {args.command}: error: {e}\n")
        return EXIT_INPUT
    except FitError as e:
        err.write(f"clfgmr {args.command}: solver failure ({e.status}): {e}\n")
        return EXIT_SOLVER
    except KeyboardInterrupt:
        err.write(f"clfgmr {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
