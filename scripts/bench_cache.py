#!/usr/bin/env python
"""What the kept compiled functions save: commands with an empty cache folder ("cold") and with
the folder the cold run left ("warm"), each a fresh process, alternating.

    python scripts/bench_cache.py                     # 3 rounds
    python scripts/bench_cache.py --repeat 1 --states xy

Commands, on the bundled log (one model per state, fitted once beforehand with the CLI's
defaults, outside the timings):

* ``fit``: ``clfgmr fit LOG --state S`` (the CLI's defaults; its joint stages' Jacobian has no
  data in it, so a fit of the same structure reuses it);
* ``evaluate``: ``clfgmr evaluate MODEL LOG --json`` (1000 random starts: the model's RK4 step);
* ``simulate``: ``clfgmr simulate MODEL --from-demos LOG`` (the reproductions of the demos);
* ``fit 2-D``: the LASA 2-D case of ``scripts/bench_fit.py`` (``fit()`` in Python, K = 5).

Printed per command: the median wall time of the whole process cold and warm, and whether the
outputs are the same (the model's numbers; evaluate's JSON without times and paths; simulate's
CSV byte for byte). A round is: empty the folder, run cold, run warm.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # problems/ lives at the repository root

import argparse
import json
import os
import shutil
import statistics
import subprocess
import tempfile
import time

import numpy as np

from clfgmr.data import example_path

FIT_2D = ("import warnings, sys; sys.path.insert(0, sys.argv[1]); warnings.simplefilter('ignore');"
          "from clfgmr import fit, save_model; from problems.lasa import load_shape;"
          "save_model(fit(load_shape('Angle', [0, 1, 2]), n_gaussians=5, n_asym=1, rho0=0.1, random_state=0), sys.argv[2], force=True)")


def model_numbers(path: Path) -> bytes:
    from clfgmr import load_model

    m = load_model(path)
    return np.ascontiguousarray(m.gmm.means).tobytes() + np.asarray(m.p0).tobytes() + np.asarray(m.p_asym).tobytes()


def without_times(text: str) -> object:
    def clean(value: object) -> object:
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items() if "time" not in k and "path" not in k and "file" not in k}
        if isinstance(value, list):
            return [clean(v) for v in value]
        return value

    return clean(json.loads(text))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--states", nargs="*", default=["xy", "xyh"])
    ap.add_argument("--commands", nargs="+", choices=["fit", "evaluate", "simulate", "fit-2d"],
                    default=["fit", "evaluate", "simulate", "fit-2d"])
    args = ap.parse_args()
    log = example_path("entry")
    py = sys.executable
    root = str(Path(__file__).resolve().parents[1])
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cache = tmp / "cache"
        models = {}
        for state in args.states if {"evaluate", "simulate"} & set(args.commands) else []:  # fitted once
            models[state] = tmp / f"model_{state}.json"
            subprocess.run([py, "-m", "clfgmr", "fit", str(log), "--state", state, "-o", str(models[state]), "--quiet"],
                           check=True, env={**os.environ, "CLFGMR_JIT_CACHE": "0"})
        commands: dict[str, tuple[list[str], Path, str]] = {}
        for state in args.states:
            commands[f"fit {state}"] = ([py, "-m", "clfgmr", "fit", str(log), "--state", state, "--quiet", "--force", "-o"],
                                        tmp / f"fit_{state}.json", "model")
            if state not in models:
                continue
            commands[f"evaluate {state}"] = ([py, "-m", "clfgmr", "evaluate", str(models[state]), str(log), "--json"],
                                             tmp / f"evaluate_{state}.out", "json")
            commands[f"simulate {state}"] = ([py, "-m", "clfgmr", "simulate", str(models[state]), "--from-demos", str(log),
                                              "--quiet", "--force", "-o"], tmp / f"simulate_{state}.csv", "bytes")
        commands["fit-2d LASA"] = ([py, "-c", FIT_2D, root], tmp / "fit_2d.json", "model")
        commands = {name: c for name, c in commands.items() if name.split()[0] in args.commands}
        print(f"{args.repeat} rounds of (empty cache folder, cold, warm), each a fresh process", flush=True)
        rows = []
        for name, (cmd, out, kind) in commands.items():
            walls: dict[str, list[float]] = {"cold": [], "warm": []}
            outputs: dict[str, list[object]] = {"cold": [], "warm": []}
            for _ in range(args.repeat):
                shutil.rmtree(cache, ignore_errors=True)
                for which in ("cold", "warm"):
                    full = cmd + [str(out)] if kind != "json" else cmd
                    t0 = time.perf_counter()
                    proc = subprocess.run(full, capture_output=True, text=True,
                                          env={**os.environ, "CLFGMR_JIT_CACHE": str(cache)})
                    walls[which].append(time.perf_counter() - t0)
                    if proc.returncode != 0:
                        raise SystemExit(f"{name} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
                    outputs[which].append(model_numbers(out) if kind == "model" else
                                          without_times(proc.stdout) if kind == "json" else out.read_bytes())
                print(f"  {name:18s} cold {walls['cold'][-1]:6.2f} s  warm {walls['warm'][-1]:6.2f} s", flush=True)
            same = all(o == outputs["cold"][0] for o in outputs["cold"] + outputs["warm"])
            rows.append((name, statistics.median(walls["cold"]), statistics.median(walls["warm"]), same))
    print("\n| command | cold: median wall [s] | warm: median wall [s] | saved | same output |")
    print("| --- | --- | --- | --- | --- |")
    for name, cold, warm, same in rows:
        print(f"| {name} | {cold:.2f} | {warm:.2f} | {cold - warm:.2f} s ({1 - warm / cold:.0%}) | {'yes' if same else 'no'} |")


if __name__ == "__main__":
    main()
