"""The flags ``clfgmr fit`` and ``clfgmr sweep`` share (the state, the guidance terms, the fit's
settings, the target and the preprocessing) and the options they make."""

from __future__ import annotations

import argparse
import math
from typing import Any

from ..errors import UsageError
from ..field import SATURATIONS
from ..fit import GMM_SEEDINGS, SOLVERS, FitOptions
from ..vessel import STATE_KINDS, PrepOptions, fit_options_for
from ..vessel.defaults import GUIDANCE_DEFAULTS, OFF
from ._common import numbers, optional

__all__ = ["add_common_arguments", "default_by_state", "fit_options_of", "prep_options_of"]


def add_common_arguments(p: Any) -> None:
    """The flags ``fit`` and ``sweep`` share: the state, the guidance terms, the seed and the
    iteration limit, the weights, the target and the preprocessing."""
    fit_defaults, prep_defaults = FitOptions(), PrepOptions()
    p.add_argument("--state", choices=STATE_KINDS, default="xy",
                   help="xy: east/north; xyh: + heading; polar: distance + heading (default: xy)")
    g = GUIDANCE_DEFAULTS
    p.add_argument("--rest", action=argparse.BooleanOptionalAction, default=None,
                   help="make the learned field rest at the berth, v_gmr(0) = 0, by construction "
                        f"(default: {'on' if g['rest_at_target'] else 'off'})")
    p.add_argument("--rest-radius", default=None, metavar="FRACTION|off",
                   help="rest at the berth by a local correction of the learned field, fading within FRACTION of the "
                        "demos' largest distance from the berth (per axis), instead of the offsets' correction, which "
                        "moves the field along the demos' last stretch; off: the offsets' correction (default: "
                        f"{default_by_state('rest_radius')})")
    p.add_argument("--envelope", default=None, metavar="FACTOR|off",
                   help="bound the speed (and yaw rate) by FACTOR times the demos' largest "
                        f"(default: {g['speed_envelope']:g})")
    p.add_argument("--decay", default=None, metavar="auto|RATE|off",
                   help=f"require dV/dt < -RATE V (1/s); auto: 1 / the longest demo's duration (default: {g['decay_rate']})")
    p.add_argument("--control-period", default=None, metavar="auto|SECONDS|off",
                   help="the fixed step the boat's computer will run the law at (explicit Euler): the decrease then "
                        "also beats what such a step adds to V, so the discrete iteration does not cycle where the "
                        "continuous law barely descends; auto: twice the log's sample period (default: "
                        f"{g.get('control_period') or 'off'})")
    p.add_argument("--control-slowdown", action="store_true", default=None,
                   help="with --control-period: also slow the guidance where one such step, Sontag's correction "
                        "included, would add to V (to second order) as much as it takes off (the sign of dV/dt kept)")
    p.add_argument("--margin", default=None, metavar="M_S|off",
                   help=f"robustness to a current of up to M_S m/s outside ~5 m of the berth (default: {g['disturbance_margin']:g})")
    p.add_argument("--rho0-data", default=None, metavar="RHO|auto|off",
                   help="Sontag's gain on the data, at most rho0: the correction bends the learned field less near "
                        "the demos where it goes down V, and keeps rho0 away from them and where it climbs V; "
                        "auto: rho0 / 10 (default: off, rho0 everywhere)")
    p.add_argument("--corridor", default=None, metavar="METRES|off",
                   help="corrective samples this far beside the demos, returning within --corridor-time "
                        f"(default: {g['corridor_offset']:g}; xy and xyh states)")
    p.add_argument("--corridor-heading", default=None, metavar="DEG|off",
                   help="with a heading state: also corrective samples turned this many degrees off the demos' "
                        "heading, turning back within --corridor-time (default: 20 for an xyh state)")
    p.add_argument("--corridor-time", type=float, default=None, metavar="S",
                   help=f"return time of the corrective samples in s (default: {g['corridor_time']:g})")
    p.add_argument("--pull", default=None, metavar="S|off",
                   help="pull a boat that is off the demonstrated paths back across their course within about S seconds, "
                        "added to the learned field before Sontag's formula (default: "
                        f"{g['corridor_pull']:g}; xy and xyh states)")
    p.add_argument("--pull-saturation", choices=SATURATIONS, default=None,
                   help="how the pull saturates at the demonstrated speed: tanh (default) or its Pade form clamped at 3 "
                        "(rational: the exported C call ~40 %% cheaper; measured, not a default, docs/benchmarks.md)")
    p.add_argument("--p0-floor", type=float, default=None, metavar="EPS",
                   help="smallest eigenvalue of the quadratic part P0 of V (trace d): keeps V from flattening along a "
                        f"direction, which makes the correction stiff there (default: {g['p0_floor']:g}; 0: the paper's)")
    p.add_argument("--warp", type=int, default=None, metavar="LAYERS",
                   help="warp the Lyapunov function, V = W(tau(x)) with tau a learned diffeomorphism fixing the berth "
                        "(LAYERS layers of 16 bumps), so that its level sets follow demos that head away from the berth "
                        f"before they turn back; 0: the WSAQF itself (default: {default_by_state('warp_layers')})")
    p.add_argument("--seed", type=int, default=None,
                   help="random seed of the GMM warm start with --gmm-seeding kmeans, and of the extra --warm-starts "
                        f"(default: {fit_defaults.random_state})")
    p.add_argument("--gmm-seeding", choices=GMM_SEEDINGS, default=None,
                   help="where EM starts: kmeans (random, --seed), or pieces of equal path length (phase) or "
                        f"duration (time) along the demos, deterministic (default: {default_by_state('gmm_seeding')})")
    p.add_argument("--warm-starts", type=int, default=None, metavar="N",
                   help="fit from N GMM warm starts through the cheap stages and finish the one whose closed loop "
                        f"reproduces the demos best (default: {FitOptions().warm_starts})")
    p.add_argument("--solver", choices=SOLVERS, default=None,
                   help="who solves the joint stages: ipopt, or a projected Levenberg-Marquardt loop that only takes "
                        f"steps that lower J (default: {default_by_state('solver')}, with --core; docs/benchmarks.md)")
    p.add_argument("--prefit-solver", choices=SOLVERS, default=None,
                   help="who solves the CLF pre-fit (V alone, the GMR fixed): ipopt, or the Levenberg-Marquardt "
                        f"loop (default: {default_by_state('prefit_solver')}; docs/benchmarks.md, \"Item 8 on LASA\")")
    p.add_argument("--core", default=None, metavar="SPACING|off",
                   help="solve the full-data stage on means of consecutive samples over blocks about SPACING long "
                        "(internal units, where the data span [-1, 1]), each weighted by its count, and the "
                        "subsampled stage on means over coarser blocks; J is reported on every sample; off: every "
                        "sample, and every n-th for the subsampled stage (default: "
                        f"{default_by_state('core_spacing')})")
    p.add_argument("--proximal", default=None, metavar="WEIGHT|off",
                   help="keep the joint fit near where it leaves from (the warm start's GMR and the pre-fitted V): adds "
                        "WEIGHT/2 times the squared step, in the loop's damping metric, to J; a small change of the data "
                        f"then moves the fit less (default: {default_by_state('proximal_weight')})")
    p.add_argument("--max-iter", type=int, default=None,
                   help=f"iteration limit per stage (Ipopt's or the loop's; default: {fit_defaults.max_iter})")
    p.add_argument("--weights", choices=("uniform", "balanced"), default=None,
                   help="loss weights of the state components (default: balanced with a heading, else uniform)")
    p.add_argument("--target", metavar="LAT,LON[,HEADING]", help="target (default: mean of the demos' end points)")
    p.add_argument("--target-xy", metavar="X,Y[,HEADING]", help="target in the log's x/y (or projected) frame")
    p.add_argument("--crs", metavar="EPSG:NNNN", help="projected CRS (default: UTM zone of the data, ETRS89 in Europe)")
    p.add_argument("--dt", type=float, default=None, help="resampling step in s (default: median step of the data)")
    p.add_argument("--window", type=float, default=None,
                   help=f"Savitzky-Golay smoothing window in s (default: {prep_defaults.window_s:g})")
    p.add_argument("--blend", type=float, default=None,
                   help="length in s of the end-point correction (default: 1/4 of each demo, <= 60 s)")


def default_by_state(option: str) -> str:
    """The vessel default of a fit option by state, for a flag's help ("0.005", or "x for xy, y for polar")."""
    def shown(v: Any) -> str:
        return "off" if v is None else f"{v:g}" if isinstance(v, float) else str(v)
    text = {state: shown(getattr(fit_options_for(state), option)) for state in STATE_KINDS}
    if len(set(text.values())) == 1:
        return next(iter(text.values()))
    return ", ".join(f"{v} for {k}" for k, v in text.items())


def _number_or_off(text: str | None, flag: str, what: str, words: tuple[str, ...] = ()) -> float | str | None:
    """A flag's value: None (not given), OFF, one of ``words``, or a number."""
    if text is None or text in (OFF, *words):
        return text
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{flag}: {text!r} is not {what}" + "".join(f", '{w}'" for w in words) + " or 'off'") from None


def fit_options_of(args: argparse.Namespace, state: str) -> FitOptions:
    """The FitOptions of the flags (``fit``'s K, L and rho0 when given; ``sweep`` has none)."""
    k = getattr(args, "gaussians", None)
    return fit_options_for(state, n_gaussians=None if k == "auto" else k, n_asym=getattr(args, "asym", None),
                           rho0=getattr(args, "rho0", None), gmm_init=getattr(args, "gmm_init", None),
                           warm_starts=args.warm_starts, gmm_seeding=args.gmm_seeding,
                           random_state=args.seed, axis_weights=args.weights, rest_at_target=args.rest,
                           rest_radius=_number_or_off(args.rest_radius, "--rest-radius", "a fraction"),
                           warp_layers=args.warp,
                           max_iter=args.max_iter, solver=args.solver, prefit_solver=args.prefit_solver,
                           core_spacing=_number_or_off(args.core, "--core", "a block length"),
                           proximal_weight=_number_or_off(args.proximal, "--proximal", "a weight"),
                           speed_envelope=_number_or_off(args.envelope, "--envelope", "a factor"),
                           decay_rate=_number_or_off(args.decay, "--decay", "a rate in 1/s", ("auto",)),
                           control_period=_number_or_off(args.control_period, "--control-period", "a period in s",
                                                         ("auto",)),
                           control_slowdown=args.control_slowdown,
                           disturbance_margin=_number_or_off(args.margin, "--margin", "a speed in m/s"),
                           corridor_offset=_number_or_off(args.corridor, "--corridor", "a distance in m"),
                           corridor_time=args.corridor_time, corridor_heading=_degrees(args.corridor_heading),
                           corridor_pull=_number_or_off(args.pull, "--pull", "a time in s"), p0_floor=args.p0_floor,
                           pull_saturation=getattr(args, "pull_saturation", None),
                           rho0_data=_number_or_off(args.rho0_data, "--rho0-data", "a gain in (0, 1)", ("auto",)))


def _degrees(text: str | None) -> float | str | None:
    """``--corridor-heading``: degrees on the command line, radians in the options."""
    value = _number_or_off(text, "--corridor-heading", "an angle in degrees")
    if isinstance(value, float):
        if not 0 < value < 180:
            raise UsageError(f"--corridor-heading: {text!r} is not an angle in (0, 180) degrees")
        return math.radians(value)
    return value


def prep_options_of(args: argparse.Namespace) -> PrepOptions:
    target = numbers(args.target, 2, 3, "--target LAT,LON[,HEADING]") if args.target else None
    target_xy = numbers(args.target_xy, 2, 3, "--target-xy X,Y[,HEADING]") if args.target_xy else None
    try:
        return PrepOptions(**optional(state=args.state, dt=args.dt, window_s=args.window, target_latlon=target,
                                      target_xy=target_xy, crs=args.crs, blend_s=args.blend))
    except ValueError as err:
        raise UsageError(str(err)) from err
