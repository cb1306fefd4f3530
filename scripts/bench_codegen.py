"""Benchmark: one call of the exported C ``PREFIX_velocity`` versus Python/CasADi evaluation.

    python scripts/bench_codegen.py [--repeat 101] [--calls 20000] [--fitted] [--instructions]
    python scripts/bench_codegen.py --model a.json b.json     # model files, e.g. with and without a term
    python scripts/bench_codegen.py --model a.json --baseline /path/to/other/checkout [--rounds 20]

Prints, per model (2-D K=5 L=1 and 3-D K=12 L=1), the median time of one ``PREFIX_velocity``
call measured inside a C loop (compiled with the Makefile's ``-O2`` and with ``-O3
-march=native``), one call of ``model.velocity(x)`` from Python, and the per-point cost of a
batched ``model.velocity(X)`` (CasADi map over 10^4 points) and of a vectorised numpy
implementation. The models have random valid parameters (``problems.toy.random_model``)
unless ``--fitted`` (a 2-D LASA fit and a short 3-D fit): evaluation cost does not depend on the
values, only on d, K and L.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # problems/ lives at the repository root

import argparse
import re
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from clfgmr.codegen import compile_c, export_c
from problems.toy import random_model

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "PREFIX.h"
#define NSTATES 1024
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
int main(int argc, char **argv)
{
    long calls = atol(argv[1]); int repeat = atoi(argv[2]), r, i, j;
    static double xs[NSTATES][PREFIX_NX];
    double v[PREFIX_NX], sink = 0.0;
    FILE *f = fopen(argv[3], "r");
    for (i = 0; i < NSTATES; ++i) for (j = 0; j < PREFIX_NX; ++j) if (fscanf(f, "%lf", &xs[i][j]) != 1) return 2;
    fclose(f);
    for (r = 0; r < repeat; ++r) {
        long k; double t0 = now();
        for (k = 0; k < calls; ++k) { PREFIX_velocity(xs[k & (NSTATES - 1)], v); sink += v[0]; }
        printf("%.3f\n", 1e9 * (now() - t0) / calls);
    }
    fprintf(stderr, "%g\n", sink);
    return 0;
}
"""


def _harness(model, tmp: Path, flags: list[str], tag: str, states: np.ndarray) -> tuple[Path, Path]:
    out = tmp / tag
    export_c(model, out, prefix="bench_model", force=True)
    np.savetxt(out / "states.txt", states, fmt="%.17g")
    (out / "harness.c").write_text(HARNESS.replace("PREFIX", "bench_model"))
    return compile_c([out / "harness.c", out / "bench_model.c"], out / "harness", flags=flags), out / "states.txt"


def time_c(model, tmp: Path, flags: list[str], calls: int, repeat: int, tag: str, states: np.ndarray) -> float:
    exe, data = _harness(model, tmp, flags, tag, states)
    proc = subprocess.run([str(exe), str(calls), str(repeat), str(data)], capture_output=True, text=True, check=True)
    return statistics.median(float(s) for s in proc.stdout.split())


def instructions_c(model, tmp: Path, flags: list[str], tag: str, states: np.ndarray) -> float | None:
    """Machine instructions per ``velocity`` call under valgrind's callgrind (deterministic, where
    this VM's clock drifts): the count of 2048 calls less that of 1024 (the set once more), over
    1024. None without valgrind."""
    if shutil.which("valgrind") is None:
        return None
    exe, data = _harness(model, tmp, flags, tag, states)
    return _instructions_of(exe, data, tmp / tag)



def numpy_velocity(model, x: np.ndarray) -> np.ndarray:
    """Vectorised numpy closed-loop field (an independent implementation, as in the tests)."""
    s = model.scaling
    xi = x / s.position_scale
    reg = model.gmm.to_regression()
    d = model.n_dims
    logw = []
    for pk, mu, w in zip(reg.priors, reg.mu_x, reg.precision_chol):
        z = (xi - mu) @ w.T
        logw.append(np.log(pk) + np.sum(np.log(np.diag(w))) - 0.5 * np.sum(z * z, axis=1))
    logw = np.array(logw)
    g = np.exp(logw - logw.max(axis=0))
    g /= g.sum(axis=0)
    vh = sum(g[k][:, None] * (xi @ reg.gains[k].T + reg.offsets[k]) for k in range(len(reg.priors)))
    grad = 2 * xi @ model.p0
    for p, mu in zip(model.p_asym, model.mu_asym):
        sig = np.maximum(np.sum(xi * ((xi - mu) @ p), axis=1), 0)
        grad = grad + 2 * sig[:, None] * ((2 * xi - mu) @ p)
    a = np.sum(grad * vh, axis=1)
    b2 = np.sum(grad * grad, axis=1)
    rho = model.rho0 * np.sqrt(a * a + b2 * b2)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = -np.where(b2 > 0, np.maximum(a + rho, 0) / b2, 0)[:, None] * grad
    return (vh + u) * s.velocity_scale[None, :d]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=101)
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--fitted", action="store_true", help="use fitted models instead of random ones")
    parser.add_argument("--instructions", action="store_true",
                        help="also count machine instructions per velocity call (-O2) under valgrind's callgrind")
    parser.add_argument("--model", nargs="+", type=Path, metavar="FILE",
                        help="time these model files instead (C and the CasADi batch; states in their data box + 20 %%)")
    parser.add_argument("--baseline", type=Path, metavar="CHECKOUT",
                        help="with --model: also export each file with the clfgmr of this other checkout (e.g. a "
                             "`git worktree` of the previous commit) and time both C files alternately")
    parser.add_argument("--rounds", type=int, default=20, help="with --baseline: alternating rounds (default 20)")
    args = parser.parse_args()
    if args.baseline is not None:
        if not args.model:
            parser.error("--baseline needs --model")
        if not (args.baseline / "clfgmr" / "__init__.py").is_file():
            parser.error(f"--baseline {args.baseline}: not a checkout of clfgmr (no clfgmr/__init__.py there)")
        compare_checkouts(args.model, args.baseline, args.calls, args.rounds, args.instructions)
        return
    if args.model:
        time_files(args.model, args.calls, args.repeat, args.instructions)
        return
    cases = [("2-D K=5 L=1", 2, 5), ("3-D K=12 L=1", 3, 12)]
    rng = np.random.default_rng(0)
    print(f"median of {args.repeat} repeats; C: {args.calls} calls per repeat cycling over 1024 states in the data box + 20 %")
    print(f"{'model':14s} {'C -O2':>9s} {'C -O3 native':>13s} {'Python 1 call':>14s} {'CasADi batch/pt':>16s} {'numpy batch/pt':>15s}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for label, d, k in cases:
            if args.fitted:
                model = fitted_model(d, k)
            else:
                model = random_model(d, k, 1, seed=1)
            scale = model.scaling.position_scale
            # 1024 states spread over the data region enlarged by 20 % (internal |x_i| <= 1.2)
            states = rng.uniform(-1.2, 1.2, (1024, d)) * scale
            o2 = time_c(model, tmp, ["-std=c99", "-O2"], args.calls, args.repeat, f"o2_{d}", states)
            o3 = time_c(model, tmp, ["-std=c99", "-O3", "-march=native"], args.calls, args.repeat, f"o3_{d}", states)
            if args.instructions:
                count = instructions_c(model, tmp, ["-std=c99", "-O2"], f"ir_{d}", states)
                print(f"{label:14s} instructions per velocity call (-O2, callgrind): "
                      f"{'valgrind not found' if count is None else f'{count:.0f}'}")
            x1 = rng.uniform(-1, 1, d) * scale
            model.velocity(x1)
            single = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                for _ in range(200):
                    model.velocity(x1)
                single.append((time.perf_counter() - t0) / 200)
            xb = rng.uniform(-1, 1, (10000, d)) * scale
            # the numpy twin has the paper's field only: a fit with fit()'s defaults (the gain on the
            # data, the control step) has terms it lacks, and then it is not timed
            twin = all(getattr(model, name) is None for name in
                       ("rho0_data", "control_step", "pull", "envelope", "decay_rate", "margin", "no_go"))
            if twin:  # the numpy timing is only meaningful if it computes the same field
                err = np.max(np.abs(numpy_velocity(model, xb) - model.velocity(xb))) / np.max(np.abs(model.velocity(xb)))
                if not err < 1e-9:
                    raise SystemExit(f"{label}: numpy implementation disagrees with the model (relative error {err:.3g})")
            batch, nump = [], []
            for _ in range(max(3, args.repeat // 3)):
                t0 = time.perf_counter()
                model.velocity(xb)
                batch.append((time.perf_counter() - t0) / len(xb))
                if twin:
                    t0 = time.perf_counter()
                    numpy_velocity(model, xb)
                    nump.append((time.perf_counter() - t0) / len(xb))
            numpy_text = f"{1e9 * statistics.median(nump):13.1f}ns" if nump else f"{'(other terms)':>15s}"
            print(f"{label:14s} {o2:7.1f}ns {o3:11.1f}ns {1e6 * statistics.median(single):11.1f}us"
                  f" {1e9 * statistics.median(batch):14.1f}ns {numpy_text}")


def _model_files(paths: list[Path], rng: np.random.Generator):
    """For each model file: its index, path, model, the centre and half-widths of its data box
    enlarged by 20 % (its internal scale's box when the file has none) and 1024 states drawn
    uniformly in that box, the timed states."""
    from clfgmr import load_model

    for i, path in enumerate(paths):
        model = load_model(path)
        box = model.metadata.get("data_box")
        if box is not None:
            lo, hi = np.array(box["lo"]), np.array(box["hi"])
        else:
            lo, hi = -model.scaling.position_scale, model.scaling.position_scale
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * 1.2
        yield i, path, model, (centre, half), centre + rng.uniform(-1, 1, (1024, model.n_dims)) * half


def time_files(paths: list[Path], calls: int, repeat: int, instructions: bool = False) -> None:
    """C -O2, C -O3 native and the CasADi batch per point for model files (whatever terms they
    have: the field is the file's, so no independent numpy twin here)."""
    print(f"median of {repeat} repeats; C: {calls} calls per repeat cycling over 1024 states in the data box + 20 %")
    print(f"{'model':40s} {'C -O2':>9s} {'C -O3 native':>13s} {'CasADi batch/pt':>16s}")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for i, path, model, (centre, half), states in _model_files(paths, rng):
            o2 = time_c(model, tmp, ["-std=c99", "-O2"], calls, repeat, f"o2_{i}", states)
            o3 = time_c(model, tmp, ["-std=c99", "-O3", "-march=native"], calls, repeat, f"o3_{i}", states)
            if instructions:
                count = instructions_c(model, tmp, ["-std=c99", "-O2"], f"ir_{i}", states)
                print(f"{str(path)[-40:]:40s} instructions per velocity call (-O2, callgrind): "
                      f"{'valgrind not found' if count is None else f'{count:.0f}'}")
            xb = centre + rng.uniform(-1, 1, (10000, model.n_dims)) * half
            batch = []
            for _ in range(max(3, repeat // 3)):
                t0 = time.perf_counter()
                model.velocity(xb)
                batch.append((time.perf_counter() - t0) / len(xb))
            print(f"{str(path)[-40:]:40s} {o2:7.1f}ns {o3:11.1f}ns {1e9 * statistics.median(batch):14.1f}ns")


EXPORT_WITH = """
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import clfgmr
from clfgmr import load_model
from clfgmr.codegen import export_c
if not Path(clfgmr.__file__).resolve().is_relative_to(Path(sys.argv[1]).resolve()):
    sys.exit(f"{sys.argv[1]}: imported clfgmr from {clfgmr.__file__}, not from this checkout")
export_c(load_model(sys.argv[2]), sys.argv[3], prefix="bench_model", force=True)
"""


def compare_checkouts(paths: list[Path], baseline: Path, calls: int, rounds: int, instructions: bool) -> None:
    """Each model file exported by this checkout's clfgmr and by ``baseline``'s, both compiled at
    ``-O2`` with the timing harness and run in alternation (``rounds`` x 7 repeats of ``calls``
    calls each, the same 1024 states, the order swapped every round), so that both see the same
    host: the median time of each and the median of the per-round ratios this / baseline."""
    here = Path(__file__).resolve().parents[1]
    print(f"{rounds} alternating rounds of 7 x {calls} calls; this checkout {here} against {baseline}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for i, path, _, _, states in _model_files(paths, np.random.default_rng(0)):
            exes = {}
            for tag, root in (("baseline", baseline.resolve()), ("this", here)):
                out = tmp / f"{tag}_{i}"
                subprocess.run([sys.executable, "-c", EXPORT_WITH, str(root), str(path), str(out)], check=True)
                np.savetxt(out / "states.txt", states, fmt="%.17g")
                (out / "harness.c").write_text(HARNESS.replace("PREFIX", "bench_model"))
                exes[tag] = (compile_c([out / "harness.c", out / "bench_model.c"], out / "harness",
                                       flags=["-std=c99", "-O2"]), out / "states.txt")
                if instructions:
                    count = _instructions_of(exes[tag][0], exes[tag][1], out)
                    print(f"{str(path)[-40:]:40s} {tag:8s} instructions per call (-O2, callgrind): "
                          f"{'valgrind not found' if count is None else f'{count:.0f}'}")
            times: dict[str, list[float]] = {"baseline": [], "this": []}
            for r in range(rounds):
                for tag in (("baseline", "this") if r % 2 == 0 else ("this", "baseline")):  # ABBA: no side always first
                    exe, data = exes[tag]
                    proc = subprocess.run([str(exe), str(calls), "7", str(data)], capture_output=True, text=True, check=True)
                    times[tag].append(statistics.median(float(v) for v in proc.stdout.split()))
            ratio = statistics.median(a / b for a, b in zip(times["this"], times["baseline"]))
            print(f"{str(path)[-40:]:40s} baseline {statistics.median(times['baseline']):7.1f} ns  "
                  f"this {statistics.median(times['this']):7.1f} ns  median ratio this/baseline {ratio:.3f}")


def _instructions_of(exe: Path, data: Path, out: Path) -> float | None:
    """:func:`instructions_c` for a built harness ``exe`` and its states file (callgrind's output
    into the folder ``out``)."""
    if shutil.which("valgrind") is None:
        return None
    counts = []
    for calls in (1024, 2048):
        run = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out / 'callgrind.out'}",
                              str(exe), str(calls), "1", str(data)], capture_output=True, text=True, check=True)
        found = re.search(r"Collected\s*:\s*(\d+)", run.stderr)
        if found is None:
            return None
        counts.append(int(found.group(1)))
    return (counts[1] - counts[0]) / 1024


def fitted_model(d: int, k: int):
    from clfgmr import fit
    from problems.lasa import load_shape, load_shape_with_heading

    if d == 2:
        return fit(load_shape("Angle", demos=[0, 1, 2]), n_gaussians=k)
    return fit(load_shape_with_heading("Angle", demos=[0, 1, 2], n_points=1000), n_gaussians=k,
               solver="ipopt", hessian="limited-memory", max_iter=200)


if __name__ == "__main__":
    main()
