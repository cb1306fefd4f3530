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
from .geo import LocalFrame

__all__ = ["local_frame", "start_state", "trajectory_table", "needs_heading"]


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


def start_state(model: GuidanceModel, values: Sequence[float], *, geodetic: bool) -> FloatArray:
    """The model state of a pose: ``(lat, lon[, true heading deg])`` if ``geodetic``, else
    ``(x, y[, heading deg])`` in the log's x/y (or projected) frame."""
    state = model.state
    d = model.n_dims
    heading = needs_heading(model)
    if heading and len(values) != 3:
        raise UsageError("this model's state includes the heading: give the position and a heading in degrees")
    if not heading and len(values) == 3:
        raise UsageError("this model has no heading state: give only the position")
    geo = local_frame(model)
    if geodetic:
        if geo is None:
            raise UsageError("a lat/lon start needs a model fitted on a lat/lon log; give the start in x/y")
        if not (-90.0 <= values[0] <= 90.0 and -180.0 <= values[1] <= 180.0):
            raise UsageError(f"start latitude {values[0]:g}, longitude {values[1]:g}: outside [-90, 90] x [-180, 180]")
        xy: FloatArray = geo.to_local(np.array([values[0]]), np.array([values[1]]))[0]
    elif state.frame is not None:
        xy = np.array([values[0] - state.frame.target.east, values[1] - state.frame.target.north])
    else:
        xy = np.array(values[:2], dtype=float)
    if state.kind is None and not heading:
        return np.array(values[:d], dtype=float) if d != 2 else xy
    if not heading:
        return xy
    grid_target = _target_grid_heading_deg(model) or 0.0
    heading_grid = float(geo.grid_heading_deg(values[2], values[0], values[1])) if geodetic and geo else values[2]
    rel = math.radians(((heading_grid - grid_target) + 180.0) % 360.0 - 180.0)
    if state.radial is not None:
        return np.array([float(np.linalg.norm(xy)), rel])
    return np.array([xy[0], xy[1], rel])


def trajectory_table(model: GuidanceModel, runs: Sequence[Rollout]) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of a trajectory CSV: demo, t, the state (x/y metres from the target, or
    the distance; heading in radians relative to the target), guidance_on, and lat/lon (+ true
    heading in degrees) when the model has a geodetic frame."""
    state = model.state
    geo = local_frame(model)
    planar = state.radial is None
    has_heading = state.heading is not None
    header = ["demo", "t", *(["x", "y"] if planar else ["distance"])] + (["heading"] if has_heading else [])
    header.append("guidance_on")
    geodetic = geo is not None and planar
    if geodetic:
        header += ["lat", "lon"] + (["heading_deg"] if has_heading else [])
    rows: list[list[Any]] = []
    grid_target = _target_grid_heading_deg(model) or 0.0
    for run in runs:
        s = run.states
        cols = [s[:, 0], s[:, 1]] if planar else [s[:, 0]]
        if has_heading:
            cols.append(s[:, -1])
        extra: list[FloatArray] = []
        if geo is not None and geodetic:
            lat, lon = geo.to_geodetic(s[:, :2])
            extra = [lat, lon]
            if has_heading:
                extra.append(geo.true_heading_deg(np.degrees(s[:, -1]) + grid_target, lat, lon))
        for k in range(len(run.t)):
            row: list[Any] = [run.label, f"{run.t[k]:.3f}"] + [f"{c[k]:.4f}" for c in cols] + [int(run.guidance_on[k])]
            if extra:
                row += [f"{extra[0][k]:.8f}", f"{extra[1][k]:.8f}"] + ([f"{extra[2][k]:.2f}"] if has_heading else [])
            rows.append(row)
    return header, rows
