"""Quick start from Python on the bundled harbour-entry log: fit, check, draw, export C.

Runs from an installed copy (``pip install clfgmr`` or ``pip install -e .``): it needs nothing
but the package and its bundled example. ``python examples/quickstart.py [-o FOLDER] [--force]``
writes the model, a figure and the C sources into FOLDER (default ./clfgmr-quickstart).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from clfgmr import FitProgress, save_model
from clfgmr.codegen import export_c
from clfgmr.data import example_path
from clfgmr.metrics import convergence_from_random_starts, evaluate_demos
from clfgmr.plot import field_figure, save_figure, sea_figure
from clfgmr.vessel import PrepOptions, fit_log, read_log


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", default="clfgmr-quickstart", help="folder to write into")
    parser.add_argument("--force", action="store_true", help="overwrite existing files there")
    args = parser.parse_args(argv)
    folder = Path(args.output)
    folder.mkdir(parents=True, exist_ok=True)

    log = read_log([example_path("entry")])  # lat/lon + heading, 10 Hz, 3 runs (simulated)
    print(f"{len(log.tracks)} demos from {example_path('entry').name}")

    def show(p: FitProgress) -> None:  # the library reports, the caller decides how to show it
        if p.iteration % 20 == 0:
            print(f"\r  {p.stage:>16s} iteration {p.iteration:4d}  J = {p.objective:.5g}  {p.elapsed:5.1f} s", end="", flush=True)

    t0 = time.perf_counter()
    model, prep = fit_log(log, PrepOptions(state="xy"), progress=show)  # the vessel defaults: rest, envelope, ...
    print(f"\nfitted {model!r} in {time.perf_counter() - t0:.1f} s")

    for s in evaluate_demos(model, prep.demos):
        print(f"  {s.label}: SEA {s.sea:8.0f} m²   Vrms {s.vrms:.3f} m/s   ends {s.final_distance_5x:.2f} m from the berth")
    conv = convergence_from_random_starts(model, prep.demos, n_starts=500)
    print(f"  random starts: {100 * conv.fraction:.1f} % of {conv.n_starts} arrive (within {conv.tolerance:.1f} m), "
          f"checked in {conv.wall_time:.1f} s")
    print(f"  commanded velocity at the berth: {model.velocity(np.zeros((1, 2)))[0]} m/s")

    # two figures side by side on one page, through the matplotlib ax= convention
    fig = Figure(figsize=(14, 6.5), layout="constrained")
    left, right = fig.subplots(1, 2)
    field_figure(model, prep.demos, ax=left)
    sea_figure(model, prep.demos, ax=right)
    save_figure(fig, folder / "quickstart.png", force=args.force)
    save_model(model, folder / "model.json", force=args.force)
    c = export_c(model, folder / "c", prefix="harbour_law", force=args.force)
    print(f"wrote {folder / 'model.json'}, {folder / 'quickstart.png'} and C in {c.directory} "
          f"(make -C {c.directory}; echo '120 80' | {c.directory}/harbour_law_demo)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
