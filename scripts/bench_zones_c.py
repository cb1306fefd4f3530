#!/usr/bin/env python
"""What the no-go zones cost in the generated C, against the number of vertices of the harbour.

    python scripts/bench_zones_c.py                         # the bundled scene, its harbour at 1x, 2x, 4x the vertices
    python scripts/bench_zones_c.py --scene basin --densify 1 2

The scene's log is fitted with the CLI's defaults (xy, or ``--state``), as ``bench_port.py``
does; its harbour (``port_harbour.geojson``, the generator's land) is read with the default
clearance and each edge split into ``k`` equal edges for each factor ``k`` of ``--densify``:
the same land, drawn with ``k`` times the vertices (more edges near every point, as a finer
survey of the same coast would give). For each, the model with those zones in its field is
exported, and every model's ``velocity`` (without zones and with each harbour, all in one run,
interleaved: bench_port's ``_c_timings``, -O2) is timed on two sets of states: the Python
rollouts' states (RK4 at 2p from 200 random starts outside the zones) and the states of the data
box where the zones act (the worst case). Printed: vertices, grid cells, distinct edge sets and
the largest, C source size, ns per call (medians of 15) and the median of the paired
differences to the model without zones, and callgrind's exact instructions per call. With
``--no-pull`` also the model without its corridor pull (the vessel default's most costly term;
not the fitted law), without and with each harbour.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import argparse
import dataclasses
import statistics
import tempfile
import time

import numpy as np
from bench_port import _c_timings, fit_scene, scene_log

from clfgmr.certify import data_box
from clfgmr.data import example_path
from clfgmr.vessel import read_no_go
from clfgmr.zones import NoGoZones, edge_grid, random_starts_outside
from problems.port.generator import SCENES, generate


def densified(zones: NoGoZones, k: int) -> NoGoZones:
    """The same zones with every edge split into ``k`` equal edges."""
    def ring(r: np.ndarray) -> np.ndarray:
        r = np.asarray(r, dtype=float)
        closed = np.allclose(r[0], r[-1])
        pts = r[:-1] if closed else r
        nxt = np.roll(pts, -1, axis=0)
        t = np.arange(k)[None, :, None] / k
        out = (pts[:, None, :] + t * (nxt - pts)[:, None, :]).reshape(-1, 2)
        return np.vstack([out, out[:1]]) if closed else out

    polys = tuple((ring(ext), tuple(ring(h) for h in holes)) for ext, holes in zones.polygons)
    return NoGoZones(polys, zones.clearance, zones.names, zones.source, zones.sha256)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="entry", choices=sorted(SCENES))
    parser.add_argument("--state", default="xy", choices=["xy", "xyh"])
    parser.add_argument("--densify", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--no-pull", action="store_true",
                        help="also the model without its corridor pull (not the fitted law: what the zones cost on a "
                             "cheap field), without zones and with each harbour (no corridor reference then)")
    args = parser.parse_args()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        files = generate(work / args.scene, SCENES[args.scene]) if args.scene != "entry" else {"harbour": example_path("harbour")}
        model, prep, wall = fit_scene(scene_log(args.scene, work), args.state)
        base = read_no_go(files["harbour"], prep.local_frame)
        plane = model.state.plane or (0, 1)
        print(f"scene {args.scene}, {args.state}: fit {wall:.1f} s; clearance {base.clearance:g} m", flush=True)
        models = {"without": model}
        info = {}
        nopull = dataclasses.replace(model, pull=None)
        if args.no_pull:
            models["no pull, without"] = nopull
        for k in args.densify:
            zones = densified(base, k)
            variants = [(f"x{k}", model)] + ([(f"no pull, x{k}", nopull)] if args.no_pull else [])
            for name, m in variants:
                mz = dataclasses.replace(m, no_go=zones.modulation(plane, corridor=m.pull))
                loop = mz.loop_settings().modulation
                assert loop is not None
                grid = edge_grid(loop.segments, loop.cutoff())
                models[name] = mz
                info[name] = (len(loop.segments), grid.shape[0] * grid.shape[1], len(grid.subsets),
                              max(len(s) for s in grid.subsets))
        worst = models[f"x{max(args.densify)}"]
        starts = random_starts_outside(base, worst, prep.demos, 200)
        durations = [float(t[-1] - t[0]) for t in prep.demos.times]
        steps = int(np.ceil(3 * max(durations) / (2 * prep.dt)))
        paths = worst.rollout(starts, 2 * prep.dt, steps)[:, ::10].reshape(-1, model.n_dims)
        paths = paths[np.all(np.isfinite(paths), axis=1)][:4000]
        lo, hi = data_box(model)
        box = np.random.default_rng(0).uniform(lo, hi, (20_000, model.n_dims))
        acts = np.zeros(len(box), dtype=bool)
        f0 = model.velocity(box)
        for name, m in models.items():
            if name.startswith("x"):
                acts |= np.any(m.velocity(box) != f0, axis=1)
        sets = {"paths": paths, "walls": box[acts][:2000]}
        print(f"timing {len(models)} exports on {len(paths)} path states and {int(min(acts.sum(), 2000))} states where "
              f"the zones act ({100 * acts.mean():.0f} % of the box)...", flush=True)
        runs, counts = _c_timings(models, sets, work)
        sizes = {name: (work / f"timer{i}" / "clfgmr_model_casadi.c").stat().st_size / 1024 for i, name in enumerate(models)}
    print()
    print("| harbour | edges | cells | edge sets (largest) | C source [KiB] | ns/call paths; walls | ns added paths; walls "
          "| instructions/call paths; walls | instructions added walls |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in models:
        med = {s: statistics.median(runs[(name, s)]) for s in sets}
        ref = "no pull, without" if name.startswith("no pull") else "without"
        add = {s: statistics.median(np.subtract(runs[(name, s)], runs[(ref, s)])) for s in sets}
        ir = {s: counts.get((name, s), float("nan")) for s in sets}
        ir_add = ir["walls"] - counts.get((ref, "walls"), float("nan"))
        edges, cells, subsets, largest = info.get(name, (0, 0, 0, 0))
        label = name.replace("without", "no zones") if name.endswith("without") else f"{name} vertices"
        print(f"| {label} | {edges} | {cells} | {subsets} ({largest}) | {sizes[name]:.0f} | {med['paths']:.0f}; {med['walls']:.0f} "
              f"| {add['paths']:.0f}; {add['walls']:.0f} | {ir['paths']:.0f}; {ir['walls']:.0f} | {ir_add:+.0f} |")
    print(f"\n(measured in {time.perf_counter() - t_start:.0f} s; `python {' '.join(sys.argv)}`)")


if __name__ == "__main__":
    main()
