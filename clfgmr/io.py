"""Model files: JSON with a schema version and a sha256 content hash. No pickle anywhere.

Layout (``schema_version`` 1)::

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

from .demos import Scaling
from .gmr import GMMParameters

__all__ = ["ModelFileError", "save_model", "load_model", "model_hash", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1
FORMAT = "clfgmr-model"


class ModelFileError(ValueError):
    """A model file is missing, unreadable, corrupt, tampered with or invalid."""


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _to_jsonable(value: Any, where: str = "model") -> Any:
    """Plain JSON types; a NaN or inf anywhere is refused (JSON has no such numbers, and writing
    ``null`` instead would change the content silently)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, dict) or hasattr(value, "items"):
        return {str(k): _to_jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"cannot save {where} = {value!r}: model files hold finite numbers only")
    return value


def _content(model: Any) -> dict[str, Any]:
    from dataclasses import asdict

    result = None
    if model.fit_result is not None:
        result = asdict(model.fit_result)
        result["stages"] = [{k: v for k, v in s.items() if k != "history"} for s in result["stages"]]
    return _to_jsonable(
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
            "metadata": dict(model.metadata),
            "fit_result": result,
        }
    )


def model_hash(model: Any) -> str:
    """sha256 hex digest of the model's canonical content."""
    return hashlib.sha256(_canonical(_content(model))).hexdigest()


def save_model(model: Any, path: str | os.PathLike[str], *, force: bool = False) -> None:
    """Write ``model`` to ``path`` as JSON; refuse to overwrite unless ``force``.

    The file is written to a temporary name beside ``path`` and renamed, so a crash never leaves
    a half-written model behind.
    """
    target = Path(path)
    if target.exists() and not force:
        raise FileExistsError(f"{target}: already exists (pass force=True / --force to overwrite)")
    content = _content(model)
    doc = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "sha256": hashlib.sha256(_canonical(content)).hexdigest(),
        "model": content,
    }
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def _array(doc: dict[str, Any], key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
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


def load_model(path: str | os.PathLike[str]) -> Any:
    """Read and validate a model file. Raises :class:`ModelFileError` with the reason."""
    from .fit import FitResult
    from .model import GuidanceModel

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
    if version != SCHEMA_VERSION:
        raise ModelFileError(f"{p}: schema_version {version!r} is not supported (this clfgmr reads {SCHEMA_VERSION})")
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
            result_doc = dict(result_doc)
            result_doc["stages"] = tuple(result_doc.get("stages", ()))
            result = FitResult(**result_doc)
        metadata = content.get("metadata") or {}
        if not isinstance(metadata, dict):
            raise ModelFileError(f"{where}: 'metadata' must be an object")
        return GuidanceModel(gmm, p0, p_asym, mu_asym, scaling, rho0, metadata, result)
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: invalid model: {err}") from err
