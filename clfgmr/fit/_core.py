"""A core set of the data: block means of consecutive samples, each weighted by its count.

A log at 10 Hz holds thousands of samples a few decimetres apart, where the field changes over
tens of metres. For a block ``B`` of consecutive samples with means ``x̄, v̄``,

    sum_{i in B} |v_i - f(x_i)|^2 = n_B |v̄ - f(x̄)|^2 + sum_{i in B} |(v_i - v̄) - A (x_i - x̄)|^2 + O(n_B |x_i - x̄|^2 |f''|),

with ``A`` the Jacobian of ``f`` at ``x̄`` (the cross terms vanish: the deviations from the means
sum to zero). The first term is the residual of one sample of weight ``n_B``; the second is the
scatter of the block, which depends on the parameters only through ``A (x_i - x̄)``, a change of
the field over the block's length. So for blocks much shorter than the field's length scale the
least-squares J of the block means differs from that of all samples by a constant and a term of
that block length: the full-data stage solves on the blocks (fewer rows, the same minimiser up to
that term) and the fit reports J on every sample.

Blocks are cut in time: sample ``i`` of a demonstration belongs to block ``floor((t_i - t_0 +
dt / 2) / tau)``, with ``tau = m dt`` a whole number ``m`` of the median sample period ``dt``,
the one nearest to ``spacing / c`` (``c`` the median speed of all samples in internal units,
where the data span ``[-1, 1]``), so that a block at that speed is about ``spacing`` long; the
edges lie half a period off a regular clock, so that no sample sits on one, where rounding would
decide its block. Cuts in time do not move when a sample is dropped or the target is moved (only
the block that held the sample changes; ``m`` is a whole number so that a rounding-level change
of ``c`` does not shift the cuts either), and noise does not shorten them the way it would
lengthen a path; a demonstration's last sample (the target, at rest) is a block of its own, so
the data still end where the demonstrations do.
"""

from __future__ import annotations

import numpy as np

from .._typing import FloatArray

__all__ = ["block_length", "block_means"]


def block_length(velocities: list[FloatArray], times: list[FloatArray], spacing: float) -> int:
    """The whole number ``m`` of median sample periods nearest to ``spacing`` over the median
    speed of all samples (at least 1): the length of the blocks of :func:`block_means`."""
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing!r}")
    if not velocities or sum(len(v) for v in velocities) == 0:
        return 1
    speed = float(np.median(np.linalg.norm(np.vstack(velocities), axis=1)))
    period = _period(times)
    return max(int(round(spacing / (speed * period))), 1) if speed > 0 and period > 0 else 1


def _period(times: list[FloatArray]) -> float:
    steps = np.concatenate([np.diff(np.asarray(t, dtype=float)) for t in times])
    steps = steps[steps > 0]
    return float(np.median(steps)) if steps.size else 0.0


def block_means(positions: list[FloatArray], velocities: list[FloatArray], times: list[FloatArray],
                spacing: float | None = None, *, periods: int | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Block means ``x̄`` (n, d), ``v̄`` (n, d) and counts (n,) of the demonstrations'
    ``positions``, ``velocities`` (lists of (n_m, d) arrays, internal units) and ``times`` (lists
    of (n_m,) arrays, any time unit), in blocks of ``spacing`` at the median speed (see the
    module's text), or of ``periods`` median sample periods. The counts sum to the number of
    samples."""
    if (spacing is None) == (periods is None):
        raise ValueError("give one of spacing and periods")
    if periods is not None and periods < 1:
        raise ValueError(f"periods must be >= 1, got {periods!r}")
    m = block_length(velocities, times, spacing) if spacing is not None else int(periods or 1)
    d = positions[0].shape[1] if positions else 0
    if not positions or sum(len(x) for x in positions) == 0:
        return np.zeros((0, d)), np.zeros((0, d)), np.zeros(0)
    period = _period(times)
    tau = m * period
    xs, vs, ns = [], [], []
    for x, v, t in zip(positions, velocities, times):
        x, v, t = (np.asarray(a, dtype=float) for a in (x, v, t))
        if x.shape[0] == 0:
            continue
        # edges half a period off the samples' clock: on a regular clock no sample sits on an
        # edge, where rounding would decide its block
        block = (np.floor((t - t[0] + 0.5 * period) / tau).astype(np.int64) if m > 1 and tau > 0
                 else np.arange(x.shape[0]))
        if x.shape[0] > 1:
            block[-1] = block[-2] + 1  # the last sample alone
        starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])  # labels never decrease
        counts = np.diff(np.r_[starts, x.shape[0]])
        xs.append(np.add.reduceat(x, starts, axis=0) / counts[:, None])
        vs.append(np.add.reduceat(v, starts, axis=0) / counts[:, None])
        ns.append(counts.astype(float))
    return np.vstack(xs), np.vstack(vs), np.concatenate(ns)
