"""``clfgmr evaluate``: SEA, Vrms, DTW, final distances and random-start convergence."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any, TextIO

from ..demos import Demonstrations
from ..errors import UsageError
from ..metrics import MAX_STARTS, convergence_from_random_starts, evaluate_demos
from ..model import GuidanceModel
from ..modelfile import model_hash
from ..vessel import options_for_model, prepare_log, read_log
from ._common import EXIT_OK, columns, load, parents

__all__ = ["add", "run", "evaluation"]


def add(sub: Any) -> None:
    p = sub.add_parser("evaluate", help="SEA, Vrms, DTW, final distances and random-start convergence",
                       parents=[parents["json"], parents["columns"], parents["signature"]])
    p.add_argument("model", help="model file (JSON)")
    p.add_argument("demos", nargs="+", help="CSV log file(s) to evaluate on")
    p.add_argument("--starts", type=int, default=1000, help="random starts for the convergence check (default: 1000)")
    p.set_defaults(run=run)


def evaluation(model: GuidanceModel, demos: Demonstrations, n_starts: int, geodetic: bool) -> dict[str, Any]:
    """The evaluation report (JSON-able)."""
    scores = evaluate_demos(model, demos)
    conv = convergence_from_random_starts(model, demos, n_starts=n_starts)
    r = model.fit_result
    fit_part = None
    if r is not None:
        fit_part = {"J_gmr_alone": r.objective_gmr, "J_warm_start": r.objective_warm_start, "J_final": r.objective,
                    "ipopt_status": r.status, "iterations": r.iterations, "fit_time_s": r.wall_time}
    return {
        "model_sha256": model_hash(model),
        "state": model.state.kind,
        "demos": [
            {**dataclasses.asdict(s), **({"sea_km2": s.sea / 1e6} if geodetic and s.sea is not None else {})}
            for s in scores
        ],
        "convergence": {"n_starts": conv.n_starts, "fraction": conv.fraction, "tolerance": conv.tolerance,
                        "horizon_s": conv.horizon, "worst_final_distance": conv.worst_distance},
        "fit": fit_part,
    }


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    model = load(args)
    prep = prepare_log(read_log(args.demos, columns(args)), options_for_model(model))
    if not 1 <= args.starts <= MAX_STARTS:
        raise UsageError(f"--starts must be within 1..{MAX_STARTS}, got {args.starts}")
    report = evaluation(model, prep.demos, args.starts, prep.local_frame is not None)
    if args.json:
        out.write(json.dumps(report, indent=1) + "\n")
        return EXIT_OK
    u = model.state.unit(0) or "m"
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
