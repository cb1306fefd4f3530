"""Vessel poses in and out of a model's state: starts given as lat/lon or x/y with a true
heading, and trajectories written back with lat/lon and true heading."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._typing import FloatArray
from ..errors import UsageError
from ..model import GuidanceModel
from ..simulate import Rollout
from .defaults import model_columns
from .geo import LocalFrame
from .log import LogColumns

__all__ = ["local_frame", "start_state", "trajectory_table", "needs_heading", "START_FRAMES"]


def local_frame(model: GuidanceModel) -> LocalFrame | None:
    """The projection of the model's frame, or None if it was not fitted on a lat/lon log."""
    frame = model.state.frame
    return LocalFrame.from_frame(frame) if frame is not None and frame.geodetic else None


def _target_grid_heading_deg(model: GuidanceModel) -> float | None:
    frame = model.state.frame
    heading = frame.target.heading_deg if frame is not None else None
    if heading is None:
        return None
    geo = local_frame(model)
    grid = geo.target_grid_heading_deg if geo is not None else None
    return float(grid) if grid is not None else float(heading)


def needs_heading(model: GuidanceModel) -> bool:
    """Whether a start of this model needs a heading (its state has one; generic 3-D states too)."""
    state = model.state
    return state.heading is not None or (state.kind is None and model.n_dims == 3)


#: How a start pose is given: geodetic (lat, lon[, true heading deg]), the log's own x/y columns
#: (x, y[, heading deg], for a model fitted on an x/y log) or local metres from the target
#: (east, north[, heading deg]).
START_FRAMES = ("geodetic", "log", "local")


def start_state(model: GuidanceModel, values: Sequence[float], *, frame: str) -> FloatArray:
    """The model state of a pose given in ``frame`` (one of :data:`START_FRAMES`)."""
    if frame not in START_FRAMES:
        raise ValueError(f"frame must be one of {', '.join(START_FRAMES)}, got {frame!r}")
    state = model.state
    d = model.n_dims
    heading = needs_heading(model)
    if heading and len(values) != 3:
        raise UsageError("this model's state includes the heading: give the position and a heading in degrees")
    if not heading and len(values) == 3:
        raise UsageError("this model has no heading state: give only the position")
    geo = local_frame(model)
    if frame == "geodetic":
        if geo is None:
            raise UsageError("a lat/lon start needs a model fitted on a lat/lon log; give the start in the log's x/y "
                             "(--start-xy) or in metres from the target (--start-local)")
        if not (-90.0 <= values[0] <= 90.0 and -180.0 <= values[1] <= 180.0):
            raise UsageError(f"start latitude {values[0]:g}, longitude {values[1]:g}: outside [-90, 90] x [-180, 180]")
        xy: FloatArray = geo.to_local(np.array([values[0]]), np.array([values[1]]))[0]
    elif frame == "log":
        if geo is not None:
            raise UsageError("this model was fitted on a lat/lon log: give the start as --start LAT,LON or in metres "
                             "from the target, --start-local EAST,NORTH")
        target = state.frame.target if state.frame is not None else None
        xy = np.array([values[0] - (target.east if target else 0.0), values[1] - (target.north if target else 0.0)])
    else:
        xy = np.array(values[:2], dtype=float)
    if state.kind is None and not heading:
        return np.array(values[:d], dtype=float) if d != 2 else xy
    if not heading:
        return xy
    grid_target = _target_grid_heading_deg(model) or 0.0
    heading_grid = float(geo.grid_heading_deg(values[2], values[0], values[1])) if frame == "geodetic" and geo else values[2]
    rel = math.radians(((heading_grid - grid_target) + 180.0) % 360.0 - 180.0)
    if state.radial is not None:
        return np.array([float(np.linalg.norm(xy)), rel])
    return np.array([xy[0], xy[1], rel])


def trajectory_table(model: GuidanceModel, runs: Sequence[Rollout],
                     columns: LogColumns | None = None) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of a trajectory CSV that every command reads back as a log.

    Columns: ``columns.demo``, ``columns.t``; the state in metres from the target
    (``east_m``, ``north_m``, or ``distance_m``) and ``heading_rel_rad`` (relative to the target's
    heading); ``guidance_on``; then the pose in the log's own frame under the log's own column
    names (``columns``, by default the model's): ``lat``/``lon`` (+ true heading in degrees) for a
    model fitted on a lat/lon log, ``x``/``y`` (+ heading in degrees) for one fitted on an x/y log.
    """
    cols_ = columns or model_columns(model) or LogColumns()
    state = model.state
    geo = local_frame(model)
    planar = state.radial is None
    has_heading = state.heading is not None
    header = [cols_.demo, cols_.t, *(["east_m", "north_m"] if planar else ["distance_m"])]
    header += (["heading_rel_rad"] if has_heading else []) + ["guidance_on"]
    target = state.frame.target if state.frame is not None else None
    own = planar and (geo is not None or target is not None)
    if own:
        header += [cols_.lat, cols_.lon] if geo is not None else [cols_.x, cols_.y]
        header += [cols_.heading] if has_heading else []
    rows: list[list[Any]] = []
    grid_target = _target_grid_heading_deg(model) or 0.0
    for run in runs:
        s = run.states
        local = [s[:, 0], s[:, 1]] if planar else [s[:, 0]]
        if has_heading:
            local.append(s[:, -1])
        for k in range(len(run.t)):
            row: list[Any] = [run.label, f"{run.t[k]:.3f}"] + [f"{c[k]:.4f}" for c in local] + [int(run.guidance_on[k])]
            rows.append(row)
        if own:
            grid_deg = np.degrees(s[:, -1]) + grid_target if has_heading else None
            if geo is not None:
                lat, lon = geo.to_geodetic(s[:, :2])
                a, b = [f"{v:.8f}" for v in lat], [f"{v:.8f}" for v in lon]
                hdg = geo.true_heading_deg(grid_deg, lat, lon) if grid_deg is not None else None
            else:
                assert target is not None
                a, b = [f"{v:.4f}" for v in s[:, 0] + target.east], [f"{v:.4f}" for v in s[:, 1] + target.north]
                hdg = grid_deg
            for j, row in enumerate(rows[len(rows) - len(run.t):]):
                row += [a[j], b[j]] + ([f"{hdg[j] % 360.0:.2f}"] if hdg is not None else [])
    return header, rows
