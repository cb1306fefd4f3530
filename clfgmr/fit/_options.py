"""Fit options (validated on construction) and the progress record of :func:`clfgmr.fit`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from .._checks import Options, index_groups, indices, validate, validate_fields
from ..warp import LIPSCHITZ
from ._constraints import AXIS_WEIGHTS, FAITHFUL, GMM_SEEDINGS, HESSIAN_MODES, PAPER, SOLVERS, HessianMode, check_combinations
from ._constraints import CONSTRAINTS as _CONSTRAINTS
from ._ipopt_options import check_ipopt_options

__all__ = ["FitOptions", "HessianMode", "HESSIAN_MODES", "AXIS_WEIGHTS", "GMM_SEEDINGS", "SOLVERS", "PAPER", "FAITHFUL"]


@dataclass(frozen=True)
class FitOptions:
    """Hyperparameters of :func:`fit` (validated on construction).

    The defaults are the library's measured best on LASA (docs/benchmarks.md, "The defaults of
    ``fit()``"): ``rho0=0.2`` with a tenth of it on the data, the rest at the target, the control
    step of the data's rate, a core set and the Levenberg-Marquardt loop. :meth:`paper` (and
    :data:`PAPER`) is the paper's fit: Ipopt on every sample, ``rho0=0.1`` everywhere, no rest
    constraint, no control step. :meth:`faithful` (and :data:`FAITHFUL`) adds the warped energy,
    the step's slowdown, a floor on P0, the pre-fit by the loop and three warm starts to the
    defaults: the most faithful and steadiest fit measured on LASA, at about 4x the fit time.
    The vessel states set their own (:mod:`clfgmr.vessel.defaults`).

    Parameters
    ----------
    n_gaussians : int
        K, the number of Gaussians (paper: 5 in 2-D, 12 in 3-D).
    n_asym : int
        L, the number of asymmetric quadratic terms in V (0 gives a pure quadratic).
    rho0 : float
        Sontag's gain rho_0 in (0, 1): larger forces convergence harder at the cost of fidelity
        (default 0.2; the paper's 0.1).
    rho0_data : float, "auto" or None
        Sontag's gain on the data, in ``(0, rho0]``: the gain becomes ``rho0 - (rho0 -
        rho0_data) psi(x) w(x)`` with ``psi`` in [0, 1] the coverage of the GMR's Gaussians
        (:func:`clfgmr.gmr.coverage`; 1 at a centre, 0.01 at three standard deviations from
        all) and ``w`` in [0, 1] the :func:`clfgmr.field.descent_weight` of the GMR (1 where it
        goes down V, towards 0 where it climbs V), so the correction bends the GMR less where it
        is the demonstrations' field and descends, and keeps ``rho0`` away from the data, where
        the GMR extrapolates, and where it climbs V, where Sontag's term decides the motion (with
        the weak gain there the closed loop crept: LASA's Leaf_1). Any positive gain keeps
        ``dV/dt < 0``. ``"auto"``: ``rho0 / 10`` (:attr:`gain_on_data`; the ratio every LASA
        measurement used; default). None: ``rho0`` everywhere, the paper's. On LASA
        (docs/benchmarks.md, "Sontag's gain on the data") ``rho0=0.3, rho0_data=0.03`` halved the
        mean SEA; with the core set, the loop and the control step as well it is the best
        configuration measured without rollout windows ("Candidate defaults").
    max_iter : int
        Ipopt iteration limit of each joint stage (the CLF pre-fit has its own limit of 200).
    tol : float
        Ipopt's convergence tolerance.
    stall_tol, stall_iter : float, int
        Stop a stage when the lowest J improved by less than ``stall_tol`` (relative) over the
        last ``stall_iter`` iterations; checked only after ``3 * stall_iter`` iterations of each
        stage, since the first interior-point iterations seldom lower J (a burn-in of only
        ``stall_iter`` in the full-data stage made the 3-D benchmark stop at J 0.059 instead of
        0.027). J is measured at the iterate projected onto the equality constraints.
        ``stall_tol=0`` disables the rule.
    hessian : {"gauss-newton", "exact", "limited-memory", "secant"}
        The curvature model. Ipopt: Gauss-Newton ``J_r^T J_r / N`` with Levenberg-Marquardt
        damping (default; see docs/benchmarks.md for why), CasADi's exact Hessian of J, or
        L-BFGS. The Levenberg-Marquardt loop (``solver="lm"``): Gauss-Newton (default) or
        ``"secant"``, Gauss-Newton plus a structured secant of the residuals' curvature
        (NL2SOL's; :mod:`clfgmr.fit._lm`), for fits the Gauss-Newton model leaves crawling:
        on LASA 2.4x faster for 5 % more SEA; on the port logs refits of slightly perturbed data
        ended further apart than with Gauss-Newton, so it is no default (docs/benchmarks.md, "A
        secant for the Levenberg-Marquardt loop").
    gn_damping : float
        Relative Levenberg-Marquardt damping of the Gauss-Newton Hessian (> 0).
    solver : {"ipopt", "lm"}
        Who solves the joint stages: Ipopt (the paper's) or a projected Levenberg-Marquardt loop (default) on
        the same Gauss-Newton matrix (:mod:`clfgmr.fit._lm`: steps in the tangent space of the
        scale constraint, projected onto the equalities and clipped to the bounds; same stall
        rule; ``gn_damping`` does not apply there, ``hessian`` is ``"gauss-newton"`` or
        ``"secant"``). The CLF pre-fit is ``prefit_solver``'s
        (Ipopt by default: the loop stopped there at J 0.044 against Ipopt's 0.030 on the bundled log).
        Measured in docs/benchmarks.md ("A Levenberg-Marquardt loop"): faster and steadier on
        one port model, slower and worse on another alone; with ``core_spacing`` it is the
        vessel default for every state ("A core set and the Levenberg-Marquardt loop") and, with
        the other defaults, ``fit()``'s. Ipopt's own Hessians (``"exact"``, ``"limited-memory"``)
        need ``solver="ipopt"``.
    prefit_solver : {"ipopt", "lm"}
        Who solves the CLF pre-fit (V's parameters with the GMR fixed; with a warp, both of its
        parts): Ipopt (default) or the Levenberg-Marquardt loop, whatever ``solver`` is. Ipopt's
        path there is erratic (J jumping by orders of magnitude between iterations) and the
        pre-fit returns the lowest iterate at its stall, so a change of the data by 0.01 mm can
        start the joint stages in another basin; the loop only takes steps that lower J
        (docs/benchmarks.md, "Item 8 on LASA"; refused with ``clf_prefit=False``).
    lm_acceleration : None or "geodesic"
        With ``solver="lm"``: ``"geodesic"`` adds Transtrum and Sethna's geodesic acceleration to
        each step (the second-order path along a curved valley, from two more residual
        evaluations per iteration; :mod:`clfgmr.fit._lm`). None (default): the plain
        Levenberg-Marquardt step. Measured in docs/benchmarks.md ("Geodesic acceleration").
    proximal_weight : float or None
        Add ``(w/2) sum_i D_i (theta_i - theta0_i)^2`` to each joint stage's objective: ``theta0``
        the parameters after the CLF pre-fit, ``D`` the diagonal of the stage's Gauss-Newton matrix
        there (docs/guide.md, "The fit"), so that a small change of the data no longer picks another
        of several near-equal minima. Stage records report J plus the term, ``FitResult.objective``
        J. None (default): none; 0.01 for the vessel's planar states.
    clf_prefit : bool
        Fit the Lyapunov function first with the GMR fixed (recommended).
    refit_experts : bool
        Replace the GMM's conditional-mean gains by least-squares gains for the same gating
        before the fit (closed form; lowers the warm-start J of GMR alone).
    rest_at_target : bool
        Make the GMR field vanish at the target, ``v_gmr(0) = 0``, by construction: the offsets
        enter the field through their minimum-norm correction for the gating at the target
        (see :class:`clfgmr.fit.Layout`), so the guidance rests at the berth, ``f(0) = 0``, and
        is continuous there (``|f(x)| <= c |x|``) for any parameters; the Gauss-Newton Hessian
        sees the correction. The demonstrations end at rest there; without it GMR usually keeps
        a residual velocity at the target that Sontag's term must cancel, which makes the closed
        loop discontinuous at the target and the final approach slow and step-dependent (LASA
        Sharpc, split protocol: without it the candidate defaults orbited 1.3 mm from the target
        at 27 mm/s in RK4 at the check's step, 0.7 % of random starts home; with it 100 %).
        Default True (the paper's: False).
    rest_radius : float or None
        With ``rest_at_target``, rest by a local correction instead of the offsets': the field
        starts from ``v_gmr(x) - exp(-|x|^2 / (2 r^2)) v_gmr(0)`` (:func:`clfgmr.field.local_rest`;
        ``r`` internal: the demos' largest |position| per axis is 1), 0 at the target and the GMR
        a few radii away, with the rest's guarantees for any parameters; the offsets' correction
        moves the field along the demos' last stretch. Refused without ``rest_at_target``. None
        (default): the offsets' (measured, not a default: docs/benchmarks.md, "The local rest").
    warp_layers : int
        Warp the energy: ``V = W(tau(x))`` with ``W`` the WSAQF and ``tau`` a diffeomorphism that
        fixes the target, ``warp_layers`` layers of ``warp_centres`` Gaussian bumps of width
        ``warp_width`` (internal units) at k-means centres of the data (:mod:`clfgmr.warp`), fitted
        with the rest. The level sets of ``W`` are bent ellipsoids that a demonstration heading away
        from the target before it turns back must climb, and the closed loop, which descends V,
        cuts such turns; ``tau`` lets them follow the demonstrations. Every guarantee holds for any
        coefficients (each layer's Lipschitz bound stays below ``warp_lipschitz`` by the parametrisation). The
        pre-fit fits ``W`` first, then the warp from there. 0 (default): ``V = W``, the paper's.
        Measured, not a default (docs/benchmarks.md, "The warped energy in the library"): 3 layers
        took LASA's mean SEA over three seeds from 253 to 187 mm² (EM-GMR alone: 177) in ~1.75x
        the fit time and ~4.5x the exported C's cost; on the port logs, whose demos do not climb
        V, it did not help. With ``control_slowdown=True`` and ``p0_floor=0.1`` every one of 78
        LASA fits (26 shapes, 3 seeds) brought all random starts home, at 175.5 mm² against EM-GMR
        alone's 176.7 (docs/benchmarks.md, "The step's slowdown"), and with ``prefit_solver="lm"``
        too at 170.6 (:meth:`FitOptions.faithful`).
    warp_centres : int
        ``J``, bumps per layer (default 16).
    warp_width : float
        The bumps' width ``s``, internal units (default 0.3).
    warp_lipschitz : float
        The bound in (0, 1) that the parametrisation keeps each layer's Lipschitz constant below
        (default 0.9, :data:`clfgmr.warp.LIPSCHITZ`). ``tau`` can then shrink distances to the
        target by at most ``(1 - warp_lipschitz)`` per layer, so ``V >= lambda_min(P_0)
        (1 - warp_lipschitz)^(2 n) |x|^2``: a smaller bound keeps V from being nearly flat, and the
        closed loop from creeping, far from the target. These three shape the warp only: given
        away from their defaults without ``warp_layers``, they are refused (a ValueError).
    subsample : int or None
        Solve first on every ``subsample``-th sample of each demo (with ``core_spacing``: on block
        means of ``subsample`` sample periods), then refine on all data (1 = off). ``None``
        (default) picks the step that leaves about ``subsample_size`` samples: consecutive samples
        of a demonstration are nearly identical, so the bulk of the iterations runs 10x cheaper and
        the full-data stage only polishes (see docs/benchmarks.md).
    subsample_size : int
        About how many samples the automatic subsample keeps (default 300).
    core_spacing : float or None
        Solve the full-data stage on block means of consecutive samples, cut every ``m`` sample
        periods with ``m`` the whole number nearest to ``core_spacing`` over the median speed
        (so a block is about ``core_spacing`` long, internal units, where the data span
        ``[-1, 1]``), each weighted by its number of samples: the same least-squares J up to a constant and
        a term of the block's length (:mod:`clfgmr.fit._core`), on fewer rows. J is still
        reported on every sample. With a core set the subsampled stage (``subsample``) fits
        block means too, of blocks ``subsample`` sample periods long, rather than every
        ``subsample``-th sample: each row then averages its block's noise, and dropping a sample or
        moving the target by a centimetre changes its rows by as little, where a subsample keeps
        other samples (on the port logs, with the vessel defaults, the largest change of a demo's
        SEA under such perturbations went from 10-356 % to at most 15 %; docs/benchmarks.md).
        None: every sample (the paper's). Default 0.005 (4-6 m on the port logs).
    decay_rate : None, "auto" or float
        Ask Sontag's switch for an exponential rate, ``dV/dt < -lambda V`` (1/s): ``"auto"``
        takes ``lambda = 1 / T`` with ``T`` the longest demonstration's duration (a decrease the
        demonstrations themselves exceed: they bring V to 0 within ``T``). None (default): the
        sign only, ``dV/dt < 0``.
    control_period, control_gain : None, "auto" or float; float
        The fixed step (seconds) the law will be run at, explicit Euler (a controller's sample
        period): Sontag's switch then also asks for ``control_gain`` times the second-order growth
        of V over one such step along the nominal field (:class:`clfgmr.ControlStep`), so that
        the discrete iteration goes down V where the continuous one barely does (a field that
        circles the target cycled there at a fixed step although ``dV/dt < 0``; docs/benchmarks.md,
        "A fit that knows its step"). ``"auto"``: twice the demonstrations' shortest sample period
        (the step of :func:`clfgmr.metrics.convergence_from_random_starts`; default). None: no such
        term (the paper's; the vessel states' default). ``dV/dt`` only gets more negative with it.
    control_slowdown : bool
        With the control step, also slow the guidance by ``s_h = 1 / (1 + r)``, ``r = (h / 2)
        c(x, f) / (-grad V . f)`` with ``c`` the second-order growth of V along the guidance ``f``
        itself (:meth:`clfgmr.field.StepGuard.slowdown`): where Sontag's correction, which the term
        above does not see, makes one step cross a narrow valley of V (a 2-cycle of explicit Euler
        on LASA's WShape with a warped V), the step is shortened until its second-order growth is
        below its decrease. ``s_h`` in (0, 1] keeps the sign of ``dV/dt``. Default False.
    speed_envelope : float or None
        Bound the guidance's speed by ``speed_envelope`` times the demonstrations' largest
        speed, per group of components (``speed_groups``), with a smooth positive factor that
        keeps the sign of ``dV/dt`` (see :class:`clfgmr.SpeedEnvelope`). None (default): no bound.
    speed_groups : sequence of sequences of int, or None
        The component groups of the envelope (e.g. ``((0, 1), (2,))`` for the east/north speed
        and the yaw rate of an ``xyh`` state); None: one group of all components.
    disturbance_margin : float or None
        Robustness to a current: V decreases as if the guidance had to beat a disturbance of this
        speed (units/s) on ``margin_components``, fading within ``margin_radius`` of the target
        (see :class:`clfgmr.DisturbanceMargin`), so a current up to about that speed cannot stop
        the approach outside that radius. None (default): no margin.
    margin_components : sequence of int or None
        Where the disturbance acts (None: every component).
    margin_radius : float
        Radius (units of those components) within which the margin fades (default 5).
    corridor_offset : float or None
        Add corrective samples this far (units of ``corridor_components``) to either side of
        each demonstration whose velocity returns toward the path within about
        ``corridor_time`` seconds (see :mod:`clfgmr.fit._corridor`). None (default): none.
    corridor_components : pair of int or None
        The plane of the corrective displacement (None: the first two components).
    corridor_time : float
        The return time constant of the corrective samples, seconds (default 20).
    corridor_heading : float or None
        With ``corridor_offset``: also add corrective samples turned by this angle (radians, in
        (0, pi)) to
        either side of the demonstrated heading, whose heading rate turns back within about
        ``corridor_time`` (on ``heading_component``). None (default): none.
    heading_component : int or None
        The heading component of the state (for ``corridor_heading``).
    corridor_pull : float or None
        Add a pull back to the demonstrated corridor to the GMR before Sontag's formula: across
        the course of the nearest pieces of the demonstrations (in the plane of
        ``corridor_components``) at the rate ``1 / corridor_pull`` (seconds), at most the
        demonstrated speed there, fading within ``margin_radius`` of the target (see
        :class:`clfgmr.CorridorPull`). It is fixed by the data, not fitted; the decrease of V
        does not depend on it. None (default): none.
    pull_spacing : float or None
        The pull's pieces are this far apart along each demonstration and blend over this length
        (units of the components); None: the demonstrations' median speed times ``corridor_pull``.
        At most 1000 pieces (each is evaluated at every call of the field).
    pull_saturation : "tanh" or "rational"
        The pull's saturating function ``s`` (:class:`clfgmr.CorridorPull`): ``"tanh"`` (default)
        or ``"rational"``, ``tanh``'s Pade form clamped at 3, which makes a vessel model's C call
        ~40 % cheaper (the rollouts of ``evaluate`` hardly) but moved the port benchmark's item 8
        on the held-out basin (docs/benchmarks.md, "The pull's saturation"; measured, not a default).
    p0_floor : float
        The quadratic part of V is ``P_0 = eps I + (1 - eps) R_0 R_0^T`` with trace ``d`` (internal
        units), so its eigenvalues are at least ``eps`` (in [0, 1)). Without a floor (0, the
        paper's) the fit can flatten V along a direction (eigenvalues 0.005 against 2 were seen),
        where Sontag's correction then turns sharply and fixed-step rollouts chatter.
    rollout_weight : float or None
        Add short rollouts to J: from anchors along each demonstration, ``rollout_substeps``
        explicit Euler steps of the closed loop over ``rollout_window`` seconds, scored by their
        mean-velocity error to the demonstration's point at the window's end, with this weight
        (relative to the velocity samples). A fit of trajectories, not only of velocities at
        the samples (see ``fit/_windows.py``). None (default): off. The stages minimise J with
        the windows; the J the fit reports (``FitResult.objective``) stays the velocity J.
    rollout_window : float or None
        The window in seconds (None: 5 % of the shortest demonstration's duration).
    rollout_substeps : int
        Euler steps per window (default 4).
    axis_weights : "uniform", "balanced" or sequence of float
        Weights ``w_i`` of the state components in ``J = 1/(2N) sum_i w_i sum (v_i - f_i)^2``
        (internal units). ``"uniform"`` (default) is the paper's J. ``"balanced"`` sets
        ``w_i = 1 / mean(v_i^2)`` (normalised to mean 1), so that every component counts the
        same: use it when one component's velocity is much larger or noisier than the others in
        internal units (a vessel's yaw rate next to its slow position change). Loss weights do
        not touch the field's structure: the convergence guarantee is unaffected.
    random_state : int or None
        Seed of the GMM warm start.
    gmm_init : int
        EM runs of the GMM warm start (from as many k-means initialisations); the one of highest
        likelihood is kept (default 1, the paper's warm start).
    gmm_seeding : {"kmeans", "phase", "time"}
        Where EM starts: ``"kmeans"`` (default, the paper's; ``gmm_init`` runs from as many
        k-means initialisations of seed ``random_state``), or a deterministic mixture along the
        demonstrations, Gaussian k over the k-th of K pieces of equal path length (``"phase"``)
        or equal duration (``"time"``) of every demo (see :func:`clfgmr.fit.phase_mixture`):
        then neither the seed nor ``gmm_init`` changes the result.
    warm_starts : int
        Fit from this many GMM warm starts (seeds ``random_state``, ``random_state + 1``, ...)
        through the CLF pre-fit and the subsampled joint stage, and finish on all data from the
        one whose closed loop reproduces the demonstrations best (mean squared distance of RK4
        rollouts from each demo's start, internal units). Default 1: one warm start. With a
        deterministic ``gmm_seeding`` the first is that start and the others are k-means starts
        of seeds ``random_state + 1``, ... (the first of equal scores is kept).
    ipopt_options : mapping
        Extra Ipopt options (names without the ``ipopt.`` prefix). Unknown names are rejected.
    """

    n_gaussians: int = 5
    n_asym: int = 1
    rho0: float = 0.2
    rho0_data: float | str | None = "auto"
    max_iter: int = 1000
    tol: float = 1e-8
    stall_tol: float = 1e-3
    stall_iter: int = 20
    hessian: HessianMode = "gauss-newton"
    solver: str = "lm"
    prefit_solver: str = "ipopt"
    lm_acceleration: str | None = None
    proximal_weight: float | None = None
    gn_damping: float = 1e-2
    clf_prefit: bool = True
    refit_experts: bool = True
    rest_at_target: bool = True
    rest_radius: float | None = None
    p0_floor: float = 0.0
    warp_layers: int = 0
    warp_centres: int = 16
    warp_width: float = 0.3
    warp_lipschitz: float = LIPSCHITZ
    subsample: int | None = None
    subsample_size: int = 300
    core_spacing: float | None = 0.005
    decay_rate: float | str | None = None
    control_period: float | str | None = "auto"
    control_slowdown: bool = False
    control_gain: float = 4.0
    speed_envelope: float | None = None
    speed_groups: tuple[tuple[int, ...], ...] | None = None
    disturbance_margin: float | None = None
    margin_components: tuple[int, ...] | None = None
    margin_radius: float = 5.0
    corridor_offset: float | None = None
    corridor_components: tuple[int, ...] | None = None
    corridor_time: float = 20.0
    corridor_heading: float | None = None
    corridor_pull: float | None = None
    pull_spacing: float | None = None
    pull_saturation: str = "tanh"
    heading_component: int | None = None
    rollout_weight: float | None = None
    rollout_window: float | None = None
    rollout_substeps: int = 4
    axis_weights: str | tuple[float, ...] = "uniform"
    random_state: int | None = 0
    gmm_init: int = 1
    gmm_seeding: str = "kmeans"
    warm_starts: int = 1
    ipopt_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.axis_weights, str):
            validate("axis_weights", self.axis_weights, Options(AXIS_WEIGHTS))
        else:
            try:
                weights = tuple(float(w) for w in self.axis_weights)
            except (TypeError, ValueError) as err:
                raise ValueError(f"axis_weights must be 'uniform', 'balanced' or numbers, got {self.axis_weights!r}") from err
            if not weights or not all(math.isfinite(w) and w > 0 for w in weights):
                raise ValueError(f"axis weights must be finite and > 0, got {self.axis_weights!r}")
            object.__setattr__(self, "axis_weights", weights)
        validate_fields(self, _CONSTRAINTS)
        check_combinations(self)
        if self.speed_groups is not None:
            object.__setattr__(self, "speed_groups", index_groups("speed_groups", self.speed_groups))
        if self.margin_components is not None:
            object.__setattr__(self, "margin_components", indices("margin_components", self.margin_components))
        if self.corridor_components is not None:
            comps = indices("corridor_components", self.corridor_components)
            if len(comps) != 2:
                raise ValueError(f"corridor_components must be two components (a plane), got {comps!r}")
            object.__setattr__(self, "corridor_components", comps)
        check_ipopt_options(self.ipopt_options)
        object.__setattr__(self, "ipopt_options", MappingProxyType(dict(self.ipopt_options)))

    @property
    def gain_on_data(self) -> float | None:
        """``rho0_data`` as a number: ``rho0 / 10`` for ``"auto"``, None for none."""
        if self.rho0_data == "auto":
            return self.rho0 / 10
        return None if self.rho0_data is None else float(self.rho0_data)

    @classmethod
    def paper(cls, **overrides: Any) -> FitOptions:
        """The paper's fit whatever the defaults: Ipopt on every sample, ``rho0 = 0.1``
        everywhere, no control step (today's defaults; benchmarks compare candidates against it,
        docs/benchmarks.md "Candidate defaults"); ``overrides`` are further options."""
        return cls(**{**PAPER, **overrides})

    @classmethod
    def faithful(cls, **overrides: Any) -> FitOptions:
        """The defaults plus ``warp_layers=3, control_slowdown=True, p0_floor=0.1,
        prefit_solver="lm", warm_starts=3`` (:data:`FAITHFUL`): the configuration that meets the
        convergence issue's LASA fidelity condition with the most room, a mean SEA at most EM-GMR
        alone's with every random start home (all-demos protocol, 26 shapes, seeds 0-2: 151.8
        against 176.7 mm², 78 of 78 fits at 100 %), and whose refits under item 8's changes move
        least (on the issue's six shapes a median largest SEA change of 6 %, at most 14 %, every
        refit's reproductions within 0.6 mm of the base fit's; on six more 18.5 %, heee 48 % and
        6.5 mm; over the twelve 11.5 % against the one-start preset's 24 % and EM-GMR alone's 1 %);
        docs/benchmarks.md, "The faithful preset's cost". Three EM starts (seeds ``random_state``
        and the next two) go through the pre-fit and the subsampled stage and the one whose closed
        loop reproduces the demos best is finished. Measured, not the default: the fit takes about
        4x the defaults' time (1.7x the same preset with ``warm_starts=1``, its form until
        2026-12-25), a C call ~7x, and on the port logs a warp cost fidelity (the basin's heading
        model: SEA 0.0161 against 0.0104 km² on one demo). The slowdown needs the control step
        (the defaults' ``control_period="auto"``); ``overrides`` are further options."""
        return cls(**{**FAITHFUL, **overrides})

    def provenance(self) -> dict[str, Any]:
        """The options a model records about its fit (its metadata's ``fit_options``)."""
        return {
            "n_gaussians": self.n_gaussians,
            "n_asym": self.n_asym,
            "rho0": self.rho0,
            "rho0_data": self.gain_on_data,
            "random_state": self.random_state,
            "gmm_seeding": self.gmm_seeding,
            "hessian": self.hessian,
            "solver": self.solver,
            **({"prefit_solver": self.prefit_solver} if self.prefit_solver != "ipopt" else {}),  # older records unchanged
            "lm_acceleration": self.lm_acceleration,
            "proximal_weight": self.proximal_weight,
            "axis_weights": self.axis_weights,
            "rest_at_target": self.rest_at_target,
            "rest_radius": self.rest_radius,
            "decay_rate": self.decay_rate,
            "control_period": self.control_period,
            "control_gain": self.control_gain,
            **({"control_slowdown": True} if self.control_slowdown else {}),  # only when on: older records unchanged
            "speed_envelope": self.speed_envelope,
            "speed_groups": self.speed_groups,
            "disturbance_margin": self.disturbance_margin,
            "margin_components": self.margin_components,
            "margin_radius": self.margin_radius,
            "corridor_offset": self.corridor_offset,
            "corridor_components": self.corridor_components,
            "rollout_weight": self.rollout_weight,
            "rollout_window": self.rollout_window,
            "rollout_substeps": self.rollout_substeps,
            "corridor_time": self.corridor_time,
            "corridor_heading": self.corridor_heading,
            "corridor_pull": self.corridor_pull,
            "pull_spacing": self.pull_spacing,
            "pull_saturation": self.pull_saturation,
            "p0_floor": self.p0_floor,
            "core_spacing": self.core_spacing,
            # only with a warp, so that the records (and hashes) of fits without one stay as they were
            **({"warp_layers": self.warp_layers, "warp_centres": self.warp_centres, "warp_width": self.warp_width}
               if self.warp_layers else {}),
            **({"warp_lipschitz": self.warp_lipschitz} if self.warp_layers and self.warp_lipschitz != LIPSCHITZ else {}),
            # only with several: the records of one-start fits stay as they were
            **({"warm_starts": self.warm_starts} if self.warm_starts > 1 else {}),
        }

