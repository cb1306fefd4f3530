"""One fit of a sweep as a self-contained task (what a Dask worker runs), and its identity."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import time
import warnings
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from .._threads import THREADS_ENV
from ..demos import Demonstrations
from ..fit import FitOptions, fit
from ..metrics import convergence_from_random_starts, distance_to_target, evaluate_demos, reproduce, workspace_size
from ..modelfile import model_document
from ._table import n_parameters

__all__ = ["run_task", "options_doc", "data_hash", "cost"]


def options_doc(options: FitOptions) -> dict[str, Any]:
    doc = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}
    doc["ipopt_options"] = dict(options.ipopt_options)
    return doc


def data_hash(demos: Demonstrations) -> str:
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


def cost(task: Mapping[str, Any]) -> float:
    """A fit's relative cost for ordering: its parameters, the full fit's check on top."""
    opts = task["options"]
    d = task["demos"].n_dims
    return n_parameters(d, opts["n_gaussians"], opts["n_asym"]) * (1.5 if task["held_out"] is None else 1.0)
