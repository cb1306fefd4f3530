"""Fit defaults per vessel state, and the one call that prepares a log and fits it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from ..errors import InputFileError, UsageError
from ..fit import FitOptions, FitProgress, fit
from ..model import GuidanceModel
from ..selection import Selection, select
from ..state import STATE_KINDS, StateSpace
from .log import LogColumns, VesselLog
from .prep import PreparedLog, PrepOptions, prepare_log

__all__ = ["STATE_DEFAULTS", "GUIDANCE_DEFAULTS", "OFF", "ARRIVAL_TOLERANCE_M", "fit_options_for", "fit_log", "attach_log", "select_log",
           "model_columns",
           "speed_groups", "missed_arrivals"]

#: A rollout from a demo's start "arrives" when it ends this close to the berth (metres).
ARRIVAL_TOLERANCE_M = 5.0

#: How a vessel state's fit is solved: the full-data stage on block means of consecutive
#: samples about 0.005 internal units long (4-6 m on the port logs: 11230-13908 samples become
#: 777-2321 rows; ``fit/_core.py``) and the joint stages by the projected Levenberg-Marquardt
#: loop, which only takes steps that lower J. Measured on both port scenes, xy and xyh
#: (docs/benchmarks.md, "A core set and the Levenberg-Marquardt loop"): items 1-6 on three of the
#: four models where Ipopt on every sample met them on two, at 1/2 to 1/8 of the fit time. The
#: subsampled stage then fits coarser block means as well, which made the outcome robust: a
#: demo's SEA moves by at most 15 % (was 10-356 %) when the target moves 1 cm, every 100th sample
#: is dropped or the seed changes ("Block means in the subsampled stage").
FAST_FIT: Mapping[str, Any] = {"core_spacing": 0.005, "solver": "lm"}

#: What differs from :class:`clfgmr.FitOptions`' defaults, by state: the paper's rho0 = 0.1
#: without the rest constraint for all; loss weights balanced when the state has a heading (its
#: internal rate is ~50x the position rates on the bundled log). Measured on that log (xy, 200
#: random starts, integrated at twice the data period): rho0 0.1 / no rest: 100 % converge, SEA
#: 3496/2292/4035 m²; rho0 0.3 / rest: 100 %, SEA 3761/2266/4446 m². A planar state's EM starts
#: from equal-duration pieces of the demos (``gmm_seeding="time"``, deterministic: no seed). On
#: ``xy`` it met item 4 of the port benchmark on both scenes besides 1-3 and 6, where k-means met
#: 1-3 and 6 (docs/benchmarks.md, "Where EM starts"). On ``xyh`` it is the default since the
#: subsampled stage fits block means (``core_spacing``): with k-means the held-out basin's heading
#: model met items 1, 2, 3, 5 and its SEA moved by 93-356 % when the data were perturbed; from
#: the pieces it meets 1, 2, 3, 5, 6 (item 4 at 21 m of 20) and moves by 0-15 %, and the bundled
#: log's keeps 1-6 (docs/benchmarks.md, "Block means in the subsampled stage"). An ``xyh`` state
#: also gets corrective samples turned 20 degrees off the demos' heading (``corridor_heading``):
#: with the corridor pull and the floor on P0 they brought the held-out basin's heading model from
#: items 1, 2, 5 to 1, 2, 3, 5 of the port benchmark and kept the bundled log's at 1-6 (before the
#: pull they cost the bundled log its random starts; docs/benchmarks.md, "A pull back to the
#: corridor"). A ``polar`` state is fitted as the planar ones are (core set, the loop, EM from time
#: pieces, the floor on P0): on both port scenes it then meets items 1-3 of the port benchmark,
#: under every perturbation of item 8 too, where Ipopt on every sample from k-means without the
#: floor missed item 1 on both (arrival 1.5-1.7x the demos' radial speed) and item 3 on the basin,
#: and the loop without the floor left a refit stuck 163 m out in a stiff field that RK4 at the
#: log's period cannot cross (docs/benchmarks.md, "The polar state").
#: The planar states' joint stages keep near where they leave from (a proximal term of weight 0.01
#: in the loop's damping metric, :attr:`clfgmr.FitOptions.proximal_weight`): on both port scenes
#: moving the target 1 cm, dropping every 100th sample or changing the seed then changes a demo's
#: SEA by at most 7 % (was up to 15 %) with items 1-5 kept under every perturbation, and the
#: held-out basin's models gain the items they missed (xy item 5, xyh item 4), for a SEA within
#: 0.0006 km² of before (the basin's heading model: 0.0104 km² for one demo in the generated
#: table, item 6 asks 0.010; docs/benchmarks.md, "A proximal term for the joint stages"). On
#: polar it makes the refits move more (item 8 at 96-220 % against 46 %): off there.
PROXIMAL: Mapping[str, Any] = {"proximal_weight": 0.01}

STATE_DEFAULTS: Mapping[str, Mapping[str, Any]] = {
    "xy": {"axis_weights": "uniform", "gmm_seeding": "time", **FAST_FIT, **PROXIMAL},
    "xyh": {"axis_weights": "balanced", "gmm_seeding": "time", "corridor_heading": math.radians(20.0), **FAST_FIT,
            **PROXIMAL},
    "polar": {"axis_weights": "balanced", "gmm_seeding": "time", **FAST_FIT},
}

#: What makes the learned law one a boat can follow, on by default for vessel logs (each can be
#: turned off with :data:`OFF`): rest at the berth, a rate (1 / the longest demo), a speed
#: envelope of 1.25x the demos' largest speed and yaw rate, a margin against a current of
#: 0.4 m/s, corrective samples 30 m beside the demos that return within 10 s and a pull back
#: across the demos' course within 10 s (these two: xy and xyh), and a floor of 0.2 on the
#: eigenvalues of P0. Measured on the bundled log and the held-out basin scene, xy and xyh
#: (docs/benchmarks.md, "Port benchmark"): they are what holds a 0.3 m/s current within 10 m of
#: the berth, and the pull and the floor what brings a boat started 30 m aside back to the path;
#: for polar, the floor is what keeps its field smooth enough for RK4 at the log's period.
GUIDANCE_DEFAULTS: Mapping[str, Any] = {
    # Sontag's gain and the control step as the vessel tables were measured with (the paper's;
    # fit()'s own defaults since 2026-12 are rho0 0.2, a tenth of it on the data and the step of
    # twice the data's period, measured on LASA, not on the port logs)
    "rho0": 0.1,
    "rho0_data": None,
    "control_period": None,
    "rest_at_target": True,
    "decay_rate": "auto",
    "speed_envelope": 1.25,
    "disturbance_margin": 0.4,
    "corridor_offset": 30.0,
    "corridor_time": 10.0,
    "corridor_pull": 10.0,
    "pull_saturation": "tanh",  # "rational" is ~40 % cheaper, not robust enough on the basin (benchmarks.md, "The pull's saturation")
    "p0_floor": 0.2,
}

#: An override value that turns an optional term off (``fit_options_for("xy", speed_envelope=OFF)``).
OFF = "off"


def fit_options_for(state: str, **overrides: Any) -> FitOptions:
    """:class:`FitOptions` for a vessel state: the library's defaults, then
    :data:`GUIDANCE_DEFAULTS` and :data:`STATE_DEFAULTS`, then ``overrides`` (entries that are
    None are left at the default; :data:`OFF` turns an optional term off).

    Raises
    ------
    UsageError
        An unknown state or an invalid option value.
    """
    if state not in STATE_KINDS:
        raise UsageError(f"state must be one of {', '.join(STATE_KINDS)}, got {state!r}")
    layout = StateSpace.of_kind(state)
    if layout.radial is not None:
        # no east/north plane for the corrective samples and the pull
        base: dict[str, Any] = {k: v for k, v in GUIDANCE_DEFAULTS.items() if not k.startswith("corridor")}
    else:
        base = dict(GUIDANCE_DEFAULTS)
    picked = {k: v for k, v in overrides.items() if v is not None}
    if picked.get("gmm_init", 1) > 1 and "gmm_seeding" not in picked:  # EM restarts are k-means restarts
        picked["gmm_seeding"] = "kmeans"
    off = {k for k, v in picked.items() if isinstance(v, str) and v == OFF}
    if "rest_at_target" in off:
        picked["rest_at_target"] = False
        off.discard("rest_at_target")
    if "p0_floor" in off:  # no floor is a floor of 0
        picked["p0_floor"] = 0.0
        off.discard("p0_floor")
    defaults = dict(STATE_DEFAULTS[state])
    if "corridor_offset" in off and "corridor_heading" not in picked:  # the turned samples go with the others
        defaults.pop("corridor_heading", None)
    chosen = {**base, **defaults, "speed_groups": speed_groups(layout),
              "margin_components": speed_groups(layout)[0],
              **({"corridor_components": tuple(layout.position)} if len(layout.position) == 2 else {}),
              **({"heading_component": layout.heading} if layout.heading is not None else {}),
              **{k: (None if k in off else v) for k, v in picked.items()}}
    try:
        return FitOptions(**chosen)
    except (TypeError, ValueError) as err:
        raise UsageError(str(err)) from err


def speed_groups(state: StateSpace) -> tuple[tuple[int, ...], ...]:
    """The envelope's component groups for a vessel state: the east/north speed (or the rate of
    the distance), and each angle's rate on its own."""
    first = tuple(state.position) if state.position else ((state.radial,) if state.radial is not None else ())
    return tuple(g for g in (first, *((i,) for i in state.angles)) if g)


def missed_arrivals(labels: tuple[str, ...], final_distances: list[float],
                    tolerance: float = ARRIVAL_TOLERANCE_M) -> list[str]:
    """One message per demo whose rollout from its start ended farther than ``tolerance``
    from the berth (or diverged)."""
    return [f"demo {label!r}: the rollout from its start ends {dist:.1f} m from the berth after twice its "
            f"duration (more than {tolerance:g} m)" for label, dist in zip(labels, final_distances)
            if not dist <= tolerance]


def fit_log(log: VesselLog, prep_options: PrepOptions | None = None, fit_options: FitOptions | None = None,
            progress: Callable[[FitProgress], None] | None = None) -> tuple[GuidanceModel, PreparedLog]:
    """Prepare ``log`` and fit a model on it; the model carries the state description (frame,
    target) and records the preprocessing, the source files (with their sha256) and the column
    mapping of the log (:func:`model_columns` gives it back, for the next logs of the same kind).

    ``fit_options`` defaults to :func:`fit_options_for` the prepared state.
    """
    prep = prepare_log(log, prep_options)
    opts = fit_options if fit_options is not None else fit_options_for(prep.state.kind or "xy")
    model = fit(prep.demos, opts, progress=progress)
    return attach_log(model, prep, log), prep


def attach_log(model: GuidanceModel, prep: PreparedLog, log: VesselLog) -> GuidanceModel:
    """``model`` (fitted on ``prep.demos``) with the log's state description, preprocessing,
    source files (with their sha256) and column mapping."""
    meta = {**dict(model.metadata), **prep.provenance(log.sources), "columns": dataclasses.asdict(log.columns)}
    return dataclasses.replace(model, metadata=meta, state=prep.state)


def select_log(log: VesselLog, configs: Sequence[Mapping[str, Any]], prep_options: PrepOptions | None = None,
               fit_options: FitOptions | None = None, **kwargs: Any) -> tuple[Selection, PreparedLog]:
    """Prepare ``log`` and choose among ``configs`` (FitOptions overrides of ``fit_options``,
    default :func:`fit_options_for` the state) by :func:`clfgmr.selection.select` (keyword
    arguments go there; the arrival tolerance defaults to :data:`ARRIVAL_TOLERANCE_M`). The
    chosen model, if any, carries the log's description as :func:`fit_log`'s does, and the
    selection under ``metadata["selection"]``."""
    prep = prepare_log(log, prep_options)
    opts = fit_options if fit_options is not None else fit_options_for(prep.state.kind or "xy")
    kwargs.setdefault("tolerance", ARRIVAL_TOLERANCE_M)
    selection = select(prep.demos, configs, opts, state=prep.state, **kwargs)
    if selection.model is not None and selection.chosen is not None:
        model = attach_log(selection.model, prep, log)
        record = {"rule": selection.rule, "note": selection.note or None, "chosen": selection.chosen_config,
                  "configurations": len(selection.configs), "score": selection.score_name,
                  "heldout_score_mean": selection.rows[selection.chosen]["heldout_score_mean"]}
        selection.model = dataclasses.replace(model, metadata={**dict(model.metadata), "selection": record})
    return selection, prep


def model_columns(model: GuidanceModel) -> LogColumns | None:
    """The column mapping of the log ``model`` was fitted on (None for models fitted before it
    was recorded, or not on a log)."""
    doc = model.metadata.get("columns")
    if doc is None:
        return None
    names = {f.name for f in dataclasses.fields(LogColumns)}
    if not (isinstance(doc, dict) and set(doc) <= names and all(isinstance(v, str) and v.strip() for v in doc.values())):
        raise InputFileError(f"the model's metadata 'columns' must map {', '.join(sorted(names))} to column names, "
                             f"got {doc!r:.200}")
    return LogColumns(**doc)
