"""Closed-loop rollouts with disturbances: currents and an engine-off drift (paper Fig. 8 II-III).

The vessel follows the guidance over ground, and the water moves it: with a current ``c(t)``
(east, north, m/s) the position part of the state obeys ``dx/dt = f(x) + c(t)`` while the
guidance is on, and ``dx/dt = c(t)`` (drift; heading held) while it is off. Integrated with
classical RK4 at a fixed step. A constant current shifts the closed loop's rest point to where
``f(x) = -c``: the report says how far from the target each run settles. With
``compensated=True`` the vessel's own speed loop tracks the guidance over ground (the usual
GNSS-based set-up), so the current only acts during the engine-off interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np
from numpy.typing import ArrayLike

from ._typing import BoolArray, FloatArray
from .integrate import rk4_step
from .metrics import distance_to_target
from .model import GuidanceModel

#: Most steps of one simulated run (a day at 0.1 s is 864 000).
MAX_STEPS = 2_000_000

__all__ = ["Disturbance", "Rollout", "simulate"]


@dataclass(frozen=True)
class Disturbance:
    """What pushes the vessel besides its guidance.

    Attributes
    ----------
    current : (east, north) m/s
        Constant part of the current.
    current_amplitude : float
        Relative amplitude of a slow sinusoidal variation of the current (0 = constant).
    current_period : float
        Period of that variation in seconds.
    engine_off : (t0, t1) or None
        Guidance off (drift with the current) for ``t0 <= t < t1`` seconds (the mode is held
        over each integration step, from the step's start time).
    compensated : bool
        The vessel's speed controller tracks the guidance velocity *over ground* (GNSS-based),
        so the current only moves the vessel while the guidance is off. Default False: the
        current adds to the commanded velocity all the time.
    """

    current: tuple[float, float] = (0.0, 0.0)
    current_amplitude: float = 0.0
    current_period: float = 300.0
    engine_off: tuple[float, float] | None = None
    compensated: bool = False

    def __post_init__(self) -> None:
        if len(self.current) != 2 or not all(math.isfinite(c) for c in self.current):
            raise ValueError(f"current must be two finite numbers (east, north), got {self.current!r}")
        if not (math.isfinite(self.current_amplitude) and self.current_amplitude >= 0):
            raise ValueError(f"current_amplitude must be >= 0, got {self.current_amplitude!r}")
        if not (math.isfinite(self.current_period) and self.current_period > 0):
            raise ValueError(f"current_period must be > 0, got {self.current_period!r}")
        if self.engine_off is not None:
            t0, t1 = self.engine_off
            if not (math.isfinite(t0) and math.isfinite(t1) and 0 <= t0 < t1):
                raise ValueError(f"engine_off must be 0 <= t0 < t1, got {self.engine_off!r}")

    def current_at(self, t: float) -> FloatArray:
        c = np.asarray(self.current, dtype=float)
        if self.current_amplitude:
            c = c * (1 + self.current_amplitude * math.sin(2 * math.pi * t / self.current_period))
        return c

    def guidance_on(self, t: float) -> bool:
        return self.engine_off is None or not (self.engine_off[0] <= t < self.engine_off[1])

    @property
    def active(self) -> bool:
        """Whether anything besides the guidance moves the vessel."""
        return bool(np.any(np.asarray(self.current) != 0)) or self.engine_off is not None


@dataclass(frozen=True)
class Rollout:
    """One simulated run. ``states`` (n, d) at times ``t`` (n,), physical units.

    ``distance`` is the distance to the target on the position part; ``settled_at`` the first
    time after the last disturbance event from which the run stays within ``tolerance`` of the
    target (None if it never does). A run whose state stops being finite (the field overflows far
    from the data, or an absurd disturbance) ends at its last finite state: ``diverged_at`` is
    the time of the first non-finite one (None if there was none), and such a run never settles.
    """

    label: str
    t: FloatArray
    states: FloatArray
    distance: FloatArray
    tolerance: float
    settled_at: float | None
    guidance_on: BoolArray
    diverged_at: float | None = None

    @property
    def final_distance(self) -> float:
        return float(self.distance[-1])

    @property
    def converged(self) -> bool:
        return self.settled_at is not None


def _position_index(model: GuidanceModel) -> list[int]:
    plane = model.state.plane
    if plane is None:
        kind = f"a {model.state.kind!r}" if model.state.kind else "this"
        raise ValueError(f"currents act on east/north positions; {kind} model has none (use an xy or xyh model)")
    return list(plane)


def simulate(
    model: GuidanceModel,
    x0: ArrayLike,
    duration: float,
    dt: float,
    disturbance: Disturbance | None = None,
    *,
    tolerance: float | None = None,
    label: str = "run",
) -> Rollout:
    """RK4 rollout of the closed loop from ``x0`` under ``disturbance``.

    Parameters
    ----------
    model : GuidanceModel
    x0 : (d,) start state, physical units
    duration, dt : seconds (``dt`` > 0)
    disturbance : Disturbance, optional
    tolerance : float, optional
        Settling radius (default: 1 % of the distance of ``x0`` from the target, at least
        1e-9).
    """
    dist_fn = disturbance or Disturbance()
    x = np.asarray(x0, dtype=float).reshape(-1)
    if x.size != model.n_dims or not np.all(np.isfinite(x)):
        raise ValueError(f"x0 must be {model.n_dims} finite numbers, got {x0!r}")
    if not (math.isfinite(duration) and duration > 0 and math.isfinite(dt) and dt > 0):
        raise ValueError(f"duration and dt must be > 0, got {duration!r}, {dt!r}")
    if duration / dt > MAX_STEPS:
        raise ValueError(f"duration {duration:g} s at dt {dt:g} s is {duration / dt:.3g} steps, more than "
                         f"{MAX_STEPS}: use a larger step or a shorter duration")
    pos = _position_index(model) if dist_fn.active else None
    n_steps = int(math.ceil(duration / dt - 1e-9))

    def rhs(t: float, s: FloatArray, on: bool) -> FloatArray:
        out = model.velocity_one(s) if on else np.zeros_like(s)  # a fresh array: ours to change
        if pos is not None and not (on and dist_fn.compensated):
            out[pos] += dist_fn.current_at(t)
        return out

    states = np.zeros((n_steps + 1, model.n_dims))
    states[0] = x
    times: FloatArray = dt * np.arange(n_steps + 1, dtype=float)
    on = np.array([dist_fn.guidance_on(t) for t in times])
    diverged_at = None
    for k in range(n_steps):
        mode = bool(on[k])
        with np.errstate(over="ignore", invalid="ignore"):
            step = rk4_step(partial(rhs, on=mode), states[k], dt, times[k])
        if not np.all(np.isfinite(step)):
            diverged_at = float(times[k + 1])
            states, times, on = states[: k + 1], times[: k + 1], on[: k + 1]
            break
        states[k + 1] = step
    distance = distance_to_target(model, states)
    tol = tolerance if tolerance is not None else max(1e-9, 0.01 * float(distance[0]))
    last_event = dist_fn.engine_off[1] if dist_fn.engine_off is not None else 0.0
    outside = np.nonzero((distance > tol) | (times < last_event))[0]
    if diverged_at is not None:
        settled: float | None = None
    elif outside.size == 0:
        settled = 0.0
    elif outside[-1] == len(times) - 1:
        settled = None
    else:
        settled = float(times[outside[-1] + 1])
    return Rollout(label, times, states, distance, float(tol), settled, on, diverged_at)
