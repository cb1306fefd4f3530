"""The fit procedure (paper Algorithm 1, with the additions of docs/guide.md), stage by stage."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits  # a dependency of scikit-learn

from .._typing import FloatArray
from ..demos import Demonstrations
from ..errors import FitError, FitWarning, UsageError
from ..gmr import GMMParameters, RegressionGMM, fit_gmm
from ..model import ControlStep, CorridorPull, DisturbanceMargin, FitResult, GuidanceModel, SpeedEnvelope, StageResult, loop_settings
from ..warp import EnergyWarp
from . import _ipopt, _lm, _nlp
from ._core import block_means
from ._corridor import corridor_samples, heading_samples, pull_pieces
from ._layout import Layout
from ._options import FitOptions
from ._progress import FitProgress
from ._warm_start import WarmStart, initial_theta, refit_experts, warm_start
from ._windows import rollout_windows

__all__ = ["fit"]

logger = logging.getLogger("clfgmr.fit")

#: Iteration limit of the CLF pre-fit.
CLF_PREFIT_MAX_ITER = 200


def fit(
    demos: Demonstrations,
    options: FitOptions | None = None,
    *,
    progress: Callable[[FitProgress], None] | None = None,
    **kwargs: Any,
) -> GuidanceModel:
    """Fit a provably convergent guidance model to demonstrations.

    Parameters
    ----------
    demos : Demonstrations
        States relative to the target (target = origin), physical units.
    options : FitOptions, optional
        Hyperparameters; alternatively pass its fields as keywords
        (``fit(demos, n_gaussians=5, n_asym=1, rho0=0.1, random_state=0)``).
    progress : callable, optional
        Called with a :class:`FitProgress` after every Ipopt iteration.

    Returns
    -------
    GuidanceModel
        The fitted model; ``model.fit_result`` is the :class:`FitResult`.

    Raises
    ------
    UsageError
        More Gaussians than the samples support (``n_gaussians * (1 + 2d + d(2d + 1))`` samples
        are needed).
    FitError
        Ipopt failed (``err.status`` holds its status).
    """
    if options is None:
        options = FitOptions(**kwargs)
    elif kwargs:
        raise TypeError("give either options or keyword hyperparameters, not both")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be a Demonstrations, got {type(demos).__name__}")
    # BLAS on one thread: a multi-threaded product sums in an order that depends on the number of
    # threads, and Ipopt's path follows such rounding-level differences to another local minimum;
    # on one thread the same data and options give the same model on any machine (and on 2 cores
    # an iteration was faster: 0.039 s against 0.058 s on the bundled log; docs/benchmarks.md).
    # The limits reach only the libraries loaded when they are set: scikit-learn's OpenMP runtime
    # (k-means, in EM's start and the warp's centres) is loaded by its import, so it is imported
    # first. Imported inside, the first fit of a process ran k-means on every core, whose threads
    # add their partial sums in the order they finish, and the next fit on one: the same warped
    # fit of LASA's Angle ended at J 0.0168832770741 first and 0.0168832770736 after.
    import sklearn.mixture  # noqa: F401  (deferred to the first fit: ~1 s)

    with threadpool_limits(1):
        return _fit(demos, options, progress)


def _solver(options: FitOptions) -> Callable[..., tuple[StageResult, FloatArray]]:
    """The stage solver ``options.solver`` names."""
    return _lm.solve if options.solver == "lm" else _ipopt.solve


def _fit(demos: Demonstrations, options: FitOptions, progress: Callable[[FitProgress], None] | None) -> GuidanceModel:

    per_gaussian = 1 + 2 * demos.n_dims + demos.n_dims * (2 * demos.n_dims + 1)  # prior, mean, covariance of [x, v]
    if demos.n_samples < options.n_gaussians * per_gaussian:
        raise UsageError(f"{demos.n_samples} samples cannot support {options.n_gaussians} Gaussians (each has "
                         f"{per_gaussian} parameters in {demos.n_dims}-D: at most {demos.n_samples // per_gaussian})")
    start = time.perf_counter()
    warm = warm_start(demos, options.n_gaussians, options.random_state, options.gmm_init, options.gmm_seeding)
    xs, vs = warm.x, warm.v
    extra: tuple[FloatArray, FloatArray] | None = None
    if options.corridor_offset is not None:
        comps = options.corridor_components or (0, 1)
        if demos.n_dims < 2 or max(comps) >= demos.n_dims:
            raise ValueError(f"corridor_components {comps!r} need a plane of the {demos.n_dims}-dimensional state")
        cx, cv = corridor_samples(demos, options.corridor_offset, options.corridor_time, comps)
        if options.corridor_heading is not None:
            h = options.heading_component
            if h is None or not 0 <= h < demos.n_dims or h in comps:
                raise ValueError(f"corridor_heading needs a heading_component outside the plane {comps!r} of the "
                                 f"{demos.n_dims}-dimensional state, got {h!r}")
            hx, hv = heading_samples(demos, options.corridor_heading, options.corridor_time, h, comps,
                                     3.0 * options.corridor_offset)
            cx, cv = np.vstack([cx, hx]), np.vstack([cv, hv])
        extra = (cx / warm.scaling.position_scale, cv / warm.scaling.velocity_scale)
        xs, vs = np.vstack([xs, extra[0]]), np.vstack([vs, extra[1]])
    local = options.rest_at_target and options.rest_radius is not None
    layout = Layout(demos.n_dims, options.n_gaussians, options.n_asym, options.rest_at_target and not local,
                    options.p0_floor, options.rest_radius if local else None, *_warp_shape(warm, options))
    weights = _nlp.axis_weights(options, warm.v)
    decay_rate, envelope = _rate_and_envelope(demos, options)
    margin = None
    if options.disturbance_margin is not None:
        comps = options.margin_components or tuple(range(demos.n_dims))
        if max(comps) >= demos.n_dims:
            raise ValueError(f"margin_components {comps!r} name components beyond the {demos.n_dims} dimensions")
        margin = DisturbanceMargin(comps, options.disturbance_margin, options.margin_radius)
    pull = _pull(demos, options)
    control = _control_step(demos, options)
    settings = loop_settings(options.rho0, decay_rate, envelope, warm.scaling, margin, options.gain_on_data, pull,
                             step=control)
    objective = _nlp.objective_function(layout, xs, vs, settings, weights)
    datasets: list[tuple[FloatArray, FloatArray, FloatArray | None]] = [(xs, vs, None)]
    if options.core_spacing is not None:  # the full-data stage on block means (._core), J reported on all samples
        xc, vc, counts = _core_set(demos, warm, extra, spacing=options.core_spacing)
        if xc.shape[0] < xs.shape[0]:
            datasets = [(xc, vc, counts)]
    step = options.subsample if options.subsample is not None else max(1, round(demos.n_samples / options.subsample_size))
    if step > 1 and options.core_spacing is not None:  # block means of `step` sample periods (._core)
        xsub, vsub, csub = _core_set(demos, warm, extra, periods=step)
        datasets.insert(0, (xsub, vsub, csub))
    elif step > 1:
        xsub, vsub = demos.subsample(step).stacked()
        xsub, vsub = xsub / warm.scaling.position_scale, vsub / warm.scaling.velocity_scale
        if extra is not None:  # the same share of corrective samples as in the full data
            xsub, vsub = np.vstack([xsub, extra[0][::step]]), np.vstack([vsub, extra[1][::step]])
        datasets.insert(0, (xsub, vsub, None))
    windows = None
    if options.rollout_weight is not None:
        za, zb, tw = rollout_windows(demos, options.rollout_window, warm.scaling)
        windows = _nlp.Windows(za, zb, tw, float(options.rollout_weight), options.rollout_substeps)

    def joint(i: int, theta: FloatArray, anchor: FloatArray) -> tuple[StageResult, FloatArray]:
        """Joint stage ``i`` from ``theta``; ``anchor``: where the joint stages left from (the
        proximal term's centre)."""
        xd, vd, counts = datasets[i]
        name = "joint" if i == len(datasets) - 1 else "joint_subsampled"
        proximal = None if options.proximal_weight is None else _nlp.Proximal(anchor, float(options.proximal_weight))
        stage = _nlp.Stage(name, xd, vd, options.max_iter, windows=windows, counts=counts, proximal=proximal)
        record, theta = _solver(options)(_nlp.build(layout, stage, theta, settings, weights), options, start, progress)
        return record, _nlp.project(layout, theta)

    def begin(gmm: GMMParameters) -> _Candidate:
        """Experts, the CLF pre-fit and (with several warm starts) the subsampled joint stage."""
        warm_reg = gmm.to_regression()
        j_em = None
        if options.refit_experts:
            j_em = float(objective(initial_theta(layout, warm_reg))[1])
            warm_reg = refit_experts(warm_reg, xs, vs)
        theta = initial_theta(layout, warm_reg)
        j_warm, j_gmr = (float(v) for v in objective(theta))
        logger.info("warm start: J(GMR alone)=%.6g  J(closed loop)=%.6g  (EM gains: %s)", j_gmr, j_warm, j_em)
        records: list[StageResult] = []
        if options.clf_prefit and layout.size > layout.gmr_size:
            xd, vd, counts = datasets[0]
            # with a warp, the WSAQF first (the warp at the identity, the warp block last in the
            # vector), then both from there: started together, Ipopt's pre-fit stalled at a worse V
            # than the WSAQF's own (LASA Leaf_2: J 0.231 against 0.125)
            for part in ([dataclasses.replace(layout, warp_layers=0)] if layout.warp_layers else []) + [layout]:
                stage = _nlp.Stage("clf", xd, vd, CLF_PREFIT_MAX_ITER, free_from=part.gmr_size, counts=counts)
                prefit = _lm.solve if options.prefit_solver == "lm" else _ipopt.solve
                record, clf_part = prefit(_nlp.build(part, stage, theta[: part.size], settings, weights), options,
                                          start, progress)
                records.append(record)
                theta = np.r_[theta[: part.gmr_size], clf_part, theta[part.size:]]
        # the equalities (priors, trace(P0) = d) hold exactly from here on; with rest_at_target the
        # offsets are their projected values (the field is the same: the parametrisation is idempotent)
        theta = _nlp.project(layout, theta)
        j_prefit = float(objective(theta)[0])
        done = 0
        anchor = theta
        if options.warm_starts > 1 and len(datasets) > 1:
            record, theta = joint(0, theta, anchor)
            records.append(record)
            done = 1
        return _Candidate(gmm, warm_reg, theta, records, j_warm, j_gmr, j_prefit, done, anchor)

    if options.warm_starts == 1:
        best = begin(warm.gmm)
    else:  # several warm starts, each through the cheap stages; the closed loop that reproduces best goes on
        candidates = [begin(warm.gmm)] + [begin(fit_gmm(warm.x, warm.v, options.n_gaussians, seed, options.gmm_init))
                                          for seed in _seeds(options.random_state, options.warm_starts - 1)]
        for c in candidates:
            c.score = _reproduction_error(_model(layout, c.theta, warm, c.warm_reg, options, None, decay_rate,
                                                 envelope, margin, pull, control), demos)
        kept = int(np.argmin([c.score for c in candidates]))  # the first of equal ones
        best = candidates[kept]
        logger.info("warm starts: reproduction errors %s, kept %d", [c.score for c in candidates], kept)
        warm = WarmStart(warm.scaling, warm.x, warm.v, best.gmm)
    warm_reg, theta, records = best.warm_reg, best.theta, best.records
    j_warm, j_gmr, j_prefit = best.j_warm, best.j_gmr, best.j_prefit
    for i in range(best.stages_done, len(datasets)):
        record, theta = joint(i, theta, best.anchor)
        records.append(record)

    j_final = float(objective(theta)[0])
    status = records[-1].status
    iterations = sum(r.iterations for r in records)
    result = FitResult(
        success=status in _ipopt.SUCCESS,
        status=status,
        message=_ipopt.MESSAGES.get(status, status),
        iterations=iterations,
        objective_gmr=j_gmr,
        objective_warm_start=j_warm,
        objective_after_clf_prefit=j_prefit,
        objective=j_final,
        wall_time=time.perf_counter() - start,
        stages=tuple(records),
    )
    if not np.all(np.isfinite(theta)):
        raise FitError(f"the fit produced non-finite parameters (Ipopt status {status})", status, result)
    if status not in _ipopt.SUCCESS:
        if status in _ipopt.LIMIT and j_final < j_warm:
            warnings.warn(
                f"{'the Levenberg-Marquardt loop' if status.startswith('LM_') else 'Ipopt'} stopped at its limit "
                f"({status}) after {iterations} iterations; "
                f"J improved from {j_warm:.4g} to {j_final:.4g} and the model is returned",
                FitWarning,
                stacklevel=2,
            )
        else:
            raise FitError(f"{'the Levenberg-Marquardt loop' if status.startswith('LM_') else 'Ipopt'} failed: {status} "
                           f"({_ipopt.MESSAGES.get(status, 'see Ipopt documentation')})",
                           status, result)
    model = _model(layout, theta, warm, warm_reg, options, result, decay_rate, envelope, margin, pull, control)
    x_all, _ = demos.stacked()
    box = {"lo": [float(v) for v in x_all.min(axis=0)], "hi": [float(v) for v in x_all.max(axis=0)]}
    return dataclasses.replace(model, metadata={**dict(model.metadata), "data_box": box})


def _warp_shape(warm: WarmStart, options: FitOptions) -> tuple[int, tuple[tuple[float, ...], ...], float, float]:
    """The warp's layers, centres, width and Lipschitz limit for the :class:`Layout`: ``warp_centres`` k-means
    centres (seeded ``random_state``) of the demonstrations' internal positions (fewer if there are
    fewer distinct samples)."""
    if not options.warp_layers:
        return 0, (), options.warp_width, options.warp_lipschitz
    from sklearn.cluster import KMeans  # heavy import, deferred: only warped fits need it

    x = np.unique(np.asarray(warm.x, dtype=float), axis=0)
    n = min(options.warp_centres, x.shape[0])
    centres = KMeans(n, n_init=4, random_state=options.random_state).fit(x).cluster_centers_
    return (options.warp_layers, tuple(tuple(float(v) for v in c) for c in centres), float(options.warp_width),
            float(options.warp_lipschitz))


def _core_set(demos: Demonstrations, warm: WarmStart, extra: tuple[FloatArray, FloatArray] | None,
              spacing: float | None = None, periods: int | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Block means and counts of the demonstrations in internal units (:func:`._core.block_means`),
    followed by the corrective samples ``extra``, each of count 1 (all of them: their share of J
    is the full data's)."""
    scaling = warm.scaling
    xc, vc, counts = block_means([p / scaling.position_scale for p in demos.positions],
                                 [v / scaling.velocity_scale for v in demos.velocities],
                                 [t * scaling.time_scale for t in demos.times], spacing, periods=periods)
    if extra is not None:
        xc, vc, counts = np.vstack([xc, extra[0]]), np.vstack([vc, extra[1]]), np.r_[counts, np.ones(len(extra[0]))]
    return xc, vc, counts


@dataclasses.dataclass(eq=False)
class _Candidate:
    """One warm start after the cheap stages."""

    gmm: GMMParameters
    warm_reg: RegressionGMM
    theta: FloatArray
    records: list[StageResult]
    j_warm: float
    j_gmr: float
    j_prefit: float
    stages_done: int
    anchor: FloatArray  # the parameters the joint stages leave from (after the CLF pre-fit)
    score: float = math.inf


def _seeds(seed: int | None, n: int) -> list[int]:
    """The seeds of the extra warm starts: ``seed + 1, ..., seed + n`` (a random draw without a seed)."""
    base = int(np.random.default_rng().integers(0, 2**31 - n)) if seed is None else seed
    return [base + i for i in range(1, n + 1)]


def _reproduction_error(model: GuidanceModel, demos: Demonstrations) -> float:
    """Mean squared distance (internal units) between each demonstration and the closed loop's
    RK4 rollout from its start at its dt, sample by sample: a trajectory criterion."""
    scale = np.asarray(model.scaling.position_scale, dtype=float)
    errors = []
    with np.errstate(all="ignore"):
        for p, t in zip(demos.positions, demos.times):
            path = model.rollout(p[0], float(t[1] - t[0]), len(p) - 1)
            e = float(np.mean(np.sum(((path - p) / scale) ** 2, axis=1)))
            errors.append(e if math.isfinite(e) else math.inf)
    return float(np.mean(errors))


def _rate_and_envelope(demos: Demonstrations, options: FitOptions) -> tuple[float | None, SpeedEnvelope | None]:
    """The decay rate (1/s) and the speed envelope (physical) that ``options`` ask for."""
    decay: float | None = None
    if options.decay_rate == "auto":
        decay = 1.0 / max(float(t[-1] - t[0]) for t in demos.times)
    elif options.decay_rate is not None:
        decay = float(options.decay_rate)
    envelope = None
    if options.speed_envelope is not None:
        groups = options.speed_groups or (tuple(range(demos.n_dims)),)
        if max(i for g in groups for i in g) >= demos.n_dims:
            raise ValueError(f"speed_groups {groups!r} name components beyond the {demos.n_dims} dimensions")
        _, v = demos.stacked()
        limits = [options.speed_envelope * float(np.max(np.linalg.norm(v[:, list(g)], axis=1))) for g in groups]
        envelope = SpeedEnvelope(groups, tuple(max(lim, 1e-12) for lim in limits))
    return decay, envelope


def _control_step(demos: Demonstrations, options: FitOptions) -> ControlStep | None:
    """The :class:`ControlStep` of ``control_period`` (``"auto"``: twice the shortest sample
    period of the demonstrations, the random-start check's step)."""
    if options.control_period is None:
        return None
    if options.control_period == "auto":
        period = 2.0 * demos.shortest_period()
    else:
        period = float(options.control_period)
    return ControlStep(period, options.control_gain, options.control_slowdown)


#: The most pieces a corridor pull may have (the bundled log has 100; each costs an exponential
#: and a tanh at every evaluation of the field, ~50 ns in the generated C).
MAX_PULL_PIECES = 1000


def _pull(demos: Demonstrations, options: FitOptions) -> CorridorPull | None:
    """The corridor pull of the options (None without ``corridor_pull``): pieces every
    ``pull_spacing`` along the demos (default: the median speed times the return time, the
    distance a boat covers while it returns), capped at the demonstrated speed there."""
    if options.corridor_pull is None:
        return None
    comps = options.corridor_components or (0, 1)
    if demos.n_dims < 2 or max(comps) >= demos.n_dims:
        raise ValueError(f"corridor_components {comps!r} need a plane of the {demos.n_dims}-dimensional state")
    spacing = options.pull_spacing
    if spacing is None:
        _, v = demos.stacked()
        spacing = float(np.median(np.linalg.norm(v[:, list(comps)], axis=1))) * options.corridor_pull
        if not spacing > 0:
            raise ValueError("corridor_pull needs demonstrations that move in the plane of corridor_components")
    points, normals, speeds = pull_pieces(demos, comps, spacing)
    if not points:
        raise ValueError("corridor_pull: the demonstrations do not move in the plane of corridor_components")
    if len(points) > MAX_PULL_PIECES:  # every piece is evaluated at every call of the field
        raise ValueError(f"corridor_pull: pieces every {spacing:.3g} units give {len(points)} pieces, more than "
                         f"{MAX_PULL_PIECES}; give a longer corridor_pull (return time) or pull_spacing")
    return CorridorPull(comps, points, normals, tuple(max(s, 1e-12) for s in speeds), spacing, options.corridor_pull,
                        options.margin_radius, options.pull_saturation)


def _model(layout: Layout, theta: FloatArray, warm: WarmStart, warm_reg: RegressionGMM, options: FitOptions,
           result: FitResult | None, decay_rate: float | None, envelope: SpeedEnvelope | None,
           margin: DisturbanceMargin | None, pull: CorridorPull | None = None,
           step: ControlStep | None = None) -> GuidanceModel:
    """The model of the decision vector ``theta`` (internal units); the conditional covariances,
    which the field does not depend on, are the warm start's."""
    p = layout.unpack(theta)
    reg = RegressionGMM(
        priors=p["priors"] / p["priors"].sum(),
        mu_x=p["mu_x"],
        precision_chol=p["precision_chol"],
        gains=p["gains"],
        offsets=p["offsets"],
        conditional_cov=warm_reg.conditional_cov,
    )
    r0 = p["p0_chol"]
    p_asym = np.array([r @ r.T for r in p["p_chol"]]).reshape(layout.n_asym, layout.n_dims, layout.n_dims)
    return GuidanceModel(reg.to_joint(), layout.p0(r0), p_asym, p["mu_asym"], warm.scaling, options.rho0,
                         {"fit_options": options.provenance()}, result, decay_rate=decay_rate, envelope=envelope,
                         margin=margin, rest_at_target=layout.rest_at_target, rest_radius=layout.rest_radius,
                         rho0_data=options.gain_on_data, pull=pull, control_step=step, warp=_energy_warp(layout, theta))


def _energy_warp(layout: Layout, theta: FloatArray) -> EnergyWarp | None:
    """The model's warp of the decision vector ``theta`` (None without one)."""
    if not layout.warp_layers:
        return None
    return EnergyWarp(np.array(layout.warp_centres), layout.warp_width, layout.warp_coefficients(theta))
