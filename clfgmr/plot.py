"""Figures: the field over energy levels, control effort, SEA areas, heading, GMR vs GMR + control.

Every function builds a :class:`matplotlib.figure.Figure` directly (no ``pyplot``: nothing opens
a window, whatever the backend) and returns it; :func:`save_figure` writes PNG/SVG/PDF by the
file extension. matplotlib is imported only when a figure is made.

For ``xyh`` models the plane pictures are the (east, north) slice at heading = target heading
(relative heading 0); for ``polar`` models the plane is (distance, heading). Given no-go zones
(``zones=``, :class:`clfgmr.zones.NoGoZones`), every plane picture of a model with an east/north
plane draws them filled, with the outline of their clearance.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from ._files import atomic_write
from ._typing import FloatArray
from .demos import Demonstrations
from .metrics import reproduce, swept_error_area
from .model import GuidanceModel
from .zones import NoGoZones, polygon_arrays

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .selection import Selection

__all__ = [
    "field_figure",
    "control_effort_figure",
    "sea_figure",
    "sweep_figure",
    "heading_figure",
    "comparison_figure",
    "overview_figure",
    "figure",
    "save_figure",
    "FIGURE_KINDS",
    "NEEDS_DEMOS",
]

FIGURE_KINDS = ("overview", "field", "effort", "sea", "heading", "compare")
#: The figures that draw demonstrations and so need them.
NEEDS_DEMOS = ("sea", "heading", "compare")
_DEMO_COLOUR = "#1f3b73"
_REPRO_COLOUR = "#d62728"


def _figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure  # deferred: matplotlib is imported only when a figure is made

    return Figure(figsize=(width, height), layout="constrained")


def _labels(model: GuidanceModel) -> tuple[str, str]:
    state = model.state
    if state.names is not None and state.units is not None:
        def lab(i: int) -> str:
            unit = "deg" if i in state.angles else state.unit(i)
            return f"{state.name(i)} [{unit}]"
        return lab(0), lab(1)
    return "x1", "x2"


def _plane_scale(model: GuidanceModel) -> FloatArray:
    """Display factor of the two plane axes (angles are shown in degrees)."""
    return np.array([np.degrees(1.0) if i in model.state.angles else 1.0 for i in range(2)])


def _same_units(model: GuidanceModel) -> bool:
    """Whether the two plane axes are lengths in one known unit (then drawn to scale)."""
    state = model.state
    return state.units is not None and state.unit(0) == state.unit(1) and not {0, 1} & set(state.angles)


def _finish_plane(ax: Axes, model: GuidanceModel, title: str | None = None, *,
                  adjustable: Literal["box", "datalim"] = "box") -> None:
    """The target, axis labels, aspect, title and legend every plane picture shares."""
    ax.plot(0, 0, marker="*", color="gold", mec="k", ms=15, ls="none", label="target", zorder=5)
    xl, yl = _labels(model)
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    if _same_units(model):
        ax.set_aspect("equal", adjustable=adjustable)
    if title is not None:
        ax.set_title(title)
    _legend(ax)


_LAND_COLOUR = "#d9c8a0"


def _draw_zones(ax: Axes, model: GuidanceModel, zones: NoGoZones | None) -> None:
    """The zones filled (holes left open) and the keep-out region's outline (the clearance),
    without changing the axes' limits: fixed limits stay as they are, and autoscaled ones keep
    autoscaling over the data drawn before the zones (fixing them would make an equal aspect
    with ``adjustable="datalim"`` override them at draw time, and matplotlib log a warning)."""
    if zones is None:
        return
    if model.state.plane != (0, 1):
        raise ValueError(f"no-go zones are drawn on an east/north plane; a {model.state.kind!r} state has none")
    from matplotlib.patches import PathPatch  # deferred with the rest of matplotlib
    from matplotlib.path import Path as MplPath
    from shapely.geometry.polygon import orient  # deferred: ~0.1 s

    xlim, ylim = ax.get_xlim(), ax.get_ylim()
    autoscaled = ax.get_autoscalex_on() and ax.get_autoscaley_on()
    data_limits = ax.dataLim.frozen()
    for geometry, face in ((zones.zones, True), (zones.keep_out, False)):
        polys: list[Any] = list(geometry.geoms) if hasattr(geometry, "geoms") else [geometry]
        for i, poly in enumerate(p for p in polys if p.geom_type == "Polygon" and not p.is_empty):
            poly = orient(poly, 1.0)  # outline counter-clockwise, holes clockwise: the nonzero rule leaves holes open
            for j, (ext, holes) in enumerate(polygon_arrays(poly)):
                path = MplPath.make_compound_path(*(MplPath(r, closed=True) for r in (ext, *holes)))
                first = i == 0 and j == 0
                if face:
                    ax.add_patch(PathPatch(path, facecolor=_LAND_COLOUR, edgecolor="#7a6a48", lw=0.8, zorder=3,
                                           label="no-go zones" if first else None))
                elif zones.clearance > 0:
                    ax.add_patch(PathPatch(path, facecolor="none", edgecolor="#7a6a48", lw=0.8, ls="--", zorder=3,
                                           label=f"clearance {zones.clearance:g} m" if first else None))
    if autoscaled:  # the zones out of the data limits, the view still autoscaled over the rest
        ax.dataLim.set(data_limits)
        ax.autoscale_view()
    else:
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)


def _legend(ax: Axes) -> None:
    """Every figure's legend: below its axes, in one row or two (never over the data; and
    matplotlib's ``loc="best"`` search cost seconds per figure)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=min(len(handles), 4),
                  fontsize=8, frameon=False)


def _area_text(model: GuidanceModel, area: float) -> str:
    """An area in the plane's units: m² below 0.1 km², km² above, ``m·deg``-style for mixed axes."""
    state = model.state
    if state.units is None:
        return f"{area:.3g} units²"
    if not _same_units(model):
        return f"{area:.3g} {state.unit(0)}·{'deg' if 1 in state.angles else state.unit(1)}"
    if state.unit(0) == "m" and area >= 1e5:
        return f"{area / 1e6:.3g} km²"
    return f"{area:.0f} {state.unit(0)}²" if area >= 100 else f"{area:.3g} {state.unit(0)}²"


def _plane_box(model: GuidanceModel, demos: Demonstrations | None, margin: float = 0.25) -> tuple[FloatArray, FloatArray]:
    if demos is not None:
        x, _ = demos.stacked()
        lo, hi = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    else:
        s = model.scaling.position_scale[:2]
        lo, hi = -s, s
    lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    lo, hi = lo - margin * span, hi + margin * span
    if model.state.radial == 0:  # a distance is never negative
        lo[0] = 0.0
    return lo, hi


def _grid_states(model: GuidanceModel, lo: FloatArray, hi: FloatArray, n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    g0 = np.linspace(lo[0], hi[0], n)
    g1 = np.linspace(lo[1], hi[1], n)
    a, b = np.meshgrid(g0, g1)
    states = np.zeros((a.size, model.n_dims))
    states[:, 0], states[:, 1] = a.ravel(), b.ravel()
    return a, b, states


def _draw_field(ax: Axes, model: GuidanceModel, demos: Demonstrations | None, *, field: str, n_grid: int,
                reproductions: bool, energy: bool = True, zones: NoGoZones | None = None) -> None:
    lo, hi = _plane_box(model, demos)
    a, b, states = _grid_states(model, lo, hi, n_grid)
    scale = _plane_scale(model)
    ev = model.evaluate(states)
    vel = ev["v"] if field == "closed-loop" else ev["v_gmr"]
    if energy:
        levels_v = ev["V"].reshape(a.shape)
        pos = levels_v[levels_v > 0]
        if pos.size:
            levels = np.geomspace(max(pos.min(), pos.max() * 1e-4), pos.max(), 14)
            cs = ax.contourf(a * scale[0], b * scale[1], np.clip(levels_v, levels[0], levels[-1]), levels=levels,
                             cmap="Blues_r", alpha=0.55, norm=_log_norm(levels))
            decades = 10.0 ** np.arange(np.ceil(np.log10(levels[0])), np.floor(np.log10(levels[-1])) + 1)
            cb = ax.figure.colorbar(cs, ax=ax, label="Lyapunov function V (dimensionless, log scale)", shrink=0.8,
                                    ticks=decades)
            cb.ax.set_yticklabels([f"1e{int(np.log10(t))}" for t in decades])
    u = vel[:, 0].reshape(a.shape) * scale[0]
    w = vel[:, 1].reshape(a.shape) * scale[1]
    ax.streamplot(a[0] * scale[0], b[:, 0] * scale[1], u, w, density=1.1, color="0.25", linewidth=0.6, arrowsize=0.7)
    if demos is not None:
        for i, p in enumerate(demos.positions):
            ax.plot(p[:, 0] * scale[0], p[:, 1] * scale[1], color=_DEMO_COLOUR, lw=2.0, label="demonstrations" if i == 0 else None)
            ax.plot(p[0, 0] * scale[0], p[0, 1] * scale[1], "o", color=_DEMO_COLOUR, ms=5)
        if reproductions:
            for i, r in enumerate(reproduce(model, demos, horizon=2.0, field=field)):
                ok = np.all(np.isfinite(r), axis=1)
                ax.plot(r[ok, 0] * scale[0], r[ok, 1] * scale[1], "--", color=_REPRO_COLOUR, lw=1.5,
                        label=("reproductions (2x demo duration)" if i == 0 else None))
    ax.set_xlim(lo[0] * scale[0], hi[0] * scale[0])
    ax.set_ylim(lo[1] * scale[1], hi[1] * scale[1])
    _draw_zones(ax, model, zones)
    name = "GMR + control" if field == "closed-loop" else "GMR alone"
    _finish_plane(ax, model, f"Guidance field ({name}){_slice_note(model)}")


def _log_norm(levels: FloatArray) -> Any:
    from matplotlib.colors import LogNorm  # deferred with the rest of matplotlib

    return LogNorm(vmin=float(levels[0]), vmax=float(levels[-1]))


def _slice_note(model: GuidanceModel) -> str:
    """For states beyond the plane: which slice the plane picture shows (the target's)."""
    state = model.state
    if state.names is None or model.n_dims <= 2:
        return ""
    return f" (slice at target {', '.join(state.names[2:])})"


def _axes(ax: Axes | None) -> tuple[Figure, Axes]:
    """``ax`` and its figure, or a new single-axes figure (matplotlib's ``ax=`` convention)."""
    if ax is not None:
        return ax.get_figure(root=True), ax  # type: ignore[return-value]
    fig = _figure(7.5, 6.5)
    return fig, fig.add_subplot()


def field_figure(model: GuidanceModel, demos: Demonstrations | None = None, *, field: str = "closed-loop",
                 n_grid: int = 70, reproductions: bool = True, ax: Axes | None = None,
                 zones: NoGoZones | None = None) -> Figure:
    """Streamlines of the field over energy levels, demos, reproductions, the target and the
    no-go ``zones`` if given (drawn into ``ax`` if given; returns its figure)."""
    fig, ax = _axes(ax)
    _draw_field(ax, model, demos, field=field, n_grid=n_grid, reproductions=reproductions, zones=zones)
    return fig


def control_effort_figure(model: GuidanceModel, demos: Demonstrations | None = None, *, n_grid: int = 120,
                          ax: Axes | None = None, zones: NoGoZones | None = None) -> Figure:
    """|u| over the plane: where Sontag's correction works hard (paper Fig. 9; into ``ax`` if given)."""
    fig, ax = _axes(ax)
    _draw_effort(ax, model, demos, n_grid, zones)
    return fig


def _draw_effort(ax: Axes, model: GuidanceModel, demos: Demonstrations | None, n_grid: int,
                 zones: NoGoZones | None = None) -> None:
    lo, hi = _plane_box(model, demos)
    a, b, states = _grid_states(model, lo, hi, n_grid)
    scale = _plane_scale(model)
    u = model.control(states)
    mag = np.linalg.norm(u[:, :2], axis=1).reshape(a.shape)
    unit = f"{model.state.unit(0)}/s" if model.state.units is not None else "units/s"
    # colour scale capped at the 98th percentile, and at twice the demos' largest speed: |u| jumps
    # near the target and grows off the data, and would otherwise wash out the rest
    vmax = float(np.nanpercentile(mag, 98))
    cap = "98th percentile"
    if demos is not None:
        top = 2.0 * float(np.max(np.linalg.norm(demos.stacked()[1][:, :2], axis=1)))
        if 0 < top < vmax:
            vmax, cap = top, "2x the demos' top speed"
    im = ax.pcolormesh(a * scale[0], b * scale[1], mag, cmap="magma", shading="gouraud", vmin=0, vmax=vmax or None)
    ax.figure.colorbar(im, ax=ax, label=f"|u| on the plane [{unit}] (colours capped at {cap})", shrink=0.8,
                       extend="max")
    if demos is not None:
        for i, p in enumerate(demos.positions):
            ax.plot(p[:, 0] * scale[0], p[:, 1] * scale[1], color="w", lw=1.5, label="demonstrations" if i == 0 else None)
    _draw_zones(ax, model, zones)
    _finish_plane(ax, model, f"Control effort |u|{_slice_note(model)}")


def sea_figure(model: GuidanceModel, demos: Demonstrations, *, ax: Axes | None = None,
               zones: NoGoZones | None = None) -> Figure:
    """The swept error areas between each demo and its reproduction (paper Fig. 12; into ``ax`` if given)."""
    fig, ax = _axes(ax)
    _draw_sea(ax, model, demos, zones)
    return fig


def _draw_sea(ax: Axes, model: GuidanceModel, demos: Demonstrations, zones: NoGoZones | None = None) -> None:
    from matplotlib.collections import PolyCollection  # deferred with the rest of matplotlib

    scale = _plane_scale(model)
    reps = reproduce(model, demos)
    for i, (p, r) in enumerate(zip(demos.positions, reps)):
        x, xh = p[:, :2] * scale, r[:, :2] * scale
        quads = np.stack([x[:-1], x[1:], xh[1:], xh[:-1]], axis=1)
        ax.add_collection(PolyCollection(list(quads), facecolor="#f4a582", edgecolor="none", alpha=0.8,
                                         label="swept error area" if i == 0 else None))
        sea = swept_error_area(p[:, :2], r[:, :2])
        ax.plot(x[:, 0], x[:, 1], color=_DEMO_COLOUR, lw=1.6, label="demonstrations" if i == 0 else None)
        ax.plot(xh[:, 0], xh[:, 1], "--", color=_REPRO_COLOUR, lw=1.3, label="reproductions" if i == 0 else None)
        ax.annotate(f"{demos.labels[i]}: SEA {_area_text(model, sea)}", x[0], fontsize=8, xytext=(4, 4), textcoords="offset points")
    ax.autoscale()
    _draw_zones(ax, model, zones)
    _finish_plane(ax, model, "Swept error area (demo vs reproduction over the demo's duration)", adjustable="datalim")


def sweep_figure(selection: Selection, *, unit: str = "", ax: Axes | None = None) -> Figure:
    """Held-out score against K, one line per (L, rho0) with the spread over the held-out demos
    (bar from the lowest to the highest); hollow markers: the full fit does not bring every
    random start home; the chosen configuration starred (``unit``: the score's, for the label)."""
    fig, ax = _axes(ax)
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in selection.rows:
        key = tuple((k, row[k]) for k in ("n_asym", "rho0", "gmm_init") if k in row)
        groups.setdefault(key, []).append(row)
    for key, rows in groups.items():
        rows = sorted((r for r in rows if r.get("heldout_score_mean") is not None and "n_gaussians" in r),
                      key=lambda r: r["n_gaussians"])
        if not rows:
            continue
        k = np.array([r["n_gaussians"] for r in rows], dtype=float)
        mean = np.array([r["heldout_score_mean"] for r in rows])
        spread = np.array([[r["heldout_score_mean"] - r["heldout_score_min"] for r in rows],
                           [r["heldout_score_max"] - r["heldout_score_mean"] for r in rows]])
        names = {"n_asym": "L", "rho0": "rho0", "gmm_init": "EM runs"}
        name = ", ".join(f"{names[n]} = {v:g}" for n, v in key) or "all"
        line = ax.errorbar(k, mean, yerr=spread, capsize=3, marker="none", lw=1.2, label=name)
        colour = line[0].get_color()
        full = np.array([r.get("convergence") == 1.0 for r in rows])
        ax.plot(k[full], mean[full], "o", color=colour, ls="none")
        ax.plot(k[~full], mean[~full], "o", mfc="white", color=colour, ls="none")
    if selection.chosen is not None and selection.rows[selection.chosen].get("heldout_score_mean") is not None:
        row = selection.rows[selection.chosen]
        ax.plot(row.get("n_gaussians", 0), row["heldout_score_mean"], marker="*", color="gold", mec="k", ms=16,
                ls="none", label="chosen", zorder=5)
    ax.plot([], [], "o", mfc="white", color="grey", ls="none", label="not every random start arrives")
    ax.set_xticks(sorted({r["n_gaussians"] for r in selection.rows if "n_gaussians" in r}))
    ax.set_xlabel("K (Gaussians)")
    ax.set_ylabel(f"held-out {selection.score_name}" + (f" [{unit}]" if unit else "") + ", mean (bar: min-max)")
    ax.set_yscale("log")
    ax.set_title("Leave-one-demo-out validation")
    ax.grid(True, alpha=0.3)
    _legend(ax)
    return fig


def heading_figure(model: GuidanceModel, demos: Demonstrations) -> Figure:
    """Track and heading against time, demos vs reproductions (``xyh`` models; paper Fig. 10 I)."""
    if model.n_dims < 3:
        raise ValueError("the heading figure needs a model with a heading state (xyh)")
    fig = _figure(12, 5)
    ax_track, ax_head = fig.subplots(1, 2)
    reps = reproduce(model, demos, horizon=1.5)
    for i, (p, r, t) in enumerate(zip(demos.positions, reps, demos.times)):
        ax_track.plot(p[:, 0], p[:, 1], color=_DEMO_COLOUR, lw=1.8, label="demonstrations" if i == 0 else None)
        ax_track.plot(r[:, 0], r[:, 1], "--", color=_REPRO_COLOUR, lw=1.4, label="reproductions" if i == 0 else None)
        tr = (t[1] - t[0]) * np.arange(len(r))
        ax_head.plot(t, np.degrees(p[:, 2]), color=_DEMO_COLOUR, lw=1.5, label="demonstrations" if i == 0 else None)
        ax_head.plot(tr, np.degrees(r[:, 2]), "--", color=_REPRO_COLOUR, lw=1.2, label="reproductions" if i == 0 else None)
    ax_track.plot(0, 0, marker="*", color="gold", mec="k", ms=14, ls="none", label="target")
    xl, yl = _labels(model)
    ax_track.set(xlabel=xl, ylabel=yl, title="Track")
    ax_track.set_aspect("equal", adjustable="datalim")
    _legend(ax_track)
    ax_head.axhline(0, color="0.5", lw=0.8)
    ax_head.set(xlabel="time [s]", ylabel="heading relative to the target [deg]", title="Heading")
    _legend(ax_head)
    return fig


def comparison_figure(model: GuidanceModel, demos: Demonstrations, *, n_grid: int = 60,
                      zones: NoGoZones | None = None) -> Figure:
    """GMR alone versus GMR + control, side by side (paper Fig. 11 I/II)."""
    fig = _figure(14, 6)
    ax_gmr, ax_cl = fig.subplots(1, 2)
    _draw_field(ax_gmr, model, demos, field="gmr", n_grid=n_grid, reproductions=True, energy=False, zones=zones)
    ax_gmr.set_title(f"GMR alone{_slice_note(model)}")
    _draw_field(ax_cl, model, demos, field="closed-loop", n_grid=n_grid, reproductions=True, energy=False, zones=zones)
    ax_cl.set_title(f"GMR + control (provably convergent){_slice_note(model)}")
    return fig


def overview_figure(model: GuidanceModel, demos: Demonstrations | None = None, *, title: str | None = None,
                    zones: NoGoZones | None = None) -> Figure:
    """One page: field over energy levels, control effort, SEA areas and GMR alone (2 x 2)."""
    fig = _figure(15, 12.5)
    axes = fig.subplots(2, 2)
    _draw_field(axes[0, 0], model, demos, field="closed-loop", n_grid=60, reproductions=demos is not None, zones=zones)
    axes[0, 0].set_title(f"Guidance field GMR + control{_slice_note(model)}")
    _draw_effort(axes[0, 1], model, demos, 100, zones)
    if demos is not None:
        _draw_sea(axes[1, 0], model, demos, zones)
    else:
        axes[1, 0].set_axis_off()
    _draw_field(axes[1, 1], model, demos, field="gmr", n_grid=60, reproductions=demos is not None, energy=False,
                zones=zones)
    axes[1, 1].set_title(f"GMR alone (no convergence guarantee){_slice_note(model)}")
    if title:
        fig.suptitle(title)
    return fig


def figure(kind: str, model: GuidanceModel, demos: Demonstrations | None = None, *,
           zones: NoGoZones | None = None) -> Figure:
    """The figure of one of :data:`FIGURE_KINDS` (with the no-go ``zones`` on its plane pictures)."""
    if kind not in FIGURE_KINDS:
        raise ValueError(f"unknown figure {kind!r}; choose from {', '.join(FIGURE_KINDS)}")
    if kind in NEEDS_DEMOS and demos is None:
        raise ValueError(f"the {kind!r} figure needs demonstrations")
    if kind == "overview":
        return overview_figure(model, demos, zones=zones)
    if kind == "field":
        return field_figure(model, demos, zones=zones)
    if kind == "effort":
        return control_effort_figure(model, demos, zones=zones)
    if demos is None:  # unreachable: checked above (keeps the type checker informed)
        raise ValueError(f"the {kind!r} figure needs demonstrations")
    if kind == "sea":
        return sea_figure(model, demos, zones=zones)
    if kind == "heading":
        return heading_figure(model, demos)
    return comparison_figure(model, demos, zones=zones)


def save_figure(fig: Figure, path: str | os.PathLike[str], *, dpi: int = 120, force: bool = False) -> Path:
    """Write ``fig`` (format from the extension: .png, .svg, .pdf) atomically; refuse to
    overwrite an existing file unless ``force``."""
    p = Path(path)
    if p.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise ValueError(f"{p}: unsupported figure format {p.suffix!r} (use .png, .svg or .pdf)")
    buffer = io.BytesIO()
    fig.savefig(buffer, format=p.suffix.lower()[1:], dpi=dpi)
    return atomic_write(p, buffer.getvalue(), force=force)

