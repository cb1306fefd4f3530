"""The fit options' vocabularies and constraints, written as data (:mod:`clfgmr._checks`), and the rules between them."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields
from types import MappingProxyType
from typing import Any, Literal

from .._checks import Interval, Options
from ..field import SATURATIONS

__all__ = ["CONSTRAINTS", "HessianMode", "HESSIAN_MODES", "AXIS_WEIGHTS", "GMM_SEEDINGS", "SOLVERS", "PAPER", "FAITHFUL",
           "check_combinations"]

HessianMode = Literal["gauss-newton", "exact", "limited-memory", "secant"]
HESSIAN_MODES: tuple[str, ...] = ("gauss-newton", "exact", "limited-memory", "secant")
#: Named loss weightings (a sequence of positive numbers is accepted too).
AXIS_WEIGHTS: tuple[str, ...] = ("uniform", "balanced")
#: Where EM starts: k-means (the paper), or pieces of equal path length / duration of the demos.
GMM_SEEDINGS: tuple[str, ...] = ("kmeans", "phase", "time")
#: Who solves each stage: Ipopt (interior point) or clfgmr's projected Levenberg-Marquardt loop.
SOLVERS: tuple[str, ...] = ("ipopt", "lm")

#: The paper's fit (:meth:`FitOptions.paper`), pinned for benchmarks whatever the defaults
#: become (docs/benchmarks.md, "Candidate defaults").
PAPER: Mapping[str, Any] = MappingProxyType({"rho0": 0.1, "rho0_data": None, "solver": "ipopt", "core_spacing": None,
                                             "control_period": None, "rest_at_target": False})
#: The most faithful fit measured on LASA (:meth:`FitOptions.faithful`): the warped energy, the
#: step's slowdown, a floor on P0, the pre-fit by the loop and three warm starts, on top of the
#: defaults (their control step included); every one of 78 all-demos fits (26 shapes, 3 seeds)
#: brought all random starts home, at a mean SEA 14 % below EM-GMR alone's, and its refits under
#: item 8's changes move less than the one-start preset's (12 shapes: median largest SEA change
#: 11.5 % against 24 %, their paths a median 0.68 mm from the base fit's against 1.49), in about
#: 4x the defaults' fit time (docs/benchmarks.md, "The faithful preset's cost"). Until 2026-12-25 (659ac6e) it had
#: one warm start.
FAITHFUL: Mapping[str, Any] = MappingProxyType({"warp_layers": 3, "control_slowdown": True, "p0_floor": 0.1,
                                                "prefit_solver": "lm", "warm_starts": 3})



CONSTRAINTS: dict[str, tuple[Any, ...]] = {
    "n_gaussians": (Interval(int, 1, None),),
    "n_asym": (Interval(int, 0, None),),
    "gmm_init": (Interval(int, 1, 100),),
    "warm_starts": (Interval(int, 1, 20),),
    "gmm_seeding": (Options(GMM_SEEDINGS),),
    "max_iter": (Interval(int, 1, None),),
    "stall_iter": (Interval(int, 1, None),),
    "subsample": (Interval(int, 1, None), None),
    "subsample_size": (Interval(int, 1, None),),
    "core_spacing": (Interval(float, 0, None, closed="neither"), None),
    "rho0": (Interval(float, 0, 1, closed="neither"),),
    "rho0_data": (Interval(float, 0, 1, closed="neither"), Options(("auto",)), None),
    "tol": (Interval(float, 0, None, closed="neither"),),
    "stall_tol": (Interval(float, 0, None),),
    "proximal_weight": (Interval(float, 0, None, closed="neither"), None),
    "hessian": (Options(HESSIAN_MODES),),
    "solver": (Options(SOLVERS),),
    "prefit_solver": (Options(SOLVERS),),
    "lm_acceleration": (Options(("geodesic",)), None),
    "gn_damping": (Interval(float, 0, None, closed="neither"),),
    "clf_prefit": (bool,),
    "refit_experts": (bool,),
    "rest_at_target": (bool,),
    "rest_radius": (Interval(float, 0, None, closed="neither"), None),
    "random_state": (Interval(int, None, None), None),
    "decay_rate": (Interval(float, 0, None, closed="neither"), Options(("auto",)), None),
    "control_period": (Interval(float, 0, None, closed="neither"), Options(("auto",)), None),
    "control_gain": (Interval(float, 0, None, closed="neither"),),
    "control_slowdown": (bool,),
    "speed_envelope": (Interval(float, 1, None), None),
    "disturbance_margin": (Interval(float, 0, None, closed="neither"), None),
    "margin_radius": (Interval(float, 0, None, closed="neither"),),
    "corridor_offset": (Interval(float, 0, None, closed="neither"), None),
    "rollout_weight": (Interval(float, 0, None, closed="neither"), None),
    "rollout_window": (Interval(float, 0, None, closed="neither"), None),
    "rollout_substeps": (Interval(int, 1, 50),),
    "corridor_time": (Interval(float, 0, None, closed="neither"),),
    "corridor_pull": (Interval(float, 0, None, closed="neither"), None),
    "pull_spacing": (Interval(float, 0, None, closed="neither"), None),
    "pull_saturation": (Options(SATURATIONS),),
    "p0_floor": (Interval(float, 0, 1, closed="left"),),
    "corridor_heading": (Interval(float, 0, math.pi, closed="neither"), None),
    "heading_component": (Interval(int, 0, None), None),
    "warp_layers": (Interval(int, 0, 10),),
    "warp_centres": (Interval(int, 1, 1000),),
    "warp_width": (Interval(float, 0, None, closed="neither"),),
    "warp_lipschitz": (Interval(float, 0, 1, closed="neither"),),
}


def check_combinations(options: Any) -> None:
    """The rules between a :class:`FitOptions`' fields (each field's own values are in
    :data:`CONSTRAINTS`): an option that another makes meaningless, or that needs another, is a
    ValueError naming both, never silently ignored."""
    if options.rho0_data not in (None, "auto") and float(options.rho0_data) > options.rho0:
        raise ValueError(f"rho0_data must be at most rho0 = {options.rho0:g} (the gain on the data is the weaker one), "
                         f"got {options.rho0_data!r}")
    if options.rest_radius is not None and not options.rest_at_target:
        raise ValueError(f"rest_radius={options.rest_radius!r} is the local rest at the target: give it with "
                         "rest_at_target=True (without the rest it would do nothing)")
    if options.solver == "lm" and options.hessian not in ("gauss-newton", "secant"):
        raise ValueError(f"hessian={options.hessian!r} is one of Ipopt's: give solver='ipopt' with it (the "
                         "Levenberg-Marquardt loop, solver='lm', takes 'gauss-newton' or 'secant')")
    if options.solver != "lm" and options.lm_acceleration is not None:
        raise ValueError(f"lm_acceleration={options.lm_acceleration!r} is the Levenberg-Marquardt loop's: give "
                         "solver='lm' with it")
    if options.solver != "lm" and options.hessian == "secant":
        raise ValueError("hessian='secant' is the Levenberg-Marquardt loop's (solver='lm'); Ipopt takes "
                         "'gauss-newton', 'exact' or 'limited-memory'")
    if options.prefit_solver != "ipopt" and not options.clf_prefit:
        raise ValueError(f"prefit_solver={options.prefit_solver!r} solves the CLF pre-fit, which clf_prefit=False "
                         "turns off")
    if options.prefit_solver == "lm" and options.hessian not in ("gauss-newton", "secant"):
        raise ValueError(f"hessian={options.hessian!r} is one of Ipopt's: prefit_solver='lm' takes 'gauss-newton' "
                         "or 'secant'")
    if options.control_period is None and options.control_slowdown:
        raise ValueError("control_slowdown=True slows the guidance for the control step: give control_period "
                         "('auto' or seconds) with it")
    if options.control_period is None and options.control_gain != 4.0:
        raise ValueError(f"control_gain={options.control_gain!r} applies to the control step: give control_period "
                         "('auto' or seconds) with it")
    if not options.warp_layers:
        given = {f.name: getattr(options, f.name) for f in fields(options)
                 if f.name in ("warp_centres", "warp_width", "warp_lipschitz") and getattr(options, f.name) != f.default}
        if given:
            shown = ", ".join(f"{k}={v!r}" for k, v in given.items())
            raise ValueError(f"{shown} shape{'s' if len(given) == 1 else ''} the warp of V: give warp_layers "
                             "(1 or more) with it")
    if options.corridor_heading is not None and (options.corridor_offset is None or options.heading_component is None):
        raise ValueError("corridor_heading needs corridor_offset (its taper and anchors) and heading_component")
    if options.gmm_init > 1 and options.gmm_seeding != "kmeans":
        raise ValueError(f"gmm_init={options.gmm_init} asks for EM runs from as many k-means starts, but gmm_seeding is "
                         f"{options.gmm_seeding!r} (one deterministic start); use gmm_seeding='kmeans' with it")
