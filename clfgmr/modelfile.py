"""Model files: JSON, schema-versioned, content-hashed. No pickle anywhere.

Layout (``schema_version`` 1; version 2 adds the optional ``"decay_rate"`` (1/s),
``"envelope"`` (``{"groups", "limits", "sharpness"}``), ``"margin"`` (``{"components",
"speed", "radius"}``), physical units, ``"rest_at_target": true`` and ``"rho0_data"`` (Sontag's
gain on the data), beside ``"rho0"``; version 3 adds ``"corridor_pull"`` (``{"components",
"points", "normals", "caps", "length", "time", "radius"}``, physical units); version 4 adds
``"rho0_data_rule": "climb"`` (where the gain on the data applies, :data:`clfgmr.field.RHO0_DATA_RULES`;
a file with ``"rho0_data"`` and without it is of the earlier rule, ``"coverage"``, and loads with
it) and ``"control_step"`` (``{"period", "gain"}``, seconds and a factor); version 5 adds
``"no_go"`` (:meth:`clfgmr.terms.NoGoModulation.to_dict`: the zones' boundary segments in metres
of the local frame, the clearance and the barrier's lengths, the zones' file and sha256); version 6
adds ``"saturation": "rational"`` to ``"corridor_pull"`` (:class:`clfgmr.terms.CorridorPull`: a
pull without it is the ``tanh`` of the earlier versions); version 7 adds ``"rest_radius"`` (the
local rest at the target, internal units: :func:`clfgmr.field.local_rest`); version 8 adds
``"energy_warp"`` (``{"width", "centres", "coefficients"}``, internal units: the warp ``tau`` of
``V = W(tau(x))``, :class:`clfgmr.warp.EnergyWarp`, each layer's Lipschitz bound checked below 1);
version 9 adds ``"slow": true`` to ``"control_step"`` (the step's slowdown of the guidance,
:meth:`clfgmr.field.StepGuard.slowdown`); a key this reader does not know is refused)::

    {
      "format": "clfgmr-model",
      "schema_version": 1,
      "sha256": "<hex digest of the canonical JSON of 'model'>",
      "model_sha256": "<the same without the fit's wall times: model_hash()>",   # optional
      "signature": {"algorithm": "HMAC-SHA256", "value": "<hex>"},            # optional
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
the hashes cover. ``sha256`` identifies a file's content exactly; ``model_sha256``
(:func:`model_hash`) leaves out the wall times, so identical refits share it. Both are unkeyed:
integrity against accidents, **not authenticity** (whoever edits a file can recompute them).
For authenticity, sign with a secret key (``save_model(..., key=)``, ``clfgmr fit --key-file``
or ``clfgmr sign``): ``signature`` is an HMAC-SHA256 of the content under the key, and
``load_model(..., key=, require_signature=True)`` (``--require-signature``) refuses a file that is
unsigned or was changed without the key. Files without the optional fields (older clfgmr)
load as before.

Loading checks the hashes (a tampered or truncated file is refused), every shape, finiteness,
symmetry and positive definiteness, types of every field, and never imports or evaluates
anything named in the file; any malformed content is a :class:`~clfgmr.errors.ModelFileError`.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_write, jsonable
from ._integrity import (
    SIGNATURE_ALGORITHM,
    check_hashes,
    check_key,
    check_signature,
    content_hash,
    identity_hash,
    parse_json,
    read_key,
    signature_field,
)
from ._records import result_from_dict, stage_to_dict, state_from_metadata, state_metadata
from ._typing import FloatArray
from .demos import Scaling
from .errors import ModelFileError, UsageError
from .field import RHO0_DATA_RULES
from .gmr import GMMParameters
from .model import (
    STATE_KEYS,
    ControlStep,
    CorridorPull,
    DisturbanceMargin,
    GuidanceModel,
    NoGoModulation,
    SpeedEnvelope,
)
from .warp import EnergyWarp

__all__ = ["save_model", "load_model", "model_document", "model_from_document", "model_hash", "read_key",
           "sign_model_file", "SIGNATURE_ALGORITHM",
           "SCHEMA_VERSION", "READABLE_VERSIONS", "FORMAT", "STATE_KEYS"]

#: Written for models with the gain on the data under the climb rule (``"rho0_data_rule"``: a
#: reader of versions 1-3 would evaluate the coverage rule, another field, so it must refuse the
#: file) or with a control step (``"control_step"``: a term versions 1-3 do not know); models with
#: a corridor pull (``"corridor_pull"`` under ``"model"``: a reader of versions 1-2 would not know
#: the term) are version 3; models with a decay rate, an envelope, a margin, the rest or
#: ``rho0_data`` (coverage rule) but no pull are version 2, models with none of them version 1,
#: which every clfgmr reads.
SCHEMA_VERSION = 9
READABLE_VERSIONS = (1, 2, 3, 4, 5, 6, 7, 8, 9)
_V2_KEYS = ("decay_rate", "envelope", "margin", "rest_at_target", "rho0_data")
_V3_KEYS = ("corridor_pull",)
_V4_KEYS = ("rho0_data_rule", "control_step")
#: no-go zones (``"no_go"``: a field readers of versions 1-4 would evaluate without them)
_V5_KEYS = ("no_go",)
#: the local rest (``"rest_radius"``: readers of versions 1-6 would evaluate the GMR without it)
_V7_KEYS = ("rest_radius",)
#: the warp of the energy (``"energy_warp"``: readers of versions 1-7 would evaluate V = W)
_V8_KEYS = ("energy_warp",)
#: Every key a model's content may hold (any other is refused: a term this clfgmr does not know
#: would otherwise be dropped silently and another field evaluated).
_KNOWN_KEYS = frozenset(("n_dims", "n_gaussians", "n_asym", "rho0", "scaling", "gmm", "clf", "metadata", "fit_result",
                         *_V2_KEYS, *_V3_KEYS, *_V4_KEYS, *_V5_KEYS, *_V7_KEYS, *_V8_KEYS))
FORMAT = "clfgmr-model"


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
            "stages": [stage_to_dict(s) for s in r.stages],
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
            "metadata": {**dict(model.metadata), **state_metadata(model.state)},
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
    if model.rest_at_target:
        content["rest_at_target"] = True
    if model.rest_radius is not None:
        content["rest_radius"] = model.rest_radius
    if model.rho0_data is not None:
        content["rho0_data"] = model.rho0_data
        if model.rho0_data_rule != "coverage":  # the coverage rule is what versions 2-3 meant
            content["rho0_data_rule"] = model.rho0_data_rule
    if model.pull is not None:
        content["corridor_pull"] = model.pull.to_dict()
    if model.control_step is not None:
        content["control_step"] = model.control_step.to_dict()
    if model.no_go is not None:
        content["no_go"] = model.no_go.to_dict()
    if model.warp is not None:
        content["energy_warp"] = model.warp.to_dict()
    out: dict[str, Any] = content
    return out


def model_hash(model: GuidanceModel) -> str:
    """The model's identity: sha256 of its canonical content without the fit's wall times
    (parameters, scaling, state description and frame, fit options and record, metadata), so
    that identical refits have identical hashes. Stored in the file as ``model_sha256`` and in
    the C export. Integrity against accidents, not authenticity: see :func:`save_model`'s
    ``key`` for a keyed signature."""
    return identity_hash(_content(model))


def save_model(model: GuidanceModel, path: str | os.PathLike[str], *, force: bool = False,
               key: bytes | None = None) -> Path:
    """Write ``model`` to ``path`` as JSON; refuse to overwrite unless ``force``.

    The file is written to a temporary name beside ``path`` and renamed, so a crash never leaves
    a half-written model behind. Raises ``ValueError`` (writing nothing) for non-finite content.

    The file carries two unkeyed hashes (``sha256`` of the whole content: the file is intact;
    ``model_sha256``: :func:`model_hash`), which anyone who edits the file can recompute. With
    ``key`` (bytes, see :func:`read_key`) it also carries ``signature``, an HMAC-SHA256 of the
    content under that key, which :func:`load_model` verifies when given the key.
    """
    doc = model_document(model, key=key)
    return atomic_write(path, json.dumps(doc, indent=1, allow_nan=False) + "\n", force=force)


def model_document(model: GuidanceModel, *, key: bytes | None = None) -> dict[str, Any]:
    """The JSON document :func:`save_model` writes (format, schema version, hashes, content,
    and the signature with ``key``): a model as plain JSON-able data, e.g. to send it between
    processes; :func:`model_from_document` reads it back with every check of :func:`load_model`."""
    content = _content(model)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "schema_version": _version_of(content),
        "sha256": content_hash(content),
        "model_sha256": identity_hash(content),
        "model": content,
    }
    if key is not None:
        doc["signature"] = signature_field(key, content)
    return doc


def _saturated(content: dict[str, Any]) -> bool:
    """Whether the content's corridor pull names a saturation (version 6: a reader of versions
    3-5 would evaluate its ``tanh`` instead)."""
    pull = content.get("corridor_pull")
    return isinstance(pull, dict) and "saturation" in pull


def _slowed(content: dict[str, Any]) -> bool:
    """Whether the content's control step slows the guidance (version 9: a reader of versions 4-8
    would evaluate the step's term without the slowdown)."""
    step = content.get("control_step")
    return isinstance(step, dict) and "slow" in step


def _version_of(content: dict[str, Any]) -> int:
    if _slowed(content):
        return 9
    if any(k in content for k in _V8_KEYS):
        return 8
    if any(k in content for k in _V7_KEYS):
        return 7
    if _saturated(content):
        return 6
    if any(k in content for k in _V5_KEYS):
        return 5
    if any(k in content for k in _V4_KEYS):
        return 4
    if any(k in content for k in _V3_KEYS):
        return 3
    return 2 if any(k in content for k in _V2_KEYS) else 1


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


#: Largest model file read (bytes): a K = 1000, 3-D model is about 2 MB.
MAX_MODEL_BYTES = 64 * 2**20
def _size(content: dict[str, Any], key: str, where: str) -> int:
    value = content.get(key)
    if not isinstance(value, int) or isinstance(value, bool):
        raise ModelFileError(f"{where}: '{key}' must be an integer, got {value!r}"[:200])
    return value


def load_model(path: str | os.PathLike[str], *, key: bytes | None = None,
               require_signature: bool = False) -> GuidanceModel:
    """Read and validate a model file written by :func:`save_model`.

    With ``key``, a signed file's signature is verified (a file without one still loads unless
    ``require_signature``); ``require_signature`` refuses a file that is not signed with ``key``.

    Raises
    ------
    ModelFileError
        With the file name and the reason; for any malformed content (it is the only
        exception this raises for a file's content), and for a missing or wrong signature.
    UsageError
        ``require_signature`` without a key.
    """
    if require_signature and key is None:
        raise UsageError("a signature can only be required with a key")
    p = Path(path)
    try:
        if p.is_file() and p.stat().st_size > MAX_MODEL_BYTES:
            raise ModelFileError(f"{p}: {p.stat().st_size} bytes, larger than a model file can be "
                                 f"({MAX_MODEL_BYTES} bytes)")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ModelFileError(f"{p}: no such model file") from err
    except IsADirectoryError as err:
        raise ModelFileError(f"{p}: is a directory, not a model file") from err
    except UnicodeDecodeError as err:
        raise ModelFileError(f"{p}: not a UTF-8 text file ({err.reason} at byte {err.start})") from err
    except OSError as err:
        raise ModelFileError(f"{p}: cannot read ({err.strerror or err})") from err
    return model_from_document(parse_json(text, str(p)), str(p), key=key, require_signature=require_signature)


def model_from_document(doc: Any, where: str = "model document", *, key: bytes | None = None,
                        require_signature: bool = False) -> GuidanceModel:
    """The model of a document from :func:`model_document` (or a parsed model file), validated as
    :func:`load_model` validates a file; errors name ``where``."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelFileError(f"{where}: not a clfgmr model file (no \"format\": \"{FORMAT}\")")
    version = doc.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise ModelFileError(f"{where}: schema_version {version!r} is not supported (this clfgmr reads "
                             f"{', '.join(str(v) for v in READABLE_VERSIONS)})")
    content = doc.get("model")
    if not isinstance(content, dict):
        raise ModelFileError(f"{where}: 'model' is missing or not an object")
    check_hashes(doc, content, where)
    check_signature(doc, content, key, require_signature, where)
    try:
        return _model_from_content(content, version, where)
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError, np.linalg.LinAlgError) as err:
        raise ModelFileError(f"{where}: invalid model: {err}"[:400]) from err


def sign_model_file(source: str | os.PathLike[str], target: str | os.PathLike[str], key: bytes, *,
                    force: bool = False) -> Path:
    """Write a signed copy of the model file ``source`` to ``target`` (the content is kept byte
    for byte in meaning: only ``signature`` is added or replaced). ``source`` is fully validated
    first (an existing signature is not checked: signing asserts the content, whoever made it)."""
    check_key(key)
    load_model(source)
    doc = parse_json(Path(source).read_text(encoding="utf-8"), str(source))
    doc["signature"] = signature_field(key, doc["model"])
    return atomic_write(target, json.dumps(doc, indent=1, allow_nan=False) + "\n", force=force)


def _model_from_content(content: dict[str, Any], version: int, where: str) -> GuidanceModel:
    d, k, l = (_size(content, key, where) for key in ("n_dims", "n_gaussians", "n_asym"))
    if d < 1 or k < 1 or l < 0:
        raise ModelFileError(f"{where}: invalid sizes n_dims={d}, n_gaussians={k}, n_asym={l}")
    for key in ("scaling", "gmm", "clf"):
        if not isinstance(content.get(key), dict):
            raise ModelFileError(f"{where}: '{key}' is missing or not an object")
    if not isinstance(content.get("rho0"), (int, float)) or isinstance(content.get("rho0"), bool):
        raise ModelFileError(f"{where}: 'rho0' must be a number")
    rho0 = float(content["rho0"])
    sc, gmm_doc, clf_doc = content["scaling"], content["gmm"], content["clf"]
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
    result = None if result_doc is None else result_from_dict(result_doc, where)
    metadata = content.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise ModelFileError(f"{where}: 'metadata' must be an object")
    metadata = dict(metadata)
    state = state_from_metadata(metadata, d, where)
    unknown = sorted(set(content) - _KNOWN_KEYS)
    if unknown:
        raise ModelFileError(f"{where}: unknown model key {unknown[0]!r} (a term this clfgmr does not know; "
                             f"a newer clfgmr may have written the file)")
    later = {1: _V2_KEYS + _V3_KEYS + _V4_KEYS + _V5_KEYS, 2: _V3_KEYS + _V4_KEYS + _V5_KEYS, 3: _V4_KEYS + _V5_KEYS,
             4: _V5_KEYS}.get(version, ())
    if version < 7:
        later = later + _V7_KEYS
    if version < 8:
        later = later + _V8_KEYS
    if any(k in content for k in later):
        raise ModelFileError(f"{where}: a version {version} file cannot hold {', '.join(later)}")
    if version < 9 and _slowed(content):
        raise ModelFileError(f"{where}: a version {version} file cannot hold control_step.slow")
    if version < 6 and _saturated(content):
        raise ModelFileError(f"{where}: a version {version} file cannot hold corridor_pull.saturation")
    decay, rho0_data = content.get("decay_rate"), content.get("rho0_data")
    for key, number in (("decay_rate", decay), ("rho0_data", rho0_data)):
        if number is not None and (not isinstance(number, (int, float)) or isinstance(number, bool)):
            raise ModelFileError(f"{where}: '{key}' must be a number")
    env_doc, margin_doc, pull_doc = content.get("envelope"), content.get("margin"), content.get("corridor_pull")
    step_doc, no_go_doc, warp_doc = content.get("control_step"), content.get("no_go"), content.get("energy_warp")
    for key, value in (("envelope", env_doc), ("margin", margin_doc), ("corridor_pull", pull_doc),
                       ("control_step", step_doc), ("no_go", no_go_doc), ("energy_warp", warp_doc)):
        if value is not None and not isinstance(value, dict):
            raise ModelFileError(f"{where}: '{key}' must be an object")
    rule = content.get("rho0_data_rule", "coverage")
    if rule not in RHO0_DATA_RULES:
        raise ModelFileError(f"{where}: 'rho0_data_rule' must be one of {', '.join(RHO0_DATA_RULES)}, got {rule!r}")
    if "rho0_data_rule" in content and rho0_data is None:
        raise ModelFileError(f"{where}: 'rho0_data_rule' without 'rho0_data'")
    rest = content.get("rest_at_target", False)
    if not isinstance(rest, bool):
        raise ModelFileError(f"{where}: 'rest_at_target' must be true or false")
    radius = content.get("rest_radius")
    if radius is not None and (not isinstance(radius, (int, float)) or isinstance(radius, bool)
                               or not math.isfinite(radius) or radius <= 0):
        raise ModelFileError(f"{where}: 'rest_radius' must be a number > 0, got {radius!r:.60}")
    if radius is not None and rest:
        raise ModelFileError(f"{where}: 'rest_radius' and 'rest_at_target' together (a model rests by one of them)")
    envelope = SpeedEnvelope.from_dict(env_doc) if env_doc is not None else None
    margin = DisturbanceMargin.from_dict(margin_doc) if margin_doc is not None else None
    pull = CorridorPull.from_dict(pull_doc) if pull_doc is not None else None
    step = ControlStep.from_dict(step_doc) if step_doc is not None else None
    no_go = NoGoModulation.from_dict(no_go_doc) if no_go_doc is not None else None
    warp = EnergyWarp.from_dict(warp_doc) if warp_doc is not None else None
    return GuidanceModel(gmm, p0, p_asym, mu_asym, scaling, rho0, metadata, result, state=state,
                         decay_rate=None if decay is None else float(decay), envelope=envelope, margin=margin,
                         rest_at_target=rest, rest_radius=None if radius is None else float(radius),
                         rho0_data=None if rho0_data is None else float(rho0_data),
                         rho0_data_rule=rule if rho0_data is not None else "climb", pull=pull,
                         control_step=step, no_go=no_go, warp=warp)
