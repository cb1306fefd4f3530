"""Corrective samples beside the demonstrations: where a displaced boat should go.

A demonstration says what to do *on* its path; a boat pushed off it by a current or a late
start needs the field to bring it back. For anchors along each demonstration (about
``ANCHORS_PER_DEMO`` of them, evenly spaced) two samples are added at a distance ``delta`` to
either side of the path (in the plane of ``components``, across the demonstrated velocity), with
the demonstrated velocity plus a return toward the path at the rate ``1 / time``::

    x' = x + s delta_i n,   v' = v - s delta_i n / time,   s = +-1,
    delta_i = delta min(1, |x|_p / (3 delta))      (tapered near the target, where the paths meet)

With a heading component ``h`` (:func:`heading_samples`) the same anchors also get two samples
turned by ``+-eta_i`` (radians), whose heading rate returns to the demonstrated one at the same
rate, ``x' = x + s eta_i e_h``, ``v' = v - s eta_i e_h / time`` (``eta_i`` tapered like
``delta_i``): a boat whose heading is off the demonstrated one is told to turn back, instead of
leaving the field there to the GMR's extrapolation in the heading.

They only add data to the least-squares fit: the convergence guarantee is structural and does
not depend on them.
"""

from __future__ import annotations

import numpy as np

from .._typing import FloatArray
from ..demos import Demonstrations

__all__ = ["corridor_samples", "heading_samples", "pull_pieces", "ANCHORS_PER_DEMO"]

#: Anchors per demonstration (each gives two samples).
ANCHORS_PER_DEMO = 150


def _anchors(x: FloatArray) -> FloatArray:
    return np.unique(np.linspace(0, x.shape[0] - 1, min(ANCHORS_PER_DEMO, x.shape[0])).round().astype(int))


def heading_samples(demos: Demonstrations, eta: float, time: float, component: int, plane: tuple[int, ...],
                    taper: float) -> tuple[FloatArray, FloatArray]:
    """The turned corrective samples (x, v) of the module docstring, physical units,
    ``(2 * anchors, d)`` each: offsets ``+-eta min(1, |x|_plane / taper)`` on ``component``."""
    xs, vs = [], []
    for x, v in zip(demos.positions, demos.velocities):
        idx = _anchors(x)
        xa, va = x[idx], v[idx]
        size = eta * np.minimum(1.0, np.linalg.norm(xa[:, list(plane)], axis=1) / taper)
        for side in (1.0, -1.0):
            shift = np.zeros_like(xa)
            shift[:, component] = side * size
            xs.append(xa + shift)
            vs.append(va - shift / time)
    return np.vstack(xs), np.vstack(vs)


def corridor_samples(demos: Demonstrations, delta: float, time: float,
                     components: tuple[int, ...]) -> tuple[FloatArray, FloatArray]:
    """The corrective samples (x, v), physical units, ``(2 * anchors, d)`` each."""
    if len(components) != 2:
        raise ValueError(f"corridor samples need a plane of two components, got {components!r}")
    i, j = components
    xs, vs = [], []
    for x, v in zip(demos.positions, demos.velocities):
        idx = _anchors(x)
        xa, va = x[idx], v[idx]
        plane = va[:, [i, j]]
        speed = np.linalg.norm(plane, axis=1)
        ok = speed > 1e-9 * max(float(speed.max()), 1e-300)
        xa, va, plane, speed = xa[ok], va[ok], plane[ok], speed[ok]
        normal = np.column_stack([-plane[:, 1], plane[:, 0]]) / speed[:, None]
        dist = np.linalg.norm(xa[:, [i, j]], axis=1)
        size = delta * np.minimum(1.0, dist / (3.0 * delta))
        for side in (1.0, -1.0):
            shift = np.zeros_like(xa)
            shift[:, i], shift[:, j] = side * size * normal[:, 0], side * size * normal[:, 1]
            xs.append(xa + shift)
            vs.append(va - shift / time)
    return np.vstack(xs), np.vstack(vs)


def pull_pieces(demos: Demonstrations, components: tuple[int, ...], spacing: float
                ) -> tuple[tuple[tuple[float, float], ...], tuple[tuple[float, float], ...], tuple[float, ...]]:
    """Points every ``spacing`` (at least) of arc length along each demonstration, centred in
    their stretch (in the plane of ``components``, physical units), the unit normals of the
    course there (the chord over one spacing) and the demonstrated speed over that chord."""
    i, j = components
    points: list[tuple[float, float]] = []
    normals: list[tuple[float, float]] = []
    speeds: list[float] = []
    for x, tt in zip(demos.positions, demos.times):
        xy = x[:, [i, j]]
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.r_[0.0, np.cumsum(seg)]
        if s[-1] <= 0:
            continue
        n_pieces = max(1, int(s[-1] // spacing))
        for c in (np.arange(n_pieces) + 0.5) * s[-1] / n_pieces:
            a, b = max(c - spacing / 2, 0.0), min(c + spacing / 2, s[-1])
            pa = np.array([np.interp(a, s, xy[:, 0]), np.interp(a, s, xy[:, 1])])
            pb = np.array([np.interp(b, s, xy[:, 0]), np.interp(b, s, xy[:, 1])])
            pc = np.array([np.interp(c, s, xy[:, 0]), np.interp(c, s, xy[:, 1])])
            t = pb - pa
            norm = float(np.linalg.norm(t))
            if norm <= 0:
                continue
            points.append((float(pc[0]), float(pc[1])))
            speeds.append(float((b - a) / max(np.interp(b, s, tt) - np.interp(a, s, tt), 1e-300)))
            normals.append((float(-t[1] / norm), float(t[0] / norm)))
    return tuple(points), tuple(normals), tuple(speeds)
