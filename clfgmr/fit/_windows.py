"""Rollout windows: short stretches of each demonstration that the closed loop must follow.

The velocity residual scores ``f`` at the samples; a field can match every sample and still
drift between them (measured on LASA: the joint fit lowers J and raises SEA, docs/benchmarks.md).
A window scores a trajectory instead: from an anchor ``x_a`` of a demonstration, ``n`` explicit
Euler steps of the closed loop over ``T`` seconds give ``x̂_b``; the residual is the mean-velocity
error ``(x_b - x̂_b) / T`` against the demonstration's own point ``x_b`` a time ``T`` later (in
the velocity residual's units, so that the two add up in one least-squares J). About
``ANCHORS_PER_DEMO`` anchors per demonstration, evenly spaced.

Like the corrective samples, the windows change what the fit asks for, not the structure: the
convergence guarantee does not depend on them.
"""

from __future__ import annotations

import numpy as np

from .._typing import FloatArray
from ..demos import Demonstrations, Scaling

__all__ = ["rollout_windows", "ANCHORS_PER_DEMO", "DEFAULT_WINDOW_FRACTION"]

#: Window anchors per demonstration.
ANCHORS_PER_DEMO = 100
#: The window, as a fraction of the shortest demonstration's duration, when none is given.
DEFAULT_WINDOW_FRACTION = 0.05


def rollout_windows(demos: Demonstrations, window: float | None, scaling: Scaling) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Anchors ``z_a``, ends ``z_b`` (internal units, (n, d) each) and window lengths in internal
    time (n,), for windows of ``window`` seconds (None: :data:`DEFAULT_WINDOW_FRACTION` of the
    shortest demonstration)."""
    if window is None:
        window = DEFAULT_WINDOW_FRACTION * min(float(t[-1] - t[0]) for t in demos.times)
    za, zb, tw = [], [], []
    for x, t in zip(demos.positions, demos.times):
        dt = float(np.median(np.diff(t)))
        steps = max(1, int(round(window / dt)))
        last = x.shape[0] - 1 - steps
        if last < 0:
            continue
        idx = np.unique(np.linspace(0, last, min(ANCHORS_PER_DEMO, last + 1)).round().astype(int))
        za.append(x[idx])
        zb.append(x[idx + steps])
        tw.append(t[idx + steps] - t[idx])
    if not za:
        raise ValueError(f"a rollout window of {window:g} s is longer than every demonstration")
    scale = np.asarray(scaling.position_scale, dtype=float)
    return (np.vstack(za) / scale, np.vstack(zb) / scale, np.concatenate(tw) * scaling.time_scale)
