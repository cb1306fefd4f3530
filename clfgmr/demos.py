"""Demonstrations container and pure preprocessing (velocities, internal scaling).

Conventions
-----------
Rows are samples: a demonstration is an ``(n_samples, n_dims)`` array of states relative to
the target (the target is the origin). Velocities have the same shape. Nothing here reads or
writes files and nothing prints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ._typing import FloatArray
from .errors import DemonstrationError

__all__ = ["Demonstrations", "Scaling", "DemonstrationError", "MIN_SAMPLES"]

#: Fewest samples a demonstration may have (second-order velocity estimates need 3).
MIN_SAMPLES = 3


@dataclass(frozen=True)
class Scaling:
    """Diagonal change of units between physical and internal coordinates.

    Internal position ``x~ = x / position_scale`` and internal velocity
    ``v~ = v / (time_scale * position_scale)``.  Using one *scalar* ``time_scale`` for every
    dimension matters: it makes internal dynamics a pure change of time and per-axis units, so a
    Lyapunov function that decreases along internal trajectories decreases along the physical
    ones too (a different velocity scale per axis would break that guarantee).

    Parameters
    ----------
    position_scale : ndarray, shape (n_dims,)
        Physical units per internal unit for each state component (all > 0).
    time_scale : float
        Internal velocity 1 corresponds to ``time_scale * position_scale`` per second.
    """

    position_scale: FloatArray
    time_scale: float

    def __post_init__(self) -> None:
        scale = np.asarray(self.position_scale, dtype=float).reshape(-1)
        if scale.size == 0 or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ValueError(f"position_scale must be finite and > 0, got {scale!r}")
        if not (np.isfinite(self.time_scale) and self.time_scale > 0):
            raise ValueError(f"time_scale must be finite and > 0, got {self.time_scale!r}")
        object.__setattr__(self, "position_scale", scale)
        object.__setattr__(self, "time_scale", float(self.time_scale))

    @property
    def n_dims(self) -> int:
        return int(self.position_scale.size)

    @property
    def velocity_scale(self) -> FloatArray:
        """Physical velocity per internal velocity unit, shape (n_dims,)."""
        return self.time_scale * self.position_scale

    @classmethod
    def identity(cls, n_dims: int) -> Scaling:
        return cls(np.ones(n_dims), 1.0)

    @classmethod
    def from_data(cls, positions: FloatArray, velocities: FloatArray) -> Scaling:
        """Scaling that makes the largest |position| per axis 1 and the RMS speed 1.

        A component that never moves away from the target (all zeros) keeps scale 1.
        """
        extent = np.max(np.abs(positions), axis=0)
        largest = float(np.max(extent))
        floor = 1e-9 * largest if largest > 0 else 1.0
        position_scale = np.where(extent > floor, extent, max(largest, 1.0))
        internal_v = velocities / position_scale
        rms = float(np.sqrt(np.mean(np.sum(internal_v**2, axis=1))))
        return cls(position_scale, rms if rms > 0 else 1.0)


@dataclass(frozen=True)
class Demonstrations:
    """M demonstrations of states relative to the target, with their velocities.

    Build with :meth:`from_arrays`. Attributes are tuples of read-only arrays.

    Attributes
    ----------
    positions : tuple of ndarray, each (n_i, n_dims)
    velocities : tuple of ndarray, each (n_i, n_dims)
    times : tuple of ndarray, each (n_i,), strictly increasing seconds
    labels : tuple of str
    """

    positions: tuple[FloatArray, ...]
    velocities: tuple[FloatArray, ...]
    times: tuple[FloatArray, ...]
    labels: tuple[str, ...] = field(default=())

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        positions: Sequence[ArrayLike],
        dt: float | None = None,
        *,
        times: Sequence[ArrayLike] | None = None,
        velocities: Sequence[ArrayLike] | None = None,
        labels: Sequence[str] | None = None,
    ) -> Demonstrations:
        """Build demonstrations from arrays of states relative to the target.

        Parameters
        ----------
        positions : sequence of array_like, each (n_i, n_dims)
            States relative to the target (target = origin). A single (n, n_dims) array is
            not accepted: wrap it in a list so that one demo is not mistaken for many.
        dt : float, optional
            Uniform sample period in seconds. Exactly one of ``dt`` and ``times`` is needed.
        times : sequence of array_like, each (n_i,), optional
            Sample times in seconds, strictly increasing within each demo.
        velocities : sequence of array_like, each (n_i, n_dims), optional
            Known velocities. If omitted they are estimated by second-order finite differences
            (``numpy.gradient`` with the sample times).
        labels : sequence of str, optional
            One label per demo (default ``"0"``, ``"1"``, ...).
        """
        if isinstance(positions, np.ndarray):
            raise DemonstrationError(
                "positions must be a list of (n_i, n_dims) arrays, one per demonstration, "
                f"not a single array of shape {positions.shape}"
            )
        if len(positions) == 0:
            raise DemonstrationError("at least one demonstration is needed")
        if (dt is None) == (times is None):
            raise DemonstrationError("give exactly one of dt and times")
        if dt is not None and not (np.isfinite(dt) and dt > 0):
            raise DemonstrationError(f"dt must be finite and > 0, got {dt!r}")
        n_demos = len(positions)
        for name, seq in (("times", times), ("velocities", velocities), ("labels", labels)):
            if seq is not None and len(seq) != n_demos:
                raise DemonstrationError(f"{name} has {len(seq)} entries for {n_demos} demonstrations")
        label_list = [str(i) for i in range(n_demos)] if labels is None else [str(s) for s in labels]

        pos_out: list[FloatArray] = []
        vel_out: list[FloatArray] = []
        t_out: list[FloatArray] = []
        n_dims: int | None = None
        for i, raw in enumerate(positions):
            who = f"demonstration {label_list[i]!r}"
            p = _as_matrix(raw, who, "positions")
            if n_dims is None:
                n_dims = p.shape[1]
            elif p.shape[1] != n_dims:
                raise DemonstrationError(f"{who}: has {p.shape[1]} columns, the first demo has {n_dims}")
            if p.shape[0] < MIN_SAMPLES:
                raise DemonstrationError(f"{who}: {p.shape[0]} samples, at least {MIN_SAMPLES} needed")
            if times is None:
                t = float(dt) * np.arange(p.shape[0], dtype=float)  # type: ignore[arg-type]
            else:
                t = np.asarray(times[i], dtype=float).reshape(-1)
                if t.shape[0] != p.shape[0]:
                    raise DemonstrationError(f"{who}: {t.shape[0]} times for {p.shape[0]} samples")
                if not np.all(np.isfinite(t)):
                    raise DemonstrationError(f"{who}: times contain NaN or inf at sample {_first_bad(t)}")
                steps = np.diff(t)
                if np.any(steps <= 0):
                    k = int(np.argmax(steps <= 0)) + 1
                    raise DemonstrationError(
                        f"{who}: times must increase strictly; sample {k} has t={t[k]!r} after t={t[k - 1]!r}"
                    )
            if velocities is None:
                v = np.gradient(p, t, axis=0, edge_order=2)
            else:
                v = _as_matrix(velocities[i], who, "velocities")
                if v.shape != p.shape:
                    raise DemonstrationError(f"{who}: velocities have shape {v.shape}, positions {p.shape}")
            if not np.any(np.abs(p - p[0]) > 0):
                raise DemonstrationError(f"{who}: the state never changes (no motion to learn)")
            pos_out.append(_frozen(p))
            vel_out.append(_frozen(v))
            t_out.append(_frozen(t))
        return cls(tuple(pos_out), tuple(vel_out), tuple(t_out), tuple(label_list))

    def __repr__(self) -> str:
        """One line: how many demos, their sizes and durations (not the arrays)."""
        parts = ", ".join(f"{lab!r}: {p.shape[0]} samples / {float(t[-1] - t[0]):.4g} s"
                          for lab, p, t in zip(self.labels[:6], self.positions, self.times))
        more = f", ... {self.n_demos - 6} more" if self.n_demos > 6 else ""
        return f"Demonstrations({self.n_demos} demos, d={self.n_dims}: {parts}{more})"

    # -- views --------------------------------------------------------------------------------
    @property
    def n_demos(self) -> int:
        return len(self.positions)

    @property
    def n_dims(self) -> int:
        return int(self.positions[0].shape[1])

    @property
    def n_samples(self) -> int:
        """Total number of samples over all demonstrations."""
        return int(sum(p.shape[0] for p in self.positions))

    def stacked(self) -> tuple[FloatArray, FloatArray]:
        """All samples stacked: positions (n_samples, n_dims) and velocities (n_samples, n_dims)."""
        return np.vstack(self.positions), np.vstack(self.velocities)

    def subsample(self, step: int) -> Demonstrations:
        """Every ``step``-th sample of each demo, always keeping the last one (the target)."""
        if step < 1:
            raise ValueError(f"step must be >= 1, got {step!r}")
        keep = [np.unique(np.r_[np.arange(0, p.shape[0], step), p.shape[0] - 1]) for p in self.positions]
        return Demonstrations(
            tuple(_frozen(p[k]) for p, k in zip(self.positions, keep)),
            tuple(_frozen(v[k]) for v, k in zip(self.velocities, keep)),
            tuple(_frozen(t[k]) for t, k in zip(self.times, keep)),
            self.labels,
        )

    def select(self, indices: Sequence[int]) -> Demonstrations:
        """The demonstrations at ``indices``, in that order."""
        idx = list(indices)
        return Demonstrations(
            tuple(self.positions[i] for i in idx),
            tuple(self.velocities[i] for i in idx),
            tuple(self.times[i] for i in idx),
            tuple(self.labels[i] for i in idx),
        )

    def shortest_period(self) -> float:
        """The shortest sample period over all demonstrations, seconds."""
        return min(float(np.min(np.diff(t))) for t in self.times)

    def extent(self) -> float:
        """Workspace size: the diagonal of the bounding box of all positions."""
        x, _ = self.stacked()
        return float(np.linalg.norm(x.max(axis=0) - x.min(axis=0)))


def _as_matrix(raw: ArrayLike, who: str, what: str) -> FloatArray:
    try:
        a = np.array(raw, dtype=float)
    except (TypeError, ValueError) as err:
        raise DemonstrationError(f"{who}: {what} are not numeric ({err})") from err
    if a.ndim != 2:
        raise DemonstrationError(f"{who}: {what} must be 2-D (n_samples, n_dims), got shape {a.shape}")
    if a.shape[1] < 1:
        raise DemonstrationError(f"{who}: {what} have no columns")
    if not np.all(np.isfinite(a)):
        row, col = np.argwhere(~np.isfinite(a))[0]
        raise DemonstrationError(f"{who}: {what} contain {a[row, col]!r} at sample {row}, column {col}")
    return a


def _first_bad(a: FloatArray) -> int:
    return int(np.argmax(~np.isfinite(a)))


def _frozen(a: FloatArray) -> FloatArray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out
