"""``clfgmr demo``: fit the bundled example and write model, summary and figure."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any, TextIO

from .._files import check_writable, write_json
from ..data import example_path
from ..errors import OutputExistsError, UsageError
from ..plot import overview_figure, save_figure
from ..vessel import PrepOptions, fit_options_for, read_log, read_no_go
from ._common import EXIT_OK, parents, rounded
from ._progress import Reporter
from .evaluate import evaluation
from .fit import fit_and_save, print_summary

__all__ = ["add", "run"]

#: Random starts of the demo's convergence check.
DEMO_STARTS = 300


def add(sub: Any) -> None:
    p = sub.add_parser("demo", help="fit the bundled example and write model, summary and figure",
                       parents=[parents["force"], parents["quiet"]])
    p.add_argument("-o", "--output", default="clfgmr-demo", help="folder (default: ./clfgmr-demo)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    folder = Path(args.output)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"{folder}: exists and is not a directory")
    files = {"model": folder / "model.json", "summary": folder / "summary.json", "figure": folder / "overview.png"}
    existing = [str(p) for p in files.values() if p.exists()]
    if existing and not args.force:
        raise OutputExistsError(f"{existing[0]}: already exists", existing)
    folder.mkdir(parents=True, exist_ok=True)
    for p in files.values():
        check_writable(p, True)
    source = example_path("entry")
    if not args.quiet:
        out.write(f"clfgmr demo: fitting the bundled SIMULATED harbour-entry log {source.name} "
                  "(3 pilot runs of a 10 m boat, lat/lon + heading, 10 Hz)\n")
    t0 = time.perf_counter()
    fit_opts = fit_options_for("xy", n_gaussians=5, n_asym=1)
    model, prep, summary = fit_and_save(read_log([source]), PrepOptions(state="xy"), fit_opts, files["model"], True,
                                        err, show_progress=not args.quiet, quiet=args.quiet)
    reporter = Reporter(err, not args.quiet)
    # the simulated harbour's land, drawn and checked: this model is fitted without it (fit --no-go puts it in)
    zones = read_no_go(example_path("harbour"), prep.local_frame)
    summary["evaluation"] = evaluation(model, prep.demos, DEMO_STARTS, True, reporter, zones, prep.local_frame)
    write_json(files["summary"], rounded(summary), force=True, strict=False)
    with reporter.stages("figure", ["drawing", "writing"]) as stage:
        stage("drawing")
        fig = overview_figure(model, prep.demos, title="clfgmr demo: SIMULATED harbour entry (east/north metres from the berth)",
                              zones=zones)
        stage("writing")
        save_figure(fig, files["figure"], force=True)
    if not args.quiet:
        print_summary(summary, out)
        conv = summary["evaluation"]["convergence"]
        out.write(f"random starts: {100 * conv['fraction']:.0f} % of {conv['n_starts']} reach the target "
                  f"(within {conv['tolerance_m']:.1f} m; checked in {conv['wall_time_s']:.1f} s)\n")
        corr = [d["correction_percent"] for d in summary["evaluation"]["demos"]]
        terms = ["the guarantee"] + [name for name, term in (("the speed envelope", model.envelope), ("the pull", model.pull),
                                                             ("the current margin", model.margin), ("the no-go zones", model.no_go))
                                     if term is not None]
        listed = ", ".join(terms[:-1]) + " and " + terms[-1] if len(terms) > 1 else terms[0]
        out.write(f"the law changes the GMR's velocity at the pilot's samples by {min(corr):.1f}-{max(corr):.1f} % of "
                  f"the pilot's speed (RMS per run: {listed})\n")
        climbs = (d["climbs_v_percent"] for d in summary["evaluation"]["demos"])
        climb = [c for c in climbs if isinstance(c, float) and math.isfinite(c)]
        if climb:  # (a run that never moves off the target has none)
            out.write(f"the pilot's runs climb the law's Lyapunov function V at {min(climb):.1f}-{max(climb):.1f} % of their "
                      "samples (where they do, the law cannot follow them)\n")
        rs = summary["evaluation"]["no_go"]["random_starts"]
        out.write(f"harbour ({example_path('harbour').name}): {100 * rs['fraction_entering']:.0f} % of {rs['n_starts']} random "
                  f"starts on the water enter the land or its {zones.clearance:g} m clearance (this model does not know "
                  "the harbour: clfgmr fit --no-go puts it into the field)\n")
        out.write(f"wrote {files['model']}, {files['summary']}, {files['figure']} in {time.perf_counter() - t0:.1f} s\n")
    return EXIT_OK
