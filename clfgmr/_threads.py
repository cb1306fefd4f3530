"""How many threads a mapped CasADi evaluation may use in this process.

Every map over independent columns (rollouts of many starts, the per-sample Jacobian of the fit,
the certificate's states) takes :func:`threads` threads: the cores this process may use, or
``$CLFGMR_THREADS`` when it is set (a sweep's tasks set it to 1: one process per core, one thread
each, so that CasADi threads do not oversubscribe the cores that Dask already fills). The columns
are independent, so the result is the same bit for bit on any number of threads.
"""

from __future__ import annotations

import os

__all__ = ["THREADS_ENV", "threads", "cores"]

#: Environment variable that caps the threads of mapped evaluations (a positive integer).
THREADS_ENV = "CLFGMR_THREADS"


def cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports it)."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def threads() -> int:
    """Threads for one mapped evaluation: ``$CLFGMR_THREADS`` if it is a positive integer, else
    :func:`cores` (an unusable value is ignored: it must not break a fit)."""
    text = os.environ.get(THREADS_ENV, "").strip()
    if text.isdigit() and int(text) > 0:
        return int(text)
    return cores()
