"""Progress on a terminal, one library for every command (tqdm).

The library never prints: it reports through callbacks (``FitProgress`` of the fit,
``progress(done, total)`` of the convergence check). This module turns those into tqdm bars on
stderr, and only when stderr is a terminal and neither ``--quiet`` nor ``--json`` was given:
logs and pipes stay clean.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TextIO

from tqdm import tqdm

from ..fit import FitProgress

__all__ = ["Reporter", "dashboard_message"]

_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]"


def _is_tty(stream: TextIO | None) -> bool:
    if stream is None:
        return False
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or a fake stream
        return False


class Reporter:
    """Progress bars on ``stream`` when it is a terminal and ``enabled`` (``None``: never)."""

    def __init__(self, stream: TextIO | None, enabled: bool = True) -> None:
        self.stream = stream
        self.enabled = enabled and _is_tty(stream)

    def _bar(self, desc: str, total: float | None, unit: str = "it", fmt: str | None = None) -> tqdm[Any]:
        return tqdm(total=total, desc=desc, unit=unit, file=self.stream, disable=not self.enabled, leave=False,
                    dynamic_ncols=True, mininterval=0.2, bar_format=fmt)

    @contextmanager
    def fit(self) -> Iterator[Callable[[FitProgress], None]]:
        """A callback for :func:`clfgmr.fit`'s ``progress``: stage, iteration and J, live."""
        bar = self._bar("fitting", None, "iteration")

        def report(p: FitProgress) -> None:
            bar.set_description(f"fitting ({p.stage})", refresh=False)
            bar.set_postfix_str(f"J = {p.objective:.5g}", refresh=False)
            bar.update(1)

        try:
            yield report
        finally:
            bar.close()

    @contextmanager
    def steps(self, desc: str) -> Iterator[Callable[[int, int], None]]:
        """A ``progress(done, total)`` callback drawn as a bar."""
        bar = self._bar(desc, None, "step", _FORMAT)

        def report(done: int, total: int) -> None:
            if bar.total != total:
                bar.reset(total=total)
            bar.update(done - bar.n)

        try:
            yield report
        finally:
            bar.close()

    @contextmanager
    def stages(self, desc: str, names: Sequence[str]) -> Iterator[Callable[[str], None]]:
        """A bar over named stages; call the yielded function with each stage's name as it starts."""
        bar = self._bar(desc, len(names), "stage", "{desc}: {n_fmt}/{total_fmt} {postfix} [{elapsed}]")
        started = [False]

        def stage(name: str) -> None:
            if started[0]:
                bar.update(1)
            started[0] = True
            bar.set_postfix_str(name)

        try:
            yield stage
        finally:
            bar.close()

    @contextmanager
    def task(self, desc: str) -> Iterator[None]:
        """A line with a running clock for one step that reports nothing itself (reading a log)."""
        bar = self._bar(desc, None, fmt="{desc} [{elapsed}]")
        stop = threading.Event()

        def tick() -> None:
            while not stop.wait(0.5):
                bar.refresh()

        clock = threading.Thread(target=tick, daemon=True) if self.enabled else None
        if clock is not None:
            clock.start()
        try:
            yield
        finally:
            stop.set()
            if clock is not None:
                clock.join()
            bar.close()


def dashboard_message(client: Any) -> str:
    """The line that tells where a Dask client's dashboard is (or why there is none)."""
    import importlib.util  # standard library; only this message needs it

    where = getattr(getattr(client, "scheduler", None), "address", None) or "?"
    if importlib.util.find_spec("bokeh") is None:
        return f"clfgmr: fits run on Dask (scheduler {where}; pip install bokeh for its dashboard)"
    return f"clfgmr: fits run on Dask (scheduler {where}); dashboard: {client.dashboard_link}"
