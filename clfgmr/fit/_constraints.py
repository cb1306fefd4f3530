"""The fit options' vocabularies and constraints, written as data (:mod:`clfgmr._checks`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Literal

from .._checks import Interval, Options
from ..field import SATURATIONS

__all__ = ["CONSTRAINTS", "HessianMode", "HESSIAN_MODES", "AXIS_WEIGHTS", "GMM_SEEDINGS", "SOLVERS", "PAPER", "FAITHFUL"]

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
#: step's slowdown, a floor on P0 and the pre-fit by the loop, on top of the defaults (their
#: control step included); every one of 78 all-demos fits (26 shapes, 3 seeds) brought all random
#: starts home, at a mean SEA below EM-GMR alone's (docs/benchmarks.md, "Item 8 on LASA"), in
#: 3-4x the defaults' fit time.
FAITHFUL: Mapping[str, Any] = MappingProxyType({"warp_layers": 3, "control_slowdown": True, "p0_floor": 0.1,
                                                "prefit_solver": "lm"})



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
