"""Model files: JSON, schema-versioned, content-hashed. No pickle anywhere.

Layout (``schema_version`` 1; version 2 adds the optional ``"decay_rate"`` (1/s),
``"envelope"`` (``{"groups", "limits", "sharpness"}``) and ``"margin"`` (``{"components",
"speed", "radius"}``), physical units, beside ``"rho0"``)::

    {
      "format": "clfgmr-model",
      "schema_version": 1,
      "sha256": "<hex digest of the canonical JSON of 'model'>",
      "model": {
        "n_dims": d, "n_gaussians": K, "n_asym": L, "rho0": ...,
        "scaling": {"position_scale": [d], "time_scale": c},
        "gmm": {"priors": [K], "means": [K][2d], "covariances": [K][2d][2d]},   # internal units
        "clf": {"p0": [d][d], "p_asym": [L][d][d], "mu_asym": [L][d]},           # internal units
        "metadata": {...},
        "fit_result": {...} | null
      }
    }

The state description (:class:`clfgmr.state.StateSpace`) is stored inside ``metadata`` under
``state`` (the kind), ``state_names``, ``state_units`` and ``frame``; the fit record's stages
as ``{stage, f, status, iterations, time}``. The canonical JSON (sorted keys, no spaces) is what
the hash covers: it identifies a model file's content exactly (integrity against accidents, not
authenticity).

Loading checks the hash (a tampered or truncated file is refused), every shape, finiteness,
symmetry and positive definiteness, and never imports or evaluates anything named in the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_write, jsonable
from ._typing import FloatArray
from .demos import Scaling
from .errors import ModelFileError
from .gmr import GMMParameters
from .model import STATE_KEYS, DisturbanceMargin, FitResult, GuidanceModel, SpeedEnvelope, StageResult
from .state import Frame, StateSpace

__all__ = ["save_model", "load_model", "model_hash", "SCHEMA_VERSION", "READABLE_VERSIONS", "FORMAT", "STATE_KEYS"]

#: Written for models with a decay rate or a speed envelope (``"decay_rate"``, ``"envelope"``
#: under ``"model"``); models without them are written as version 1, which every clfgmr reads.
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
_V2_KEYS = ("decay_rate", "envelope", "margin")
FORMAT = "clfgmr-model"


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _state_metadata(state: StateSpace) -> dict[str, Any]:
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


def _state_from_metadata(meta: dict[str, Any], n_dims: int, where: str) -> StateSpace:
    """Pop the state keys from ``meta`` and build the description."""
    kind = meta.pop("state", None)
    names = meta.pop("state_names", None)
    units = meta.pop("state_units", None)
    frame_doc = meta.pop("frame", None)
    try:
        frame = Frame.from_dict(frame_doc) if frame_doc is not None else None
        base = StateSpace.of_kind(str(kind), frame) if kind is not None else StateSpace.generic(n_dims)
        return StateSpace(
            n_dims,
            base.kind,
            tuple(str(n) for n in names) if names is not None else base.names,
            tuple(str(u) for u in units) if units is not None else base.units,
            base.angles,
            base.position,
            base.radial,
            frame,
        )
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: invalid state description in 'metadata': {err}") from err


def _stage_to_dict(s: StageResult) -> dict[str, Any]:
    return {"stage": s.stage, "f": s.objective, "status": s.status, "iterations": s.iterations, "time": s.time}


def _stage_from_dict(doc: Any) -> StageResult:
    return StageResult(str(doc["stage"]), float(doc["f"]), str(doc["status"]), int(doc["iterations"]),
                       float(doc["time"]))


def _content(model: GuidanceModel) -> dict[str, Any]:
    result = None
    r = model.fit_result
    if r is not None:
        result = {
            "success": r.success,
            "status": r.status,
            "message": r.message,
            "iterations": r.iterations,
            "objective_gmr": r.objective_gmr,
            "objective_warm_start": r.objective_warm_start,
            "objective_after_clf_prefit": r.objective_after_clf_prefit,
            "objective": r.objective,
            "wall_time": r.wall_time,
            "stages": [_stage_to_dict(s) for s in r.stages],
        }
    content = jsonable(
        {
            "n_dims": model.n_dims,
            "n_gaussians": model.n_gaussians,
            "n_asym": model.n_asym,
            "rho0": model.rho0,
            "scaling": {
                "position_scale": model.scaling.position_scale,
                "time_scale": model.scaling.time_scale,
            },
            "gmm": {
                "priors": model.gmm.priors,
                "means": model.gmm.means,
                "covariances": model.gmm.covariances,
            },
            "clf": {"p0": model.p0, "p_asym": model.p_asym, "mu_asym": model.mu_asym},
            "metadata": {**dict(model.metadata), **_state_metadata(model.state)},
            "fit_result": result,
        },
        "model",
    )
    if model.decay_rate is not None:
        content["decay_rate"] = model.decay_rate
    if model.envelope is not None:
        content["envelope"] = model.envelope.to_dict()
    if model.margin is not None:
        content["margin"] = model.margin.to_dict()
    out: dict[str, Any] = content
    return out


def model_hash(model: GuidanceModel) -> str:
    """sha256 hex digest of the model's canonical content (the hash stored in its file)."""
    return hashlib.sha256(_canonical(_content(model))).hexdigest()


def save_model(model: GuidanceModel, path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Write ``model`` to ``path`` as JSON; refuse to overwrite unless ``force``.

    The file is written to a temporary name beside ``path`` and renamed, so a crash never leaves
    a half-written model behind. Raises ``ValueError`` (writing nothing) for non-finite content.
    """
    content = _content(model)
    doc = {
        "format": FORMAT,
        "schema_version": _version_of(content),
        "sha256": hashlib.sha256(_canonical(content)).hexdigest(),
        "model": content,
    }
    return atomic_write(path, json.dumps(doc, indent=1, allow_nan=False) + "\n", force=force)


def _version_of(content: dict[str, Any]) -> int:
    return SCHEMA_VERSION if any(k in content for k in _V2_KEYS) else 1


def _array(doc: dict[str, Any], key: str, shape: tuple[int, ...], where: str) -> FloatArray:
    if key not in doc:
        raise ModelFileError(f"{where}: missing '{key}'")
    try:
        arr = np.array(doc[key], dtype=float)
    except (TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: '{key}' is not a numeric array") from err
    if arr.size == 0 and math.prod(shape) == 0:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise ModelFileError(f"{where}: '{key}' has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelFileError(f"{where}: '{key}' contains NaN or inf")
    return arr


def load_model(path: str | os.PathLike[str]) -> GuidanceModel:
    """Read and validate a model file written by :func:`save_model`.

    Raises
    ------
    ModelFileError
        With the file name and the reason.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ModelFileError(f"{p}: no such model file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ModelFileError(f"{p}: cannot read ({err})") from err
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ModelFileError(f"{p}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{p}: not a clfgmr model file (no \"format\": \"{FORMAT}\")")
    version = doc.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise ModelFileError(f"{p}: schema_version {version!r} is not supported (this clfgmr reads "
                             f"{', '.join(str(v) for v in READABLE_VERSIONS)})")
    content = doc.get("model")
    if not isinstance(content, dict):
        raise ModelFileError(f"{p}: 'model' is missing or not an object")
    digest = hashlib.sha256(_canonical(content)).hexdigest()
    if doc.get("sha256") != digest:
        raise ModelFileError(f"{p}: content hash mismatch: the file was modified or corrupted after it was saved")

    where = str(p)
    try:
        d = int(content["n_dims"])
        k = int(content["n_gaussians"])
        l = int(content["n_asym"])
        rho0 = float(content["rho0"])
        sc = content["scaling"]
        gmm_doc = content["gmm"]
        clf_doc = content["clf"]
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: missing or malformed field {err}") from err
    if d < 1 or k < 1 or l < 0:
        raise ModelFileError(f"{where}: invalid sizes n_dims={d}, n_gaussians={k}, n_asym={l}")
    try:
        scaling = Scaling(_array(sc, "position_scale", (d,), where), float(sc["time_scale"]))
        gmm = GMMParameters(
            _array(gmm_doc, "priors", (k,), where),
            _array(gmm_doc, "means", (k, 2 * d), where),
            _array(gmm_doc, "covariances", (k, 2 * d, 2 * d), where),
        )
        p0 = _array(clf_doc, "p0", (d, d), where)
        p_asym = _array(clf_doc, "p_asym", (l, d, d), where)
        mu_asym = _array(clf_doc, "mu_asym", (l, d), where)
        result_doc = content.get("fit_result")
        result = None
        if result_doc is not None:
            fields = dict(result_doc)
            stages = tuple(_stage_from_dict(s) for s in fields.pop("stages", ()))
            result = FitResult(**fields, stages=stages)
        metadata = content.get("metadata") or {}
        if not isinstance(metadata, dict):
            raise ModelFileError(f"{where}: 'metadata' must be an object")
        metadata = dict(metadata)
        state = _state_from_metadata(metadata, d, where)
        if version == 1 and any(k in content for k in _V2_KEYS):
            raise ModelFileError(f"{where}: a version 1 file cannot hold {', '.join(_V2_KEYS)}")
        decay = content.get("decay_rate")
        env_doc, margin_doc = content.get("envelope"), content.get("margin")
        envelope = SpeedEnvelope.from_dict(env_doc) if env_doc is not None else None
        margin = DisturbanceMargin.from_dict(margin_doc) if margin_doc is not None else None
        return GuidanceModel(gmm, p0, p_asym, mu_asym, scaling, rho0, metadata, result, state=state,
                             decay_rate=None if decay is None else float(decay), envelope=envelope, margin=margin)
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: invalid model: {err}") from err
