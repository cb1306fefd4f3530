"""How faithful a learned field is, and whether it brings the state home.

* :func:`swept_error_area` -- SEA (Khansari-Zadeh & Billard 2014; the paper's Table 2),
* :func:`velocity_rms` -- Vrms at the demonstration samples (no rollout),
* :func:`correction_ratio` -- how much the guidance changes the GMR's velocity at the samples,
* :func:`climb_fraction` -- at how many samples the demonstrations climb the model's V,
* :func:`dtw_distance` -- dynamic time warping between reproduction and demo,
* :func:`reproduce` / :func:`evaluate_demos` -- per-demo figures, final distances,
* :func:`convergence_from_random_starts` -- fraction of random starts that reach the target.

Arrays are ``(n_samples, n_dims)``; nothing here prints or plots.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ._typing import BoolArray, FloatArray
from .demos import Demonstrations
from .model import GuidanceModel
from .state import StateSpace

__all__ = [
    "swept_error_area",
    "quadrilateral_areas",
    "velocity_rms",
    "correction_ratio",
    "climb_fraction",
    "dtw_distance",
    "distance_to_target",
    "reproduce",
    "DemoScore",
    "evaluate_demos",
    "ConvergenceReport",
    "convergence_from_random_starts",
    "settled_level",
    "workspace_size",
]



def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _triangle(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    return 0.5 * np.abs(_cross(b - a, c - a))


def _segment_crossing(p: FloatArray, p2: FloatArray, q: FloatArray, q2: FloatArray) -> tuple[BoolArray, FloatArray]:
    """Whether segments p-p2 and q-q2 cross (strictly inside both), and the crossing point."""
    r, s = p2 - p, q2 - q
    denom = _cross(r, s)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = _cross(q - p, s) / denom
        u = _cross(q - p, r) / denom
    hit = (denom != 0) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    t = np.where(hit, t, 0.0)
    return hit, p + t[..., None] * r


def quadrilateral_areas(a0: ArrayLike, a1: ArrayLike, b1: ArrayLike, b0: ArrayLike) -> FloatArray:
    """Areas of the quadrilaterals ``a0, a1, b1, b0`` (each (n, 2)), self-intersecting ones included.

    A simple quadrilateral (convex or not) gets the shoelace area. A self-intersecting one (a
    "bow tie": side a0-a1 crosses side b1-b0, or side a1-b1 crosses side b0-a0) encloses two
    triangles meeting at the crossing point, and its area is the *sum* of their areas (the
    shoelace formula would give their difference).
    """
    a0, a1, b1, b0 = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (a0, a1, b1, b0))
    shoelace = 0.5 * np.abs(_cross(a0, a1) + _cross(a1, b1) + _cross(b1, b0) + _cross(b0, a0))
    hit1, p1 = _segment_crossing(a0, a1, b1, b0)  # the two "rails" cross
    bow1 = _triangle(a0, p1, b0) + _triangle(a1, p1, b1)
    hit2, p2 = _segment_crossing(a1, b1, b0, a0)  # the two "rungs" cross
    bow2 = _triangle(a0, a1, p2) + _triangle(b1, b0, p2)
    return np.where(hit1, bow1, np.where(hit2, bow2, shoelace))


def swept_error_area(demo: ArrayLike, reproduction: ArrayLike) -> float:
    """SEA = sum over t of the area of the quadrilateral x(t), x(t+1), x^(t+1), x^(t).

    ``demo`` and ``reproduction`` are (n, 2) positions with the same number of samples (the
    reproduction starts at the demo's first point and is integrated with its dt).
    """
    x = np.asarray(demo, dtype=float)
    xh = np.asarray(reproduction, dtype=float)
    if x.shape != xh.shape or x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"demo and reproduction must both be (n, 2), got {x.shape} and {xh.shape}")
    if x.shape[0] < 2:
        return 0.0
    return float(np.sum(quadrilateral_areas(x[:-1], x[1:], xh[1:], xh[:-1])))


def velocity_rms(model: GuidanceModel, demos: Demonstrations, *, field: str = "closed-loop",
                 components: list[int] | None = None) -> float:
    """``sqrt(mean_t |v_demo(t) - f(x_demo(t))|^2)`` over every sample (physical units), over
    the state ``components`` given (all by default: give the components of one unit to get a
    figure in that unit); ``field="gmr"`` scores the GMR field alone."""
    x, v = demos.stacked()
    if field not in ("closed-loop", "gmr"):
        raise ValueError(f"field must be 'closed-loop' or 'gmr', got {field!r}")
    err = v - (model.velocity(x) if field == "closed-loop" else model.gmr_velocity(x))
    if components is not None:
        err = err[:, components]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def correction_ratio(model: GuidanceModel, demos: Demonstrations) -> float:
    """``sqrt(sum_t |f_p(x_t) - v_gmr_p(x_t)|^2 / sum_t |v_p(t)|^2)`` over every sample: the RMS of
    what the guidance changes in the GMR's velocity (Sontag's correction, and the speed envelope,
    pull, margin and no-go terms where the model has them) over the RMS demonstrated speed, on
    the components :func:`distance_to_target` measures (the east/north plane, the distance of a
    polar state, every component of a state with neither). For a model with Sontag's term alone
    it is 0 where the GMR already decreases V fast enough (``a + rho <= 0``, so ``u = 0``);
    elsewhere it is the share of the demonstrated velocity the guarantee overrides, which a
    reproduction then departs from. inf when the demonstrations do not move on those components."""
    x, v = demos.stacked()
    comps = _distance_components(model)
    change = (model.velocity(x) - model.gmr_velocity(x))[:, comps]
    speed2 = float(np.sum(v[:, comps] ** 2))
    if not speed2 > 0:
        return math.inf
    return float(np.sqrt(float(np.sum(change**2)) / speed2))


def climb_fraction(model: GuidanceModel, demos: Demonstrations) -> float:
    """The share of the demonstrations' samples at which the demonstrated velocity climbs the
    model's Lyapunov function, ``grad V(x_t) . v_t > 0`` (every state component; samples where
    ``grad V = 0``, the target, are left out; NaN when none is left).

    The guarantee makes V decrease along the closed loop, so where the demonstrations climb V
    the guidance cannot follow them, whatever the GMR: it measures what the model's family of V
    could not fit to the demonstrations, not what the fit traded. (On LASA the six shapes whose
    demos climb the fitted V at more than 20 % of their samples carried most of the gap to GMR
    alone; docs/benchmarks.md, "Where the gap to GMR alone is".)"""
    x, v = demos.stacked()
    xs = ca.SX.sym("x", model.n_dims)
    grad_v = ca.Function("clfgmr_grad_v", [xs], [ca.gradient(model.expressions(xs)["V"], xs)])
    grad = np.asarray(grad_v.map(x.shape[0])(ca.DM(np.ascontiguousarray(x.T)))).T
    counted = np.any(grad != 0, axis=1)
    if not np.any(counted):
        return math.nan
    return float(np.mean(np.sum(grad[counted] * v[counted], axis=1) > 0))


def dtw_distance(a: ArrayLike, b: ArrayLike) -> float:
    """Dynamic time warping distance (sum of Euclidean point distances along the best alignment).

    O(n m) time, O(m) memory; each row of the recursion is vectorised with the identity
    ``D[i, j] = S_j + min_{k <= j}(T_k - S_k)`` where ``S`` is the running sum of the row's costs
    and ``T_k = c[i, k] + min(D[i-1, k], D[i-1, k-1])``.
    """
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or len(x) == 0 or len(y) == 0:
        raise ValueError(f"dtw needs two non-empty (n, d) arrays with the same d, got {x.shape} and {y.shape}")
    prev = np.cumsum(np.linalg.norm(y - x[0], axis=1))
    for i in range(1, len(x)):
        c = np.linalg.norm(y - x[i], axis=1)
        best_prev = prev.copy()
        best_prev[1:] = np.minimum(prev[1:], prev[:-1])
        t = c + best_prev
        s = np.cumsum(c)
        prev = s + np.minimum.accumulate(t - s)
    return float(prev[-1])


def reproduce(model: GuidanceModel, demos: Demonstrations, *, horizon: float = 1.0, field: str = "closed-loop",
              method: str = "rk4") -> list[FloatArray]:
    """Rollouts from each demo's first point with its dt, ``horizon`` x its number of steps.

    ``method`` is the integrator (``"rk4"`` or ``"euler"``). Demos need a uniform dt (the first
    step is used). Demos with the same dt are rolled out
    together (one mapped call per 64 of them; each path is cut to its own length), which gives
    the same numbers as one rollout per demo.
    """
    out: list[FloatArray | None] = [None] * demos.n_demos
    by_dt: dict[float, list[int]] = {}
    for i, t in enumerate(demos.times):
        by_dt.setdefault(float(t[1] - t[0]), []).append(i)
    for dt, members in by_dt.items():
        for j in range(0, len(members), 64):
            group = members[j:j + 64]
            steps = [int(round(horizon * (len(demos.times[i]) - 1))) for i in group]
            starts = np.array([demos.positions[i][0] for i in group])
            with np.errstate(all="ignore"):
                paths = model.rollout(starts, dt, max(steps), field=field, method=method)
            for i, n, path in zip(group, steps, paths):
                out[i] = path[: n + 1]
    return [p for p in out if p is not None]


@dataclass(frozen=True)
class DemoScore:
    """Figures for one demonstration (physical units of the model)."""

    label: str
    n_samples: int
    sea: float | None  # None if the model has no 2-D position part
    vrms: float
    dtw: float
    dtw_per_point: float
    final_distance: float  # after the demo's duration
    final_distance_5x: float  # after 5x the demo's duration
    correction: float = math.nan  # correction_ratio on this demo's samples (closed loop; NaN for field="gmr")
    climb: float = math.nan  # climb_fraction on this demo's samples (closed loop; NaN for field="gmr")


def _position_part(model: GuidanceModel) -> list[int] | None:
    plane = model.state.plane
    return list(plane) if plane is not None else None


def distance_to_target(model: GuidanceModel, x: ArrayLike) -> FloatArray:
    """Distance to the target of states ``x`` (..., d): on the east/north plane of the state
    (the first two components of 2-D/3-D models without a state description), ``|distance|``
    for a state that has a distance component (``polar``), the whole state otherwise."""
    x = np.asarray(x, dtype=float)
    radial = model.state.radial
    if radial is not None:
        out: FloatArray = np.abs(x[..., radial])
        return out
    part = _position_part(model)
    norm: FloatArray = np.linalg.norm(x[..., part] if part is not None else x, axis=-1)
    return norm


def evaluate_demos(model: GuidanceModel, demos: Demonstrations, *, field: str = "closed-loop",
                   progress: Callable[[int, int], None] | None = None, method: str = "rk4") -> list[DemoScore]:
    """SEA, Vrms, DTW, final distances, the guidance's correction and the share of samples that
    climb V for every demo (see the module docstring).

    ``field="gmr"`` scores the GMR field alone (a reproduction that diverges gives inf/NaN
    figures). DTW is measured on the components :func:`distance_to_target` uses (the plane, the
    distance of a polar state), so that it is in one unit. ``progress(done, n_demos)`` is called
    after each demo."""
    part = _position_part(model)
    dist_part = _distance_components(model)
    long = reproduce(model, demos, horizon=5.0, field=field, method=method)
    scores = []
    for i, label in enumerate(demos.labels):
        p = demos.positions[i]
        n = len(p)
        rep = long[i][:n]
        one = demos.select([i])
        sea = swept_error_area(p[:, part], rep[:, part]) if part is not None else None
        d = dtw_distance(rep[:, dist_part], p[:, dist_part])
        scores.append(DemoScore(
            label=label,
            n_samples=n,
            sea=sea,
            vrms=velocity_rms(model, one, field=field),
            dtw=d,
            dtw_per_point=d / n,
            final_distance=float(distance_to_target(model, rep[-1])),
            final_distance_5x=float(distance_to_target(model, long[i][-1])),
            correction=correction_ratio(model, one) if field == "closed-loop" else math.nan,
            climb=climb_fraction(model, one) if field == "closed-loop" else math.nan,
        ))
        if progress is not None:
            progress(i + 1, demos.n_demos)
    return scores


@dataclass(frozen=True)
class ConvergenceReport:
    """Outcome of :func:`convergence_from_random_starts` (physical units of the model)."""

    n_starts: int
    fraction: float
    tolerance: float
    horizon: float
    worst_distance: float
    starts: FloatArray
    final_distances: FloatArray
    wall_time: float = 0.0  # seconds
    settled_early: int = 0  # starts stopped once inside the certified level set (see settled_level)


#: Most random starts of one convergence check.
MAX_STARTS = 1_000_000


def _distance_components(model: GuidanceModel) -> list[int]:
    if model.state.radial is not None:
        return [model.state.radial]
    part = _position_part(model)
    return part if part is not None else list(range(model.n_dims))


def workspace_size(state: StateSpace, demos: Demonstrations) -> float:
    """The workspace's size the arrival tolerances are fractions of: the span of the distance
    of a polar state, else the diagonal of the bounding box of the east/north plane (of every
    component for a state without one)."""
    x, _ = demos.stacked()
    if state.radial is not None:
        return float(np.ptp(x[:, state.radial]))
    plane = state.plane
    xp = x[:, list(plane)] if plane is not None else x
    return float(np.linalg.norm(xp.max(axis=0) - xp.min(axis=0)))


def settled_level(model: GuidanceModel, tolerance: float) -> float:
    """A level ``c`` of the closed loop's energy with ``V(x) < c  =>  distance_to_target(x) < tolerance``.

    ``c = lambda_min(S) (tolerance / s)^2`` with ``S`` the Schur complement of ``P_0`` on the
    components ``p`` the distance is measured on (``P_0`` itself when that is every component)
    and ``s`` their largest position scale: in internal units ``z = x / scale``,
    ``V(z) >= z^T P_0 z >= min over the other components = z_p^T S z_p >= lambda_min(S) |z_p|^2``
    (the asymmetric terms are squares), and the distance is at most ``s |z_p|``. ``dV/dt < 0``
    along every trajectory of the closed loop, so a state below ``c`` stays within
    ``tolerance`` of the target for ever. With a warp ``tau`` (``V = W(tau(z))``, which mixes the
    components) ``c = lambda_min(P_0) k^2 (tolerance / s)^2`` with ``k = prod_i (1 - L_i)``:
    ``V >= lambda_min(P_0) |tau(z)|^2 >= lambda_min(P_0) k^2 |z|^2`` (:meth:`clfgmr.warp.EnergyWarp.contraction`).
    """
    p0 = np.asarray(model.p0, dtype=float)
    comps = _distance_components(model)
    if model.warp is not None:
        lam = float(np.linalg.eigvalsh((p0 + p0.T) / 2)[0]) * model.warp.contraction() ** 2
        s = float(np.max(np.asarray(model.scaling.position_scale, dtype=float)[comps]))
        return max(lam, 0.0) * (tolerance / s) ** 2
    rest = [i for i in range(p0.shape[0]) if i not in comps]
    schur = p0[np.ix_(comps, comps)]
    if rest:
        schur = schur - p0[np.ix_(comps, rest)] @ np.linalg.solve(p0[np.ix_(rest, rest)], p0[np.ix_(rest, comps)])
    lam = float(np.linalg.eigvalsh((schur + schur.T) / 2)[0])
    s = float(np.max(np.asarray(model.scaling.position_scale, dtype=float)[comps]))
    return max(lam, 0.0) * (tolerance / s) ** 2


def convergence_from_random_starts(
    model: GuidanceModel,
    demos: Demonstrations,
    *,
    n_starts: int = 1000,
    enlarge: float = 0.2,
    tolerance_fraction: float = 0.01,
    horizon_factor: float = 5.0,
    n_steps: int | None = None,
    seed: int = 0,
    field: str = "closed-loop",
    method: str = "rk4",
    stop_when_settled: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> ConvergenceReport:
    """Fraction of uniform random starts in the data's bounding box (enlarged by ``enlarge`` on
    each side, 20 % by default) that end within ``tolerance_fraction`` of the workspace size
    (bounding-box diagonal) from the target after ``horizon_factor`` x the longest demo duration.

    ``n_steps`` steps of ``method`` (default: a step of twice the demos' shortest sample period,
    at most 20000 steps). The step matters: the closed loop is continuous but steep where
    Sontag's term switches on, and a step 10x the demos' period trapped RK4 in a discrete-time
    cycle (LASA CShape: 0 % "converged" with 500 steps, 100 % with 2000).

    All starts are integrated together (one mapped CasADi call per segment of 256 steps, on every
    core). With ``stop_when_settled`` (closed loop only) a start is no longer integrated once its
    energy is below :func:`settled_level` of the tolerance, a set the continuous closed loop
    never leaves; its final distance is then the one at that moment (below the tolerance).
    ``progress(steps_done, n_steps)`` is called after each segment.
    """
    if not 1 <= n_starts <= MAX_STARTS:
        raise ValueError(f"n_starts must be within 1..{MAX_STARTS}, got {n_starts!r}")
    t0 = time.perf_counter()
    x, _ = demos.stacked()
    lo, hi = x.min(axis=0), x.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * (1 + enlarge)
    half = np.where(half > 0, half, 1.0)
    rng = np.random.default_rng(seed)
    starts = centre + rng.uniform(-1, 1, (n_starts, x.shape[1])) * half
    duration = max(float(t[-1] - t[0]) for t in demos.times)
    horizon = horizon_factor * duration
    if n_steps is None:
        period = demos.shortest_period()
        n_steps = int(min(20000, max(100, math.ceil(horizon / (2 * period)))))
    tol = tolerance_fraction * workspace_size(model.state, demos)
    level = settled_level(model, tol) if stop_when_settled and field == "closed-loop" else 0.0
    h = horizon / n_steps
    states = starts.copy()
    active = np.arange(n_starts)
    done, settled = 0, 0
    segment = 256
    with np.errstate(all="ignore"):
        while done < n_steps and active.size:
            k = min(segment, n_steps - done)
            states[active] = model.advance(states[active], h, k, field=field, method=method)
            done += k
            keep = np.all(np.isfinite(states[active]), axis=1)  # a diverged start stays non-finite
            if level > 0:
                below = model.energy(np.where(keep[:, None], states[active], 0.0)) < level
                settled += int(np.sum(below & keep))
                keep &= ~below
            active = active[keep]
            if progress is not None:
                progress(done if active.size else n_steps, n_steps)
    dist = distance_to_target(model, states)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    return ConvergenceReport(n_starts, float(np.mean(dist <= tol)), tol, horizon, float(np.max(dist)), starts, dist,
                             time.perf_counter() - t0, settled)
