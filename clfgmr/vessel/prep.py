"""From a recorded vessel log to demonstrations relative to the target (paper section 4).

Steps, per demo (each a pure function of the log and :class:`PrepOptions`):

1. positions to the local metric frame: lat/lon through :class:`clfgmr.geo.LocalFrame` (UTM on
   ETRS89, or ``crs``), or x/y as given; true heading turned into grid heading (meridian
   convergence) and unwrapped;
2. resampled to a uniform ``dt`` (default: the median step of the data) by linear interpolation;
3. smoothed and differentiated by a Savitzky-Golay filter (``window_s`` seconds, cubic), which
   gives positions and velocities together;
4. the target: the mean of the demos' end points (and circular mean of their end headings) unless
   given; everything is shifted so that the target is the origin;
5. end-point correction: the demonstrations are "corrected offline to end at the same target":
   each demo's own end offset ``c`` is removed over its final stretch (``blend_s`` seconds) with
   the smooth weight ``w(s) = 3 s^2 - 2 s^3`` (C^1, so velocities stay continuous, and get the
   matching ``w'(t) c`` term). The size of each correction is reported (metres / degrees), with a
   warning when it is large;
6. the state: ``xy`` (east, north), ``xyh`` (+ heading relative to the target, radians) or
   ``polar`` (distance to the target, relative heading; the paper's reduced form).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._checks import Interval, Options, validate
from .._typing import FloatArray
from ..demos import Demonstrations
from ..errors import GeoError, InputFileError
from ..model import GuidanceModel
from ..state import STATE_KINDS, Frame, StateSpace, Target
from .geo import LocalFrame, utm_crs_for
from .log import MIN_LOG_SAMPLES, VesselLog

__all__ = ["PrepOptions", "PreparedLog", "prepare_log", "options_for_model", "data_period", "STATE_KINDS"]

#: What the heading component of a model fitted on an x/y log means.
XY_HEADING = "heading, radians, clockwise from the y axis, relative to the target heading"


@dataclass(frozen=True)
class PrepOptions:
    """Preprocessing choices (validated on construction).

    Attributes
    ----------
    state : {"xy", "xyh", "polar"}
    dt : float or None
        Resampling step in seconds (default: median step of the data).
    window_s : float
        Savitzky-Golay window in seconds (rounded to an odd number of samples >= 5).
    target_latlon : (lat, lon) or (lat, lon, heading_deg), optional
    target_xy : (x, y) or (x, y, heading_deg), optional
        The target in the log's x/y frame (or, for lat/lon logs, in the projected CRS).
    crs : str, optional
        Projected CRS for lat/lon logs (default: UTM zone of the data, ETRS89 where it applies).
    blend_s : float or None
        Length of the final stretch over which the end-point correction is blended in (default:
        a quarter of each demo's duration, at most 60 s).
    large_correction_m : float
        Warn when a demo's end-point correction exceeds this many metres.
    """

    state: str = "xy"
    dt: float | None = None
    window_s: float = 8.0
    target_latlon: tuple[float, ...] | None = None
    target_xy: tuple[float, ...] | None = None
    crs: str | None = None
    blend_s: float | None = None
    large_correction_m: float = 10.0

    def __post_init__(self) -> None:
        positive = Interval(float, 0, None, closed="neither")
        validate("state", self.state, Options(STATE_KINDS))
        validate("dt", self.dt, positive, None)
        validate("window_s", self.window_s, positive)
        validate("blend_s", self.blend_s, positive, None)
        if self.target_latlon is not None and self.target_xy is not None:
            raise ValueError("give the target as lat/lon or as x/y, not both")
        for name, tgt in (("target_latlon", self.target_latlon), ("target_xy", self.target_xy)):
            if tgt is not None and (len(tgt) not in (2, 3) or not all(math.isfinite(v) for v in tgt)):
                raise ValueError(f"{name} must be 2 or 3 finite numbers, got {tgt!r}")
        if self.target_latlon is not None and not (-90 <= self.target_latlon[0] <= 90 and -180 <= self.target_latlon[1] <= 180):
            raise ValueError(f"target latitude/longitude out of range: {self.target_latlon!r}")


@dataclass(frozen=True)
class PreparedLog:
    """Demonstrations ready to fit, with their state description and what preprocessing did."""

    demos: Demonstrations
    state: StateSpace
    local_frame: LocalFrame | None
    target_xy: tuple[float, float]
    target_heading_deg: float | None
    dt: float
    window_samples: int
    corrections_m: dict[str, float]
    heading_corrections_deg: dict[str, float]
    raw_points: dict[str, int]
    warnings: tuple[str, ...] = field(default=())

    def provenance(self, sources: tuple[tuple[str, str], ...] = ()) -> dict[str, Any]:
        """What a model fitted on these demos should remember besides its state (its metadata)."""
        return {
            "preprocessing": {
                "dt": self.dt,
                "savgol_window_samples": self.window_samples,
                "corrections_m": self.corrections_m,
                "heading_corrections_deg": self.heading_corrections_deg,
                "raw_points": self.raw_points,
            },
            "sources": [{"file": f, "sha256": h} for f, h in sources],
        }


#: Most samples one demo may have after resampling (a day at 50 Hz).
MAX_RESAMPLED = 5_000_000
#: A target farther than this from every sample of the demos is refused (metres).
MAX_TARGET_OFFSET_M = 10_000.0


def _odd_window(window_s: float, dt: float, n: int) -> int:
    w = int(round(window_s / dt))
    w = max(5, w | 1)
    if w > n:
        w = n if n % 2 == 1 else n - 1
    return w


def _smoothstep(t: FloatArray, t_end: float, blend: float) -> tuple[FloatArray, FloatArray]:
    s = np.clip((t - (t_end - blend)) / blend, 0.0, 1.0)
    return s * s * (3 - 2 * s), 6 * s * (1 - s) / blend


def _circular_mean_deg(angles_deg: FloatArray) -> float:
    a = np.radians(angles_deg)
    return float(np.degrees(math.atan2(float(np.mean(np.sin(a))), float(np.mean(np.cos(a))))))


def prepare_log(log: VesselLog, options: PrepOptions | None = None) -> PreparedLog:
    """Turn a validated log into :class:`clfgmr.Demonstrations` (see the module docstring).

    Raises
    ------
    InputFileError
        The state needs a heading the log lacks, a target/CRS does not fit the data, ...
    """
    from scipy.signal import savgol_filter  # deferred: scipy.signal is slow to import

    opts = options or PrepOptions()
    layout = StateSpace.of_kind(opts.state)
    use_heading = layout.heading is not None
    if use_heading and not log.has_heading:
        raise InputFileError(f"{log.tracks[0].source}: state {opts.state!r} needs a heading column; the log has none")
    if opts.target_latlon is not None and not log.geodetic:
        raise InputFileError(f"{log.tracks[0].source}: the target is in lat/lon (given with --target, or the "
                             "model's frame) but this log has x/y positions; give the target in x/y or use a lat/lon log")
    if opts.crs is not None and not log.geodetic:
        raise InputFileError(f"{log.tracks[0].source}: a CRS applies to lat/lon logs only")
    for tgt in (opts.target_latlon, opts.target_xy):
        if tgt is not None and len(tgt) == 3 and not use_heading:
            raise InputFileError(f"a target heading was given but state {opts.state!r} has no heading")

    # 1. local metric frame (absolute projected coordinates first)
    frame0: LocalFrame | None = None
    if log.geodetic:
        lat_all = np.concatenate([tr.lat for tr in log.tracks if tr.lat is not None])
        lon_all = np.concatenate([tr.lon for tr in log.tracks if tr.lon is not None])
        crs = opts.crs or utm_crs_for(lat_all, lon_all)
        try:
            frame0 = LocalFrame.at(crs, float(np.mean(lat_all)), float(np.mean(lon_all)))
        except GeoError as err:
            raise InputFileError(f"CRS {crs}: {err}") from err
    tracks_abs = []
    for tr in log.tracks:
        if frame0 is not None and tr.lat is not None and tr.lon is not None:
            e, n = frame0.project(tr.lat, tr.lon)
            heading = None if tr.heading_deg is None else frame0.grid_heading_deg(tr.heading_deg, tr.lat, tr.lon)
        elif tr.x is not None and tr.y is not None:
            e, n = tr.x, tr.y
            heading = tr.heading_deg
        else:  # read_log guarantees one pair per log
            raise InputFileError(f"{tr.source}: demo {tr.label!r} has no positions")
        if heading is not None:
            heading = np.degrees(np.unwrap(np.radians(heading)))
        tracks_abs.append((tr, np.column_stack([e, n]), heading))

    # 2.-3. resample and smooth
    steps = np.concatenate([np.diff(tr.t) for tr in log.tracks])
    dt = float(opts.dt if opts.dt is not None else np.median(steps))
    smoothed = []
    windows = []
    for tr, pos, heading in tracks_abs:
        n_resampled = (float(tr.t[-1]) - float(tr.t[0])) / dt + 1
        if n_resampled > MAX_RESAMPLED:
            raise InputFileError(f"{tr.source}: demo {tr.label!r}: {n_resampled:.3g} samples at dt={dt:g} s over its "
                                 f"{tr.t[-1] - tr.t[0]:g} s, more than {MAX_RESAMPLED}; use a larger dt")
        t_u = np.arange(tr.t[0], tr.t[-1] + 1e-9 * dt, dt)
        if t_u.size < MIN_LOG_SAMPLES:
            raise InputFileError(f"{tr.source}: demo {tr.label!r}: only {t_u.size} samples at dt={dt:g} s "
                                 f"(it lasts {tr.t[-1] - tr.t[0]:g} s, at least {MIN_LOG_SAMPLES} samples are "
                                 "needed); use a smaller dt")
        channels = [np.interp(t_u, tr.t, pos[:, 0]), np.interp(t_u, tr.t, pos[:, 1])]
        if use_heading and heading is not None:
            channels.append(np.interp(t_u, tr.t, heading))
        raw = np.column_stack(channels)
        win = _odd_window(opts.window_s, dt, t_u.size)
        windows.append(win)
        order = min(3, win - 2)
        value = savgol_filter(raw, win, order, axis=0, mode="interp")
        rate = savgol_filter(raw, win, order, deriv=1, delta=dt, axis=0, mode="interp")
        smoothed.append((tr, t_u, value, rate))

    # 4. target
    ends = np.array([v[-1, :2] for _, _, v, _ in smoothed])
    target_heading_true: float | None = None
    if opts.target_latlon is not None and frame0 is not None:
        te, tn = frame0.project([opts.target_latlon[0]], [opts.target_latlon[1]])
        target_xy = (float(te[0]), float(tn[0]))
        if len(opts.target_latlon) == 3:
            target_heading_true = float(opts.target_latlon[2])
    elif opts.target_xy is not None:
        target_xy = (float(opts.target_xy[0]), float(opts.target_xy[1]))
        if len(opts.target_xy) == 3:
            target_heading_true = float(opts.target_xy[2])
    else:
        target_xy = (float(ends[:, 0].mean()), float(ends[:, 1].mean()))
    every = np.vstack([value[:, :2] for _, _, value, _ in smoothed])
    nearest = float(np.min(np.hypot(every[:, 0] - target_xy[0], every[:, 1] - target_xy[1])))
    if not nearest <= MAX_TARGET_OFFSET_M:
        raise InputFileError(f"the target is {nearest:.4g} m from the nearest sample of the demos (more than "
                             f"{MAX_TARGET_OFFSET_M:g} m): check its coordinates and frame")
    frame: LocalFrame | None = None
    if frame0 is not None:
        frame = LocalFrame.at_xy(frame0.crs, target_xy[0], target_xy[1])
    target_grid_heading: float | None = None
    if use_heading:
        if target_heading_true is None:
            end_grid = np.array([v[-1, 2] for _, _, v, _ in smoothed])
            target_grid_heading = _circular_mean_deg(end_grid)
            target_heading_true = (float(frame.true_heading_deg(target_grid_heading, frame.origin_lat, frame.origin_lon))
                                   if frame is not None else target_grid_heading % 360.0)
        else:
            target_grid_heading = (float(frame.grid_heading_deg(target_heading_true, frame.origin_lat, frame.origin_lon))
                                   if frame is not None else target_heading_true)
        if frame is not None:
            frame = LocalFrame(frame.crs, frame.origin_east, frame.origin_north, frame.origin_lat, frame.origin_lon,
                               target_heading_true)

    # 5. shift and end-point correction; 6. state
    states, velocities, times, labels = [], [], [], []
    corrections: dict[str, float] = {}
    heading_corr: dict[str, float] = {}
    warn: list[str] = list(log.warnings)
    for tr, t_u, value, rate in smoothed:
        rel = value[:, :2] - np.array(target_xy)
        vel = rate[:, :2].copy()
        duration = float(t_u[-1] - t_u[0])
        blend = min(opts.blend_s or min(60.0, duration / 4), duration)
        w, dw = _smoothstep(t_u, float(t_u[-1]), blend)
        offset = -rel[-1]
        rel = rel + w[:, None] * offset
        vel = vel + dw[:, None] * offset
        size = float(np.linalg.norm(offset))
        corrections[tr.label] = size
        start_dist = float(np.linalg.norm(rel[0]))
        if size > opts.large_correction_m:
            warn.append(f"demo {tr.label!r} ({tr.source}): end point corrected by {size:.1f} m "
                        f"(more than {opts.large_correction_m:g} m; start is {start_dist:.0f} m from the target)")
        cols, vcols = [rel[:, 0], rel[:, 1]], [vel[:, 0], vel[:, 1]]
        if use_heading and target_grid_heading is not None:
            h = np.radians(value[:, 2] - target_grid_heading)
            h = h - 2 * math.pi * round(float(h[-1]) / (2 * math.pi))  # ends within (-pi, pi] of the target
            hr = np.radians(rate[:, 2])
            h_off = -float(h[-1])
            h = h + w * h_off
            hr = hr + dw * h_off
            heading_corr[tr.label] = math.degrees(abs(h_off))
            if math.degrees(abs(h_off)) > 30:
                warn.append(f"demo {tr.label!r} ({tr.source}): end heading corrected by {math.degrees(abs(h_off)):.0f} deg")
            if layout.radial is None:  # xyh: east, north, heading
                cols.append(h)
                vcols.append(hr)
            else:  # polar: distance, heading
                r = np.hypot(rel[:, 0], rel[:, 1])
                with np.errstate(invalid="ignore", divide="ignore"):
                    dr = np.where(r > 0, (rel[:, 0] * vel[:, 0] + rel[:, 1] * vel[:, 1]) / np.where(r > 0, r, 1), 0.0)
                cols, vcols = [r, h], [dr, hr]
        states.append(np.column_stack(cols))
        velocities.append(np.column_stack(vcols))
        times.append(t_u - t_u[0])
        labels.append(tr.label)
    demos = Demonstrations.from_arrays(states, times=times, velocities=velocities, labels=labels)
    model_frame = (frame.to_frame() if frame is not None
                   else Frame(None, Target(target_xy[0], target_xy[1], heading_deg=target_heading_true), XY_HEADING))
    return PreparedLog(
        demos=demos,
        state=StateSpace.of_kind(opts.state, model_frame),
        local_frame=frame,
        target_xy=target_xy,
        target_heading_deg=target_heading_true,
        dt=dt,
        window_samples=int(np.median(windows)),
        corrections_m=corrections,
        heading_corrections_deg=heading_corr,
        raw_points={tr.label: tr.n_samples for tr in log.tracks},
        warnings=tuple(warn),
    )



def _preprocessing(model: GuidanceModel) -> dict[str, Any]:
    """The preprocessing record that :func:`clfgmr.vessel.fit_log` stored in the model."""
    prep = model.metadata.get("preprocessing")
    return dict(prep) if isinstance(prep, dict) else {}


def data_period(model: GuidanceModel) -> float | None:
    """The sample period (s) of the log the model was fitted on, if it was fitted on one."""
    dt = _preprocessing(model).get("dt")
    return float(dt) if dt else None


def options_for_model(model: GuidanceModel) -> PrepOptions:
    """Preprocessing that puts a new log in ``model``'s frame (same state, CRS, target, dt)."""
    state = model.state
    if state.kind not in STATE_KINDS or state.frame is None:
        raise InputFileError("this model was not fitted on a vessel log (no vessel state layout in it); "
                             "it cannot read CSV logs")
    target = state.frame.target
    prep = _preprocessing(model)
    heading = target.heading_deg if state.heading is not None else None
    extra: tuple[float, ...] = () if heading is None else (float(heading),)
    if state.frame.crs and target.lat is not None and target.lon is not None:
        return PrepOptions(state=state.kind, dt=prep.get("dt"), target_latlon=(target.lat, target.lon, *extra),
                           crs=state.frame.crs, window_s=_window_seconds(prep))
    return PrepOptions(state=state.kind, dt=prep.get("dt"), target_xy=(target.east, target.north, *extra),
                       window_s=_window_seconds(prep))


def _window_seconds(prep: dict[str, Any]) -> float:
    w, dt = prep.get("savgol_window_samples"), prep.get("dt")
    if w and dt:
        return float(w) * float(dt)
    return PrepOptions.window_s
