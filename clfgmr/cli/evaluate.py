"""``clfgmr evaluate``: SEA, Vrms, DTW, final distances and random-start convergence."""

from __future__ import annotations

import argparse
import math
import time
from typing import Any, TextIO

import numpy as np

from ..demos import Demonstrations
from ..errors import UsageError
from ..metrics import MAX_STARTS, convergence_from_random_starts, evaluate_demos, reproduce, velocity_rms
from ..model import GuidanceModel
from ..modelfile import model_hash
from ..vessel import LocalFrame, options_for_model, prepare_log, read_log
from ..zones import NoGoZones, crossings_from_random_starts, first_crossing
from ._common import EXIT_OK, dumps, load, log_columns, parents, unit_slug, zones_of
from ._progress import Reporter

__all__ = ["add", "run", "evaluation", "print_evaluation"]


def add(sub: Any) -> None:
    p = sub.add_parser("evaluate", help="SEA, Vrms, DTW, final distances and random-start convergence",
                       parents=[parents["quiet"], parents["json"], parents["columns"], parents["signature"], parents["no_go"]])
    p.add_argument("model", help="model file (JSON) written by clfgmr fit")
    p.add_argument("demos", nargs="+", help="CSV log file(s) to evaluate on: the fit's log, a held-out log, or simulate's output")
    p.add_argument("--starts", type=int, default=1000, help="random starts for the convergence check (0: skip it)")
    p.set_defaults(run=run)


def _unit_groups(model: GuidanceModel) -> dict[str, list[int]]:
    """State components by unit (the position in m, a heading in rad): one Vrms per unit."""
    state = model.state
    groups: dict[str, list[int]] = {}
    for i in range(model.n_dims):
        groups.setdefault(state.unit(i) or "units", []).append(i)
    return groups


def _area_key(model: GuidanceModel) -> str:
    state = model.state
    plane = state.plane
    if plane is None or state.units is None:
        return "sea_units2"
    u0, u1 = state.unit(plane[0]), state.unit(plane[1])
    return f"sea_{u0}2" if u0 == u1 else f"sea_{u0}_{u1}"


def _no_go_part(model: GuidanceModel, demos: Demonstrations, zones: NoGoZones, n_starts: int,
                frame: LocalFrame | None, reporter: Reporter) -> dict[str, Any]:
    """Which demo-start reproductions enter the keep-out region, and how many random starts do."""
    plane = list(model.state.plane or (0, 1))
    demo_rows = []
    for label, rep in zip(demos.labels, reproduce(model, demos)):
        hit = first_crossing(zones, rep[:, plane])
        demo_rows.append({"label": label, "enters": hit is not None})
    in_model = model.no_go is not None and model.no_go.sha256 == zones.sha256 and model.no_go.clearance == zones.clearance
    part: dict[str, Any] = {"file": zones.source, "sha256": zones.sha256, "clearance_m": zones.clearance, "in_model": in_model,
                            "berth_radius_m": zones.berth_radius, "demo_starts": demo_rows, "random_starts": None}
    if n_starts:
        period = demos.shortest_period()
        with reporter.steps(f"no-go check ({n_starts} random starts)") as report:
            c = crossings_from_random_starts(model, demos, zones, n_starts=n_starts, dt=period, progress=report)
        entries = [{"east_m": e, "north_m": n} for e, n in c.entries[:5]]
        if frame is not None and entries:
            lat, lon = frame.to_geodetic(np.array(c.entries[:5]))
            for row, la, lo in zip(entries, lat, lon):
                row.update(lat=float(la), lon=float(lo))
        part["random_starts"] = {"n_starts": c.n_starts, "dt_s": c.dt, "method": c.method, "horizon_s": c.horizon,
                                 "fraction_entering": c.fraction_entering, "fraction_arriving": c.fraction_arriving,
                                 "arrival_tolerance_m": c.tolerance, "first_entries": entries, "wall_time_s": c.wall_time}
    return part


def evaluation(model: GuidanceModel, demos: Demonstrations, n_starts: int, geodetic: bool,
               progress: Reporter | None = None, zones: NoGoZones | None = None,
               frame: LocalFrame | None = None) -> dict[str, Any]:
    """The evaluation report (JSON-able; every key says its unit); with ``zones``, also which
    reproductions and what share of ``n_starts`` random starts outside them enter them."""
    t0 = time.perf_counter()
    reporter = progress or Reporter(None)
    dist_unit = model.state.unit(model.state.radial if model.state.radial is not None else 0) or "units"
    with reporter.steps(f"reproducing {demos.n_demos} demo(s)") as report:
        scores = evaluate_demos(model, demos, progress=report)
    groups = _unit_groups(model)
    rows = []
    for i, s in enumerate(scores):
        one = demos.select([i])
        row: dict[str, Any] = {"label": s.label, "n_samples": s.n_samples}
        if s.sea is not None:
            row[_area_key(model)] = s.sea
            if geodetic:
                row["sea_km2"] = s.sea / 1e6
        for unit, comps in groups.items():
            row[f"vrms_{unit_slug(unit + '/s')}"] = s.vrms if len(groups) == 1 else velocity_rms(model, one, components=comps)
        row[f"dtw_{unit_slug(dist_unit)}"] = s.dtw
        row[f"dtw_per_point_{unit_slug(dist_unit)}"] = s.dtw_per_point
        row[f"final_distance_{unit_slug(dist_unit)}"] = s.final_distance
        row[f"final_distance_5x_{unit_slug(dist_unit)}"] = s.final_distance_5x
        row["correction_percent"] = 100 * s.correction
        row["climbs_v_percent"] = 100 * s.climb
        rows.append(row)
    conv_part = None
    if n_starts:
        with reporter.steps(f"random starts ({n_starts})") as report:
            conv = convergence_from_random_starts(model, demos, n_starts=n_starts, progress=report)
        du = unit_slug(dist_unit)
        conv_part = {"n_starts": conv.n_starts, "fraction": conv.fraction, f"tolerance_{du}": conv.tolerance,
                     "horizon_s": conv.horizon, f"worst_final_distance_{du}": conv.worst_distance,
                     "settled_early": conv.settled_early, "wall_time_s": conv.wall_time}
    no_go = _no_go_part(model, demos, zones, n_starts, frame, reporter) if zones is not None else None
    r = model.fit_result
    fit_part = None
    if r is not None:
        fit_part = {"J_gmr_alone": r.objective_gmr, "J_warm_start": r.objective_warm_start, "J_final": r.objective,
                    "fit_status": r.status, "stopped_by": r.stopped_by,
                    "iterations": r.iterations, "fit_time_s": r.wall_time}
    return {
        "model_sha256": model_hash(model),
        "state": model.state.kind,
        "demos": rows,
        "convergence": conv_part,
        "no_go": no_go,
        "fit": fit_part,
        "wall_time_s": time.perf_counter() - t0,
    }


def _cell(value: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}s}" if value is None else f"{value:{width}{fmt}}"


def print_evaluation(report: dict[str, Any], out: TextIO, title: str) -> None:
    """The report as a table, one number format per column."""
    out.write(f"{title} (state {report['state']}, sha256 {report['model_sha256'][:12]}...)\n")
    demos = report["demos"]
    keys = [k for k in demos[0] if k not in ("label", "n_samples")] if demos else []
    heads = {"sea_m2": ("SEA [m²]", ".0f", 10), "sea_km2": ("SEA [km²]", ".4f", 10), "vrms_mps": ("Vrms [m/s]", ".3f", 10),
             "vrms_radps": ("Vrms [rad/s]", ".4f", 12), "dtw_m": ("DTW [m]", ".0f", 9), "dtw_per_point_m": ("DTW/pt [m]", ".2f", 10),
             "final_distance_m": ("end 1x [m]", ".2f", 10), "final_distance_5x_m": ("end 5x [m]", ".2f", 10),
             "correction_percent": ("corr. [%]", ".1f", 9), "climbs_v_percent": ("climbs V [%]", ".1f", 12)}
    cols = [(k, heads.get(k, (k, ".4g", max(10, len(k))))) for k in keys]
    out.write("  " + f"{'demo':<10s}" + "".join(f" {h:>{w}s}" for _, (h, _, w) in cols) + "\n")
    for d in demos:
        out.write("  " + f"{d['label']:<10s}" + "".join(" " + _cell(d.get(k), f, w) for k, (_, f, w) in cols) + "\n")
    if any("correction_percent" in d for d in demos):
        out.write("  corr.: the RMS change the guarantee and the guidance terms make to the GMR's velocity at the "
                  "demo's samples, % of the demo's RMS speed (position part; metrics.correction_ratio)\n")
    if any("climbs_v_percent" in d for d in demos):
        out.write("  climbs V: % of the demo's samples where its velocity climbs the model's Lyapunov function V, which "
                  "the guidance cannot follow (metrics.climb_fraction)\n")
    c = report["convergence"]
    if c:
        tol = next(v for k, v in c.items() if k.startswith("tolerance_"))
        unit = next(k for k in c if k.startswith("tolerance_"))[len("tolerance_"):]
        worst = next(v for k, v in c.items() if k.startswith("worst_final_distance_"))
        worst_text = "inf (a start diverged)" if worst is None or not math.isfinite(worst) else f"{worst:.2f} {unit}"
        out.write(f"random starts: {100 * c['fraction']:.1f} % of {c['n_starts']} starts (data box + 20 %) end within "
                  f"{tol:.2f} {unit} (1 % of the workspace) within {c['horizon_s']:.0f} s; worst {worst_text}; "
                  f"checked in {c['wall_time_s']:.1f} s\n")
    z = report.get("no_go")
    if z:
        crossing = [d["label"] for d in z["demo_starts"] if d["enters"]]
        out.write(f"no-go zones ({z['file']}, clearance {z['clearance_m']:g} m): "
                  + (f"the reproductions of {', '.join(crossing)} enter them" if crossing else "no reproduction enters them")
                  + "\n")
        rs = z["random_starts"]
        if rs:
            out.write(f"  random starts outside them: {100 * rs['fraction_entering']:.1f} % of {rs['n_starts']} enter them, "
                      f"{100 * rs['fraction_arriving']:.1f} % end within {rs['arrival_tolerance_m']:g} m of the berth "
                      f"without entering (RK4 at {rs['dt_s']:g} s for {rs['horizon_s']:.0f} s; "
                      + ("the model keeps out of these zones)\n" if z["in_model"] else
                         "the model does not know these zones: fit it with --no-go)\n"))
    if report["fit"]:
        f = report["fit"]
        stop = "stopped by the stall rule" if f["stopped_by"] == "stall rule" else f"{f['stopped_by']}: {f['fit_status']}"
        out.write(f"fit: J {f['J_gmr_alone']:.4g} (GMR alone) -> {f['J_final']:.4g}, {stop}, "
                  f"{f['iterations']} iterations, {f['fit_time_s']:.1f} s\n")


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    model = load(args)
    if not 0 <= args.starts <= MAX_STARTS:
        raise UsageError(f"--starts must be within 0..{MAX_STARTS}, got {args.starts}")
    reporter = Reporter(err, not (args.quiet or args.json))
    with reporter.task("reading the log"):
        prep = prepare_log(read_log(args.demos, log_columns(args, model)), options_for_model(model))
    zones, warnings = zones_of(args, model, prep.demos)
    for w in warnings:
        err.write(f"clfgmr evaluate: warning: {w}\n")
    report = evaluation(model, prep.demos, args.starts, prep.local_frame is not None, reporter, zones, prep.local_frame)
    if args.json:
        out.write(dumps(report) + "\n")
    elif not args.quiet:
        print_evaluation(report, out, f"model {args.model}")
    return EXIT_OK
