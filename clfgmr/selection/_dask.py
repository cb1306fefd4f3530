"""Running a sweep's tasks on Dask: a LocalCluster sized to the machine or an existing cluster."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .._threads import cores
from ..errors import UsageError
from ._tasks import cost, run_task

__all__ = ["dask_client", "run_on_dask"]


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


def run_on_dask(scheduler: Any, n_workers: int | None, tasks: dict[str, dict[str, Any]], todo: list[str], retries: int,
             keep: Callable[[str, dict[str, Any]], None], on_client: Callable[[Any], None] | None) -> None:
    from distributed import as_completed  # deferred: the optional 'sweep' extra (dask_client checks it first)

    client, close = dask_client(scheduler, n_workers)
    try:
        if on_client is not None:
            on_client(client)
        # the costliest fits first (largest model, full fits with their convergence check before
        # the folds): the last fits to finish are then short, and no worker idles long at the end
        order = sorted(todo, key=lambda k: -cost(tasks[k]))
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
