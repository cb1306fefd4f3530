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
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .._files import atomic_write
from .._integrity import canonical
from .._version import __version__
from ..demos import Demonstrations
from ..errors import UsageError
from ..fit import FitOptions
from ..metrics import workspace_size
from ..state import StateSpace
from ._dask import dask_client, run_on_dask
from ._table import RULE, TIE_TOLERANCE, Selection, choose, jsonable, n_parameters, summarise, write_outputs
from ._tasks import data_hash, options_doc, run_task

__all__ = ["grid", "select", "Selection", "RULE", "TIE_TOLERANCE", "SWEEPABLE", "n_parameters", "run_task",
           "dask_client", "write_outputs", "choose"]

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
    digest = data_hash(demos)
    folds: list[int | None] = [*range(demos.n_demos), None]
    tasks: dict[str, dict[str, Any]] = {}
    slots: list[tuple[int, int | None, str]] = []
    for ci, opt in enumerate(options):
        doc = jsonable(options_doc(opt))
        for fold in folds:
            ident = {"clfgmr": __version__, "data": digest, "options": doc, "held_out": fold,
                     "n_starts": n_starts if fold is None else None, "tolerance": tol, "state": repr(state)}
            key = hashlib.sha256(canonical(ident)).hexdigest()[:32]
            slots.append((ci, fold, key))
            tasks.setdefault(key, {"demos": demos, "options": options_doc(opt), "held_out": fold, "state": state,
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
            run_on_dask(scheduler, n_workers, tasks, todo, retries, keep, on_client)
    return summarise(demos, chosen_configs, options, slots, records, model_state, time.perf_counter() - t0, from_cache)
