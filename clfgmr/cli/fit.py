"""``clfgmr fit``: fit a model to recorded demonstrations (CSV)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from .. import vessel
from .._files import check_writable
from ..certify import FIT_POINTS, certify
from ..errors import FitError, UsageError
from ..fit import FitOptions
from ..metrics import distance_to_target, reproduce
from ..model import GuidanceModel
from ..modelfile import model_hash, save_model
from ..vessel import PreparedLog, PrepOptions, VesselLog, check_zones, missed_arrivals, read_log
from ..zones import NoGoZones
from ._common import EXIT_OK, KEY_ENV, dumps, key_from, log_columns, no_go_clearance, parents, require_dask, scheduler_of
from ._options import add_common_arguments, default_by_state, fit_options_of, prep_options_of
from ._progress import Reporter, dashboard_message

__all__ = ["add", "run", "fit_and_save", "summary", "print_summary", "add_common_arguments", "fit_options_of", "prep_options_of",
           "AutoGaussians",
           "AUTO_GAUSSIANS"]

#: The choices of K that ``--gaussians auto`` validates (the paper's 5 in 2-D and 12 in 3-D among them).
AUTO_GAUSSIANS = (3, 5, 8, 12)


def add(sub: Any) -> None:
    fit_defaults = FitOptions()
    p = sub.add_parser("fit", help="fit a model to recorded demonstrations (CSV)",
                       parents=[parents["force"], parents["quiet"], parents["json"], parents["columns"], parents["no_go"]])
    p.add_argument("demos", nargs="+", help="CSV log file(s): demo,t,lat,lon[,heading_deg] or x,y instead of lat,lon")
    p.add_argument("-o", "--output", default=None, help="model file to write (default: LOG.model.json beside the first log)")
    p.add_argument("--key-file", metavar="FILE", default=None,
                   help=f"sign the model file with this secret key (HMAC-SHA256; default: ${KEY_ENV} if set)")
    p.add_argument("--gaussians", type=_gaussians, default=None, metavar="K|auto",
                   help=f"number of Gaussians (default: {fit_defaults.n_gaussians}); auto: choose among "
                        f"{', '.join(map(str, AUTO_GAUSSIANS))} by leave-one-demo-out validation (clfgmr sweep's rule, on Dask)")
    p.add_argument("--scheduler", default=None, metavar="local|serial|tcp://HOST:PORT",
                   help="where --gaussians auto runs its fits (default: $DASK_SCHEDULER_ADDRESS, else a local cluster "
                        "of one process per core)")
    p.add_argument("--asym", type=int, default=None, metavar="L",
                   help=f"asymmetric terms of the Lyapunov function (default: {fit_defaults.n_asym})")
    p.add_argument("--rho0", type=float, default=None, help=f"Sontag's rho0 in (0, 1) (default: {default_by_state('rho0')})")
    p.add_argument("--gmm-init", type=int, default=None, metavar="N",
                   help="EM runs of the GMM warm start, the most likely kept (default: 1; the best N is data-dependent: "
                        "compare with clfgmr sweep --gmm-init 1,10)")
    p.add_argument("--strict", action="store_true",
                   help="fail (exit 3, nothing written) if a rollout from a demo's start misses the berth by more than 5 m")
    add_common_arguments(p)
    p.set_defaults(run=run)


def _gaussians(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of Gaussians or 'auto'") from None


def summary(model: GuidanceModel, prep: PreparedLog, options: FitOptions, output: str, wall: float,
            final_distances: list[float]) -> dict[str, Any]:
    """The fit summary (printed by :func:`print_summary`, or as JSON)."""
    r = model.fit_result
    if r is None:  # a fitted model always carries its record
        raise ValueError("the model has no fit record")
    frame = prep.local_frame
    return {
        "model": output,
        "model_sha256": model_hash(model),
        "state": prep.state.kind,
        "frame": {"crs": frame.crs if frame else None, "target_xy": list(prep.target_xy),
                  "target_latlon": [frame.origin_lat, frame.origin_lon] if frame else None,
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
        "rho0_data": model.rho0_data,
        "axis_weights": options.axis_weights,
        "gmm_init": options.gmm_init,
        "warm_starts": options.warm_starts,
        "gmm_seeding": options.gmm_seeding,
        "rest_at_target": options.rest_at_target,
        "rest_radius": model.rest_radius,
        "warp_layers": model.warp.n_layers if model.warp is not None else 0,
        "warp_lipschitz_bounds": model.warp.lipschitz_bounds() if model.warp is not None else None,
        "speed_envelope": options.speed_envelope,
        "decay_rate_per_s": model.decay_rate,
        "control_period_s": model.control_step.period if model.control_step is not None else None,
        "control_slowdown": model.control_step is not None and model.control_step.slow,
        "disturbance_margin_m_s": model.margin.speed if model.margin is not None else None,
        "corridor_offset_m": options.corridor_offset,
        "corridor_time_s": options.corridor_time if options.corridor_offset is not None else None,
        "corridor_pull_s": model.pull.time if model.pull is not None else None,
        "corridor_pull_pieces": len(model.pull.points) if model.pull is not None else None,
        "no_go": model.no_go.summary() if model.no_go is not None else None,
        "p0_floor": options.p0_floor,
        "corridor_heading_deg": (math.degrees(options.corridor_heading)
                                 if options.corridor_heading is not None and options.corridor_offset is not None else None),
        "J_gmr_alone": r.objective_gmr,
        "J_warm_start": r.objective_warm_start,
        "J_final": r.objective,
        "fit_status": r.status,
        "stopped_by": r.stopped_by,
        "ipopt_status": r.status if r.stopped_by == "Ipopt" else None,  # the stall rule is not an Ipopt status
        "stall_rule": {"stall_tol": options.stall_tol, "stall_iter": options.stall_iter},
        "ipopt_iterations": r.iterations,
        "fit_time_s": r.wall_time,
        "wall_time_s": wall,
        "warnings": list(prep.warnings),
    }


def print_summary(s: dict[str, Any], out: TextIO) -> None:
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
    auto = s.get("gaussians_auto")
    if auto:
        scores = ", ".join(f"K = {k}: {_score_text(v)}" for k, v in auto["heldout_score_mean"].items())
        out.write(f"K chosen by leave-one-demo-out validation: {auto['chosen']} (held-out mean {auto['score']}: {scores}; "
                  f"{auto['wall_time_s']:.0f} s)\n")
        if auto["note"]:
            out.write(f"  {auto['note']}\n")
    start = {"kmeans": "k-means", "time": "equal-duration pieces of the demos",
             "phase": "equal-length pieces of the demos"}[s["gmm_seeding"]]
    out.write(f"K = {s['n_gaussians']} Gaussians (EM from {start}), L = {s['n_asym']} asymmetric terms, rho0 = {s['rho0']:g}"
              + (f" ({s['rho0_data']:g} on the data)" if s.get("rho0_data") is not None else "") + ", "
              f"rest at target {'on' if s['rest_at_target'] else 'off'}"
              + (f" (local, radius {s['rest_radius']:g})" if s.get("rest_radius") is not None else "")
              + f", axis weights {s['axis_weights']}\n")
    extras = [f"speed envelope {s['speed_envelope']:g}x the demos' largest" if s["speed_envelope"] else "",
              f"decay rate {s['decay_rate_per_s']:.3g}/s" if s["decay_rate_per_s"] else "",
              f"decrease against an Euler step of {s['control_period_s']:.3g} s"
              + (" (and slowed to it)" if s.get("control_slowdown") else "") if s.get("control_period_s") else "",
              f"current margin {s['disturbance_margin_m_s']:g} m/s" if s["disturbance_margin_m_s"] else "",
              f"corrective samples {s['corridor_offset_m']:g} m beside the demos, back within {s['corridor_time_s']:g} s"
              + (f" and turned {s['corridor_heading_deg']:g} deg off their heading" if s.get("corridor_heading_deg") else "")
              if s["corridor_offset_m"] else "",
              f"a pull back to the demos' course within {s['corridor_pull_s']:g} s ({s['corridor_pull_pieces']} pieces)"
              if s.get("corridor_pull_s") else "",
              f"P0 eigenvalues at least {s['p0_floor']:g}" if s.get("p0_floor") else "",
              f"V warped by {s['warp_layers']} layers (Lipschitz bounds "
              f"{', '.join(f'{b:.2f}' for b in s['warp_lipschitz_bounds'])}, each < 1)" if s.get("warp_layers") else "",
              f"keeps out of the no-go zones of {Path(s['no_go']['source']).name} ({s['no_go']['segments']} edges, "
              f"clearance {s['no_go']['clearance']:g} m)" if s.get("no_go") else ""]
    if any(extras):
        out.write("guidance: " + ", ".join(e for e in extras if e) + "\n")
    if s["corridor_offset_m"]:
        out.write("  (J below includes the corrective samples)\n")
    out.write(f"J (internal units): GMR alone {s['J_gmr_alone']:.5g}, warm start {s['J_warm_start']:.5g}, "
              f"final {s['J_final']:.5g}\n")
    rule = s["stall_rule"]
    how = (f"stopped by clfgmr's stall rule (J improved by less than {rule['stall_tol']:g} over the last "
           f"{rule['stall_iter']} iterations), not by the solver's own convergence test"
           if s["stopped_by"] == "stall rule" else f"Ipopt stopped: {s['ipopt_status']}" if s["stopped_by"] == "Ipopt"
           else f"{s['stopped_by']} stopped: {s['fit_status']}")
    out.write(f"fit: {how}; {s['ipopt_iterations']} iterations, {s['fit_time_s']:.1f} s "
              f"(total {s['wall_time_s']:.1f} s)\n")
    out.write(f"model written to {s['model']} (sha256 {s['model_sha256'][:16]}...)\n")


@dataclass(frozen=True)
class AutoGaussians:
    """``--gaussians auto``: choose K among ``choices`` by leave-one-demo-out validation
    (:func:`clfgmr.vessel.select_log`) on ``scheduler``."""

    choices: tuple[int, ...] = AUTO_GAUSSIANS
    scheduler: Any = "local"


def _chosen(log: VesselLog, prep_opts: PrepOptions, fit_opts: FitOptions, auto: AutoGaussians, err: TextIO,
            show_progress: bool, quiet: bool) -> tuple[GuidanceModel, PreparedLog, dict[str, Any]]:
    reporter = Reporter(err, show_progress)
    with reporter.steps(f"choosing K among {', '.join(map(str, auto.choices))} (fits)") as bar:
        selection, prep = vessel.select_log(
            log, [{"n_gaussians": k} for k in auto.choices], prep_opts, fit_opts, scheduler=auto.scheduler,
            progress=bar, on_client=None if quiet else lambda c: err.write(dashboard_message(c) + "\n"))
    if selection.model is None:
        raise FitError("--gaussians auto: no choice of K could be fitted: "
                       + "; ".join(f"K = {r['n_gaussians']}: {r['error']}" for r in selection.rows if r["error"]),
                       "Selection_Failed")
    row = selection.rows[selection.chosen or 0]
    record = {"choices": list(auto.choices), "chosen": selection.model.n_gaussians, "rule": selection.rule,
              "note": selection.note or None, "score": selection.score_name,
              "heldout_score_mean": {str(r["n_gaussians"]): r["heldout_score_mean"] for r in selection.rows},
              "convergence": {str(r["n_gaussians"]): r["convergence"] for r in selection.rows},
              "chosen_heldout_score_mean": row["heldout_score_mean"], "wall_time_s": selection.wall_time_s}
    return selection.model, prep, record


def _score_text(v: float | None) -> str:
    return "failed" if v is None else f"{v:.4g}"


def fit_and_save(log: VesselLog, prep_opts: PrepOptions, fit_opts: FitOptions, output: Path, force: bool,
                 err: TextIO, show_progress: bool, quiet: bool,
                 strict: bool = False, key: bytes | None = None,
                 auto: AutoGaussians | None = None,
                 no_go: tuple[str, float | None] | None = None) -> tuple[GuidanceModel, PreparedLog, dict[str, Any]]:
    """Fit ``log`` (or, with ``auto``, choose K by validation), check rollouts from the demo
    starts, save the model; returns (model, prepared log, summary). Warnings (e.g. large
    end-point corrections, rollouts that miss the berth) go into the summary and, unless
    ``quiet``, to ``err``: they do not stop the fit, except that with ``strict`` a missed berth
    raises :class:`FitError` before anything is written. ``no_go`` (a zones file and the
    clearance, None for the default) puts no-go zones into the model: they are checked against
    the demonstrations first (a demonstration that crosses one is an error)."""
    t0 = time.perf_counter()
    chosen: dict[str, Any] | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if auto is not None:
            model, prep, chosen = _chosen(log, prep_opts, fit_opts, auto, err, show_progress, quiet)
        else:
            with Reporter(err, show_progress).fit() as progress:
                model, prep = vessel.fit_log(log, prep_opts, fit_opts, progress)
    if no_go is not None:
        zones = _checked_zones(no_go, prep, model)
        model = dataclasses.replace(model, no_go=zones.modulation(_plane(model), corridor=model.pull))
    cert = certify(model, n_points=FIT_POINTS)  # the cheap part of `clfgmr check`, kept in the model
    model = dataclasses.replace(model, metadata={**dict(model.metadata), "certificate": cert.record()})
    # distance to the target after 2x each demo's duration, from each demo's start
    distances = [float(distance_to_target(model, r[-1])) for r in reproduce(model, prep.demos, horizon=2.0)]
    missed = missed_arrivals(prep.demos.labels, distances)
    if strict and missed:
        raise FitError("the model misses the berth: " + "; ".join(missed), "Missed_Berth")
    save_model(model, output, force=force, key=key)
    result = summary(model, prep, fit_opts, str(output), time.perf_counter() - t0, distances)
    result["certificate"] = cert.record()
    if chosen is not None:
        result["gaussians_auto"] = chosen
    result["warnings"] += [str(w.message) for w in caught] + missed
    if not cert.passed:
        result["warnings"].append(f"the model's certificate failed ({', '.join(c.name for c in cert.failed)}; "
                                  f"clfgmr check {output} for the worst states): export-c refuses it without --force")
    if not quiet:
        for w in result["warnings"]:
            err.write(f"clfgmr: warning: {w}\n")
    return model, prep, result


def _plane(model: GuidanceModel) -> tuple[int, int]:
    plane = model.state.plane
    if plane is None:
        raise UsageError(f"--no-go needs a state with an east/north plane; {model.state.kind!r} has none")
    return plane


def _checked_zones(no_go: tuple[str, float | None], prep: PreparedLog, model: GuidanceModel | None = None) -> NoGoZones:
    """The zones of ``no_go`` in the prepared log's frame, refused if they contain the berth or
    a demonstration crosses them (warnings for demonstrations within the clearance)."""
    if prep.local_frame is None:
        raise UsageError("--no-go needs a lat/lon log (the zones are in lat/lon)")
    if prep.state.plane is None:
        raise UsageError(f"--no-go needs a state with an east/north plane; {prep.state.kind!r} has none")
    zones = vessel.read_no_go(no_go[0], prep.local_frame, clearance=no_go[1])
    for w in check_zones(zones, prep.demos, prep.local_frame, prep.state.plane):
        warnings.warn(w, stacklevel=2)
    return zones


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    if args.output is None:
        args.output = str(Path(args.demos[0]).with_suffix("")) + ".model.json"
    check_writable(args.output, args.force)
    key = key_from(args)
    prep_opts = prep_options_of(args)
    fit_opts = fit_options_of(args, prep_opts.state)
    with Reporter(err, not (args.quiet or args.json)).task("reading the log"):
        log = read_log(args.demos, log_columns(args))
    auto = AutoGaussians(scheduler=scheduler_of(args)) if args.gaussians == "auto" else None
    if auto is None and args.scheduler is not None:
        raise UsageError("--scheduler is for --gaussians auto (a single fit runs in this process)")
    if auto is not None:
        require_dask(auto.scheduler, "--gaussians auto")
    no_go = None
    if args.no_go is not None:  # checked before the fit: bad zones fail fast
        no_go = (args.no_go, no_go_clearance(args))
        with Reporter(err, not (args.quiet or args.json)).task("checking the no-go zones"):
            _checked_zones(no_go, vessel.prepare_log(log, prep_opts))
    elif args.clearance is not None or args.beam is not None:
        raise UsageError("--clearance and --beam need --no-go FILE")
    _, _, result = fit_and_save(log, prep_opts, fit_opts, Path(args.output), args.force, err,
                                show_progress=not (args.quiet or args.json), quiet=args.quiet, strict=args.strict,
                                key=key, auto=auto, no_go=no_go)
    if args.json:
        out.write(dumps(result) + "\n")
    elif not args.quiet:
        print_summary(result, out)
    return EXIT_OK
