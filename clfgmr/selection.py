"""Choose K, L and ρ₀ by leave-one-demo-out validation, with the fits run on Dask.

:func:`select` fits every configuration of a grid (overrides of :class:`clfgmr.FitOptions`, e.g.
``grid(n_gaussians=[3, 5, 8], n_asym=[0, 1])``) once per held-out demonstration (fit on the
other M−1, score the held-out one) and once on all M demonstrations (scored by random-start
convergence, and kept as the candidate model). The fits are independent tasks:

* ``scheduler="local"`` (default) runs them on a ``distributed.LocalCluster`` sized to the
  machine, one worker process per core with one thread each (CasADi's mapped evaluations and
  BLAS are held to one thread in a task, so the cores are not oversubscribed);
* ``scheduler="tcp://HOST:PORT"`` (or a ``distributed.Client``) sends the same tasks to an
  existing cluster (dask-jobqueue on Slurm/PBS, Kubernetes, ``dask scheduler`` + ``dask worker``);
* ``scheduler="serial"`` runs them one after the other in this process (no Dask needed).

Tasks carry their data (the demonstrations travel with each task; no shared filesystem is
assumed) and return small JSON-able records (the full fit's model as a model-file document).
With ``cache_dir`` each successful record is stored under the hash of its inputs (data, base
options, configuration, fold, check settings, clfgmr version), so a rerun resumes where an
interrupted one stopped; a worker that dies mid-task is replaced and its task rerun by Dask
(``retries`` more for a task that raised); a configuration whose fit fails is reported in the
table with its error.

The rule (:data:`RULE`): among configurations whose every fit succeeded and whose full fit
brings every random start home, the lowest mean held-out SEA (mean DTW per point for a state
without an east/north plane); configurations within :data:`TIE_TOLERANCE` of it count as tied
and the one with fewest parameters wins. When none converges from every start, the highest
convergence fraction is taken first (and :attr:`Selection.note` says so).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_write, check_writable, write_csv
from ._integrity import canonical
from ._threads import THREADS_ENV, cores
from ._version import __version__
from .demos import Demonstrations
from .errors import UsageError
from .fit import FitOptions, fit
from .metrics import convergence_from_random_starts, distance_to_target, evaluate_demos, reproduce, workspace_size
from .model import GuidanceModel
from .modelfile import model_document, model_from_document
from .state import StateSpace

__all__ = ["grid", "select", "Selection", "RULE", "TIE_TOLERANCE", "SWEEPABLE", "n_parameters", "run_task",
           "dask_client", "write_outputs"]

#: Relative margin within which two mean held-out scores count as tied (the smaller model wins).
TIE_TOLERANCE = 0.02

RULE = ("lowest mean held-out SEA (DTW per point without a plane) among the configurations whose fits all "
        "succeeded and whose full fit converges from every random start; within "
        f"{TIE_TOLERANCE:.0%} of it, the fewest parameters")

#: The FitOptions fields a grid may vary.
SWEEPABLE = frozenset(f.name for f in dataclasses.fields(FitOptions)) - {"ipopt_options"}


def grid(**axes: Sequence[Any]) -> list[dict[str, Any]]:
    """Every combination of the given values, in order (the last axis varies fastest):
    ``grid(n_gaussians=[3, 5], rho0=[0.1])`` -> ``[{"n_gaussians": 3, "rho0": 0.1}, ...]``."""
    unknown = sorted(set(axes) - SWEEPABLE)
    if unknown:
        raise UsageError(f"not fit options: {', '.join(unknown)}")
    for name, values in axes.items():
        if len(values) == 0:
            raise UsageError(f"{name}: no values to sweep")
    names = list(axes)
    return [dict(zip(names, combo)) for combo in itertools.product(*(list(axes[n]) for n in names))]


def n_parameters(n_dims: int, n_gaussians: int, n_asym: int) -> int:
    """The numbers that make a model: the GMM over [x, v] (priors, means, symmetric
    covariances) and the WSAQF (symmetric P_0 and P_l, the centres mu_l) — what "smaller
    model" means in the rule."""
    d2 = 2 * n_dims
    sym = n_dims * (n_dims + 1) // 2
    return n_gaussians * (1 + d2 + d2 * (d2 + 1) // 2) + (n_asym + 1) * sym + n_asym * n_dims


def _options_doc(options: FitOptions) -> dict[str, Any]:
    doc = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}
    doc["ipopt_options"] = dict(options.ipopt_options)
    return doc


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _data_hash(demos: Demonstrations) -> str:
    h = hashlib.sha256()
    for p, v, t, label in zip(demos.positions, demos.velocities, demos.times, demos.labels):
        for a in (p, v, t):
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
            h.update(repr(a.shape).encode())
        h.update(label.encode("utf-8") + b"\0")
    return h.hexdigest()


def run_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """One fit of a sweep (the function Dask runs; it imports nothing from the caller).

    ``task``: ``demos`` (all of them), ``options`` (FitOptions fields), ``held_out`` (a demo
    index, or None for the full fit), ``state`` (a StateSpace or None), ``n_starts``,
    ``tolerance`` and ``one_thread`` (hold CasADi and BLAS to one thread). Returns a JSON-able
    record; a failed fit gives ``{"error": ...}`` instead of raising.
    """
    if task.get("one_thread"):
        os.environ[THREADS_ENV] = "1"  # a worker process runs one task per thread it has
    with _blas_threads(1 if task.get("one_thread") else None):
        return _run(task)


@contextlib.contextmanager
def _blas_threads(n: int | None) -> Iterator[None]:
    if n is None:
        yield
        return
    from threadpoolctl import threadpool_limits  # deferred: a dependency of scikit-learn, needed only in a task

    with threadpool_limits(n):
        yield


def _run(task: Mapping[str, Any]) -> dict[str, Any]:
    demos: Demonstrations = task["demos"]
    held_out: int | None = task["held_out"]
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        record = _fit_and_score(task, demos, held_out, t0)
    messages = list(dict.fromkeys(str(w.message) for w in caught))
    if messages:
        record["warnings"] = messages[:10]
    return record


def _fit_and_score(task: Mapping[str, Any], demos: Demonstrations, held_out: int | None, t0: float) -> dict[str, Any]:
    try:
        options = FitOptions(**task["options"])
        train = demos if held_out is None else demos.select([i for i in range(demos.n_demos) if i != held_out])
        model = fit(train, options)
        if task.get("state") is not None:
            model = dataclasses.replace(model, state=task["state"])
        fit_time = time.perf_counter() - t0
        r = model.fit_result
        record: dict[str, Any] = {"objective": r.objective if r else None, "status": r.status if r else None,
                                  "iterations": r.iterations if r else None, "fit_time_s": fit_time}
        tol = float(task["tolerance"])
        with np.errstate(all="ignore"):
            if held_out is None:
                size = workspace_size(model.state, demos)
                conv = convergence_from_random_starts(model, demos, n_starts=int(task["n_starts"]),
                                                      tolerance_fraction=tol / size if size > 0 else 0.01)
                record.update(convergence=conv.fraction, worst_distance=_finite(conv.worst_distance),
                              model=model_document(model))
            else:
                one = demos.select([held_out])
                score = evaluate_demos(model, one)[0]
                path = reproduce(model, one, horizon=5.0)[0]
                dt = float(one.times[0][1] - one.times[0][0])
                inside = np.flatnonzero(distance_to_target(model, path) <= tol)
                duration = float(one.times[0][-1] - one.times[0][0])
                record.update(label=one.labels[0], sea=_finite(score.sea), dtw_per_point=_finite(score.dtw_per_point),
                              end_distance=_finite(score.final_distance), duration_s=duration,
                              arrival_time_s=float(inside[0] * dt) if inside.size else None)
    except Exception as err:  # noqa: BLE001 (a failing configuration is a row of the table, not the end of the sweep)
        return {"error": f"{type(err).__name__}: {err}"[:500], "fit_time_s": time.perf_counter() - t0}
    return record


def _finite(x: float | None) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


@dataclass
class Selection:
    """The outcome of :func:`select`: one row per configuration, the chosen one and its model."""

    configs: list[dict[str, Any]]
    rows: list[dict[str, Any]]
    chosen: int | None
    model: GuidanceModel | None
    rule: str = RULE
    note: str = ""
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    wall_time_s: float = 0.0
    from_cache: int = 0
    score_name: str = "SEA"  # what heldout_score_* measures ("SEA", or "DTW per point" without a plane)

    @property
    def chosen_config(self) -> dict[str, Any] | None:
        return None if self.chosen is None else dict(self.configs[self.chosen])

    def to_csv(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """The table as CSV (one row per configuration; empty cells for missing values)."""
        header = list(self.rows[0]) if self.rows else []
        return write_csv(path, header, [["" if r[h] is None else r[h] for h in header] for r in self.rows], force=force)

    def to_markdown(self, units: str = "") -> str:
        """The table as Markdown, the chosen row in bold, then the rule."""
        cols = [c for c in self.rows[0] if c != "error"] + ["error"] if self.rows else []
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for i, r in enumerate(self.rows):
            cells = [_cell(r[c]) for c in cols]
            if i == self.chosen:
                cells = [f"**{c}**" if c else c for c in cells]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"Rule: {self.rule}." + (f" {self.note}" if self.note else "")]
        if units:
            lines.append(units)
        return "\n".join(lines) + "\n"


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def dask_client(scheduler: Any = "local", n_workers: int | None = None) -> tuple[Any, Callable[[], None]]:
    """A ``distributed.Client`` for ``scheduler`` (``"local"``: a new LocalCluster of
    ``n_workers`` single-threaded processes, default one per core; an address; a Client) and the
    function that closes what was opened here."""
    try:
        from distributed import Client, LocalCluster  # deferred: Dask is the optional 'sweep' extra
    except ImportError as err:
        raise UsageError("sweeps run on Dask, which is not installed: pip install 'clfgmr[sweep]' "
                         "(or choose the serial scheduler)") from err
    if isinstance(scheduler, Client):
        return scheduler, lambda: None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=n_workers or cores(), threads_per_worker=1, processes=True,  # type: ignore[no-untyped-call]
                               dashboard_address=":0", silence_logs=50)
        client = Client(cluster)  # type: ignore[no-untyped-call]

        def close() -> None:
            client.close()  # type: ignore[no-untyped-call]
            cluster.close()
        return client, close
    if not isinstance(scheduler, str) or "://" not in scheduler:
        raise UsageError(f"scheduler: {scheduler!r} is not 'local', 'serial' or an address such as tcp://HOST:8786")
    try:
        client = Client(scheduler, timeout=30)  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError) as err:
        raise UsageError(f"scheduler {scheduler}: cannot connect ({err})") from err
    return client, client.close


def select(
    demos: Demonstrations,
    configs: Sequence[Mapping[str, Any]],
    base: FitOptions | None = None,
    *,
    state: StateSpace | None = None,
    scheduler: Any = "local",
    n_workers: int | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    n_starts: int = 1000,
    tolerance: float | None = None,
    retries: int = 2,
    progress: Callable[[int, int], None] | None = None,
    on_client: Callable[[Any], None] | None = None,
) -> Selection:
    """Leave-one-demo-out selection over ``configs`` (see the module docstring).

    Parameters
    ----------
    demos : Demonstrations
        At least 2 (each fold holds one out).
    configs : sequence of mappings
        FitOptions overrides, one per configuration (:func:`grid` builds them).
    base : FitOptions
        The options every configuration starts from (default: ``FitOptions()``).
    state : StateSpace
        The state description given to each model (e.g. a vessel state: it decides which
        components SEA and the distances use).
    scheduler : "local", "serial", an address or a ``distributed.Client``
    n_workers : int
        Workers of the LocalCluster (default: one per core).
    cache_dir : path
        Where each finished fit's record is kept, for a rerun to resume from.
    n_starts : int
        Random starts of the full fit's convergence check (in the data box + 20 %, 5 x the longest
        demo, RK4; :func:`clfgmr.metrics.convergence_from_random_starts`).
    tolerance : float
        Arrival distance (model units) of the convergence check and of a held-out reproduction's
        arrival time (default: 1 % of the workspace).
    retries : int
        Reruns of a task that raised (a worker's death is handled by Dask itself).
    progress : callable
        ``progress(done, total)`` after each task.
    on_client : callable
        Called with the Dask client once it is up (e.g. to print its dashboard address).
    """
    t0 = time.perf_counter()
    if demos.n_demos < 2:
        raise UsageError(f"leave-one-demo-out selection needs at least 2 demonstrations, got {demos.n_demos}")
    if not configs:
        raise UsageError("no configurations to select from")
    base = base or FitOptions()
    chosen_configs = [dict(c) for c in configs]
    options = []
    for c in chosen_configs:
        unknown = sorted(set(c) - SWEEPABLE)
        if unknown:
            raise UsageError(f"not fit options: {', '.join(unknown)}")
        try:
            options.append(dataclasses.replace(base, **c))
        except (TypeError, ValueError) as err:
            raise UsageError(f"configuration {c}: {err}") from err
    model_state = state if state is not None else StateSpace.generic(demos.n_dims)
    tol = tolerance if tolerance is not None else 0.01 * workspace_size(model_state, demos)
    data_hash = _data_hash(demos)
    folds: list[int | None] = [*range(demos.n_demos), None]
    tasks: dict[str, dict[str, Any]] = {}
    slots: list[tuple[int, int | None, str]] = []
    for ci, opt in enumerate(options):
        doc = _jsonable(_options_doc(opt))
        for fold in folds:
            ident = {"clfgmr": __version__, "data": data_hash, "options": doc, "held_out": fold,
                     "n_starts": n_starts if fold is None else None, "tolerance": tol, "state": repr(state)}
            key = hashlib.sha256(canonical(ident)).hexdigest()[:32]
            slots.append((ci, fold, key))
            tasks.setdefault(key, {"demos": demos, "options": _options_doc(opt), "held_out": fold, "state": state,
                                   "n_starts": n_starts, "tolerance": tol})
    cache = Path(cache_dir) if cache_dir is not None else None
    records: dict[str, dict[str, Any]] = {}
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        for key in tasks:
            f = cache / f"{key}.json"
            if f.is_file():
                with contextlib.suppress(OSError, ValueError):
                    rec = json.loads(f.read_text(encoding="utf-8"))
                    if isinstance(rec, dict) and "error" not in rec:
                        records[key] = rec
    from_cache = len(records)
    todo = [k for k in tasks if k not in records]
    total = len(tasks)
    if progress is not None:
        progress(len(records), total)

    def keep(key: str, rec: dict[str, Any]) -> None:
        records[key] = rec
        if cache is not None and "error" not in rec:
            atomic_write(cache / f"{key}.json", json.dumps(rec, allow_nan=False) + "\n", force=True)
        if progress is not None:
            progress(len(records), total)

    if todo:
        if scheduler == "serial":
            for key in todo:
                keep(key, run_task(tasks[key]))
        else:
            _on_dask(scheduler, n_workers, tasks, todo, retries, keep, on_client)
    return _summarise(demos, chosen_configs, options, slots, records, model_state, time.perf_counter() - t0, from_cache)


def _on_dask(scheduler: Any, n_workers: int | None, tasks: dict[str, dict[str, Any]], todo: list[str], retries: int,
             keep: Callable[[str, dict[str, Any]], None], on_client: Callable[[Any], None] | None) -> None:
    from distributed import as_completed  # deferred: the optional 'sweep' extra (dask_client checks it first)

    client, close = dask_client(scheduler, n_workers)
    try:
        if on_client is not None:
            on_client(client)
        # the costliest fits first (largest model, full fits with their convergence check before
        # the folds): the last fits to finish are then short, and no worker idles long at the end
        order = sorted(todo, key=lambda k: -_cost(tasks[k]))
        futures = {client.submit(run_task, {**tasks[k], "one_thread": True}, key=f"clfgmr-fit-{k}",
                                 retries=retries, pure=False, priority=len(order) - i): k for i, k in enumerate(order)}
        for fut in as_completed(futures):  # type: ignore[no-untyped-call]
            key = futures[fut]
            try:
                rec = fut.result()
            except Exception as err:  # noqa: BLE001 (e.g. KilledWorker after repeated deaths: a row, not the end)
                rec = {"error": f"{type(err).__name__}: {err}"[:500]}
            keep(key, rec)
    finally:
        close()


def _cost(task: Mapping[str, Any]) -> float:
    """A fit's relative cost for ordering: its parameters, the full fit's check on top."""
    opts = task["options"]
    d = task["demos"].n_dims
    return n_parameters(d, opts["n_gaussians"], opts["n_asym"]) * (1.5 if task["held_out"] is None else 1.0)


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v and len(v) == len(values) else None


def _summarise(demos: Demonstrations, configs: list[dict[str, Any]], options: list[FitOptions],
               slots: list[tuple[int, int | None, str]], records: dict[str, dict[str, Any]], state: StateSpace,
               wall: float, from_cache: int) -> Selection:
    d = demos.n_dims
    use_sea = state.plane is not None
    rows: list[dict[str, Any]] = []
    models: list[dict[str, Any] | None] = []
    for ci, (config, opt) in enumerate(zip(configs, options)):
        recs = {fold: records.get(key, {"error": "not run"}) for c, fold, key in slots if c == ci}
        held = [recs[i] for i in range(demos.n_demos)]
        full = recs[None]
        errors = [f"{'full fit' if f is None else 'without ' + demos.labels[f]}: {r['error']}"
                  for f, r in recs.items() if "error" in r]
        scores = [r.get("sea") if use_sea else r.get("dtw_per_point") for r in held]
        ratio = [r["arrival_time_s"] / r["duration_s"] if r.get("arrival_time_s") is not None and r.get("duration_s")
                 else None for r in held]
        row: dict[str, Any] = {
            **{k: _jsonable(v) for k, v in config.items()},
            "n_parameters": n_parameters(d, opt.n_gaussians, opt.n_asym),
            "heldout_score_mean": _mean(scores),
            "heldout_score_min": min((s for s in scores if s is not None), default=None),
            "heldout_score_max": max((s for s in scores if s is not None), default=None),
            "heldout_dtw_per_point_mean": _mean([r.get("dtw_per_point") for r in held]),
            "heldout_arrival_ratio_max": max((x for x in ratio if x is not None), default=None)
            if all(x is not None for x in ratio) else None,
            "heldout_end_distance_max": max((r["end_distance"] for r in held if r.get("end_distance") is not None),
                                            default=None),
            "convergence": full.get("convergence"),
            "objective_full": full.get("objective"),
            "fit_time_s_full": full.get("fit_time_s"),
            "warnings": sum(len(r.get("warnings", ())) for r in recs.values()),
            "error": "; ".join(errors) if errors else None,
        }
        for i, s in enumerate(scores):
            row[f"heldout_score_{demos.labels[i]}"] = s
        rows.append(row)
        models.append(full.get("model") if not errors else None)
    chosen, note = _choose(rows)
    model = None
    if chosen is not None:
        doc = models[chosen]
        model = model_from_document(doc, "the sweep's full fit") if doc is not None else None
    return Selection(configs, rows, chosen, model, RULE, note, records, wall, from_cache,
                     "SEA" if use_sea else "DTW per point")


def _choose(rows: list[dict[str, Any]]) -> tuple[int | None, str]:
    ok = [i for i, r in enumerate(rows) if r["error"] is None and r["heldout_score_mean"] is not None
          and r["convergence"] is not None]
    if not ok:
        return None, "No configuration could be scored (every one has an error)."
    best_conv = max(rows[i]["convergence"] for i in ok)
    note = ""
    if best_conv < 1.0:
        note = (f"No configuration converges from every random start: the best fraction, {best_conv:.1%}, "
                "was taken first.")
    pool = [i for i in ok if rows[i]["convergence"] == best_conv]
    best = min(rows[i]["heldout_score_mean"] for i in pool)
    tied = [i for i in pool if rows[i]["heldout_score_mean"] <= best * (1 + TIE_TOLERANCE)]
    return min(tied, key=lambda i: (rows[i]["n_parameters"], rows[i]["heldout_score_mean"], i)), note


def write_outputs(selection: Selection, directory: str | os.PathLike[str], *, force: bool = False,
                  units: str = "") -> dict[str, Path]:
    """``sweep.csv`` and ``sweep.md`` in ``directory`` (refusing to overwrite unless ``force``)."""
    out = Path(directory)
    paths = {"csv": out / "sweep.csv", "markdown": out / "sweep.md"}
    for p in paths.values():
        check_writable(p, force)
    selection.to_csv(paths["csv"], force=force)
    atomic_write(paths["markdown"], selection.to_markdown(units), force=force)
    return paths

