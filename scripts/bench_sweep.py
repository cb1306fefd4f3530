#!/usr/bin/env python
"""One sweep, serial and on a Dask LocalCluster: wall time side by side, and the same results.

    python scripts/bench_sweep.py                   # the bundled log thinned to 1 Hz, K 3,5,8 x L 0,1,2: 36 fits
    python scripts/bench_sweep.py --full --gaussians 3,5 --asym 0,1 --repeat 1   # the bundled log at full rate

Both runs go through :func:`clfgmr.vessel.select_log` with the vessel defaults and no cache:
``serial`` fits one configuration after the other in this process (each fit's Jacobian map on
both cores, as ``clfgmr fit`` does), ``serial-1`` the same on one thread (``CLFGMR_THREADS=1``, one
core: the cluster's unit of work), ``local`` on a LocalCluster of one single-threaded process
per core (the cluster's start-up is inside its time). Printed: median wall time of each, the
speed-up, and whether every figure of the table (all but the fit times) and the chosen model's
hash are identical.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import os
import statistics
import tempfile
import time

from clfgmr import model_hash
from clfgmr._threads import THREADS_ENV
from clfgmr.cli.sweep import parse_floats, parse_ints
from clfgmr.data import example_path
from clfgmr.selection import grid
from clfgmr.vessel import read_log, select_log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="the bundled log at its full rate (default: thinned to 1 Hz)")
    ap.add_argument("--gaussians", default="3,5,8")
    ap.add_argument("--asym", default="0:2")
    ap.add_argument("--rho0", default="0.1")
    ap.add_argument("--starts", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    src = example_path("entry")
    with tempfile.TemporaryDirectory() as tmp:
        path = src
        if not args.full:
            lines = src.read_text().splitlines()
            path = Path(tmp) / "entry_1hz.csv"
            path.write_text("\n".join([lines[0]] + lines[1::10]) + "\n")
        log = read_log([path])
        configs = grid(n_gaussians=parse_ints(args.gaussians, "--gaussians", 1), n_asym=parse_ints(args.asym, "--asym", 0),
                       rho0=parse_floats(args.rho0, "--rho0"))
        times: dict[str, list[float]] = {"serial": [], "serial-1": [], "local": []}
        tables: dict[str, list[object]] = {}
        for _ in range(args.repeat):
            for name in times:  # alternately, so that a busy moment hits all
                if name == "serial-1":
                    os.environ[THREADS_ENV] = "1"
                t0 = time.perf_counter()
                sel, _ = select_log(log, configs, scheduler=name.split("-")[0], n_starts=args.starts)
                times[name].append(time.perf_counter() - t0)
                os.environ.pop(THREADS_ENV, None)
                rows = [{k: v for k, v in r.items() if k != "fit_time_s_full"} for r in sel.rows]
                tables.setdefault(name, []).append((rows, model_hash(sel.model) if sel.model else None))
    n_fits = len(configs) * (len(log.tracks) + 1)
    serial, serial1, local = (statistics.median(times[k]) for k in ("serial", "serial-1", "local"))
    same = all(t == tables["serial"][0] for runs in tables.values() for t in runs)
    print(f"command: python scripts/bench_sweep.py {' '.join(sys.argv[1:])}")
    print(f"{'full rate' if args.full else '1 Hz'} bundled log, {len(configs)} configurations, {n_fits} fits, "
          f"{args.repeat} runs each")
    print("| scheduler | median wall [s] | runs [s] |")
    print("| --- | --- | --- |")
    for key, name in (("serial", "serial (fits' maps on every core)"), ("serial-1", "serial, one thread"),
                      ("local", "local cluster, 1 process per core")):
        print(f"| {name} | {statistics.median(times[key]):.1f} | {', '.join(f'{t:.1f}' for t in times[key])} |")
    print(f"speed-up of the cluster: {serial / local:.2f}x over serial, {serial1 / local:.2f}x over serial on one thread; "
          f"identical tables and chosen model in every run: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
