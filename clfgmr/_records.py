"""The state description and the fit record inside model files (:mod:`clfgmr.modelfile`):
to and from their JSON objects, every key and type checked on the way in."""

from __future__ import annotations

from typing import Any

from .errors import ModelFileError
from .model import FitResult, StageResult
from .state import Frame, StateSpace

__all__ = ["state_metadata", "state_from_metadata", "stage_to_dict", "result_from_dict"]


def state_metadata(state: StateSpace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if state.kind is not None:
        out["state"] = state.kind
    if state.names is not None:
        out["state_names"] = list(state.names)
    if state.units is not None:
        out["state_units"] = list(state.units)
    if state.frame is not None:
        out["frame"] = state.frame.to_dict()
    return out


def state_from_metadata(meta: dict[str, Any], n_dims: int, where: str) -> StateSpace:
    """Pop the state keys from ``meta`` and build the description."""
    kind = meta.pop("state", None)
    names = meta.pop("state_names", None)
    units = meta.pop("state_units", None)
    frame_doc = meta.pop("frame", None)
    for key, value in (("state_names", names), ("state_units", units)):
        if value is not None and not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise ModelFileError(f"{where}: metadata '{key}' must be a list of strings")
    if kind is not None and not isinstance(kind, str):
        raise ModelFileError(f"{where}: metadata 'state' must be a string")
    if frame_doc is not None and not (isinstance(frame_doc, dict) and isinstance(frame_doc.get("target"), dict)):
        raise ModelFileError(f"{where}: metadata 'frame' must be an object with a 'target' object")
    try:
        frame = Frame.from_dict(frame_doc) if frame_doc is not None else None
        base = StateSpace.of_kind(kind, frame) if kind is not None else StateSpace.generic(n_dims)
        return StateSpace(
            n_dims,
            base.kind,
            tuple(names) if names is not None else base.names,
            tuple(units) if units is not None else base.units,
            base.angles,
            base.position,
            base.radial,
            frame,
        )
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as err:
        raise ModelFileError(f"{where}: invalid state description in 'metadata': {err}") from err


def stage_to_dict(s: StageResult) -> dict[str, Any]:
    return {"stage": s.stage, "f": s.objective, "status": s.status, "iterations": s.iterations, "time": s.time}


def _typed(doc: Any, spec: dict[str, type | tuple[type, ...]], what: str, where: str) -> dict[str, Any]:
    """``doc`` as an object with exactly the keys of ``spec``, each of its type (a float field
    takes an integer; no field takes a bool unless it is one)."""
    if not isinstance(doc, dict):
        raise ModelFileError(f"{where}: {what} must be an object")
    unknown, missing = sorted(set(doc) - set(spec)), sorted(set(spec) - set(doc))
    if unknown or missing:
        raise ModelFileError(f"{where}: {what}: " + "; ".join(
            ([f"unknown keys {unknown}"] if unknown else []) + ([f"missing keys {missing}"] if missing else [])))
    for key, kind in spec.items():
        value = doc[key]
        ok = isinstance(value, kind) and not (isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple)
                                                                                         else (kind,)))
        if not ok:
            raise ModelFileError(f"{where}: {what}: '{key}' has the wrong type ({type(value).__name__})")
    return dict(doc)


_NUMBER = (int, float)
_STAGE_FIELDS: dict[str, type | tuple[type, ...]] = {
    "stage": str, "f": _NUMBER, "status": str, "iterations": int, "time": _NUMBER}
_RESULT_FIELDS: dict[str, type | tuple[type, ...]] = {
    "success": bool, "status": str, "message": str, "iterations": int, "objective_gmr": _NUMBER,
    "objective_warm_start": _NUMBER, "objective_after_clf_prefit": _NUMBER, "objective": _NUMBER,
    "wall_time": _NUMBER, "stages": list}


def _stage_from_dict(doc: Any, where: str = "model file") -> StageResult:
    d = _typed(doc, _STAGE_FIELDS, "a fit_result stage", where)
    return StageResult(d["stage"], float(d["f"]), d["status"], d["iterations"], float(d["time"]))


def result_from_dict(doc: Any, where: str) -> FitResult:
    d = _typed(doc, _RESULT_FIELDS, "'fit_result'", where)
    stages = tuple(_stage_from_dict(x, where) for x in d.pop("stages"))
    return FitResult(d["success"], d["status"], d["message"], d["iterations"], float(d["objective_gmr"]),
                     float(d["objective_warm_start"]), float(d["objective_after_clf_prefit"]),
                     float(d["objective"]), float(d["wall_time"]), stages)
