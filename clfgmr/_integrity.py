"""What makes a model file trustworthy as data: strict JSON, its hashes, its keyed signature.

* :func:`parse_json`: JSON without NaN/Infinity literals, numbers that overflow a double,
  huge integers or nesting deeper than the parser takes (each a ModelFileError).
* :func:`content_hash` (``sha256``: the content is intact) and :func:`identity_hash`
  (``model_sha256``: the content without the fit's wall times, shared by identical refits), both
  over the canonical JSON (sorted keys, no spaces). Unkeyed: integrity, not authenticity.
* :func:`signature_field` / :func:`check_signature`: an HMAC-SHA256 of the content under a
  secret key (:func:`read_key`), for authenticity.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
from pathlib import Path
from typing import Any

from .errors import ModelFileError, UsageError

__all__ = ["SIGNATURE_ALGORITHM", "MIN_KEY_BYTES", "MAX_INT_DIGITS", "parse_json", "canonical", "content_hash",
           "identity_hash", "check_hashes", "check_key", "read_key", "signature_field", "check_signature"]

#: The keyed signature's algorithm (the only one).
SIGNATURE_ALGORITHM = "HMAC-SHA256"
#: Shortest signing key accepted (bytes).
MIN_KEY_BYTES = 16
#: Longest integer literal accepted (digits).
MAX_INT_DIGITS = 18


def parse_json(text: str, where: str) -> Any:
    """Strict JSON: no NaN/Infinity literals, no number that overflows a double, no integer
    beyond ``MAX_INT_DIGITS`` digits; nesting deeper than the parser takes is an error too."""
    def constant(name: str) -> Any:
        raise ModelFileError(f"{where}: the JSON literal {name} is not allowed (numbers must be finite)")

    def integer(digits: str) -> int:
        if len(digits.lstrip("-")) > MAX_INT_DIGITS:
            raise ModelFileError(f"{where}: an integer of {len(digits.lstrip('-'))} digits")
        return int(digits)

    def number(digits: str) -> float:
        value = float(digits)
        if not math.isfinite(value):
            raise ModelFileError(f"{where}: the number {digits[:40]} overflows a double")
        return value

    try:
        return json.loads(text, parse_constant=constant, parse_int=integer, parse_float=number)
    except json.JSONDecodeError as err:
        raise ModelFileError(f"{where}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
    except ModelFileError:
        raise
    except RecursionError as err:  # the C scanner's own depth guard (~1000 levels)
        raise ModelFileError(f"{where}: JSON nested too deeply") from err
    except ValueError as err:
        raise ModelFileError(f"{where}: not valid JSON ({err})"[:300]) from err


def canonical(obj: Any) -> bytes:
    """The canonical JSON the hashes and the signature cover (sorted keys, no spaces)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def content_hash(content: dict[str, Any]) -> str:
    """``sha256``: the hex digest of the canonical content."""
    return hashlib.sha256(canonical(content)).hexdigest()


def _identity(content: dict[str, Any]) -> dict[str, Any]:
    """The content without what varies between identical fits (the fit's wall times)."""
    out = dict(content)
    result = out.get("fit_result")
    if isinstance(result, dict):
        result = {k: v for k, v in result.items() if k != "wall_time"}
        if isinstance(result.get("stages"), list):
            result["stages"] = [{k: v for k, v in s.items() if k != "time"} if isinstance(s, dict) else s
                                for s in result["stages"]]
        out["fit_result"] = result
    return out


def identity_hash(content: dict[str, Any]) -> str:
    """``model_sha256``: the hex digest of the canonical content without the fit's wall times."""
    return hashlib.sha256(canonical(_identity(content))).hexdigest()


def check_hashes(doc: dict[str, Any], content: dict[str, Any], where: str) -> None:
    """Refuse a file whose ``sha256`` (required) or ``model_sha256`` (when present) does not match."""
    if doc.get("sha256") != content_hash(content):
        raise ModelFileError(f"{where}: content hash mismatch: the file was modified or corrupted after it was saved")
    if "model_sha256" in doc and doc["model_sha256"] != identity_hash(content):
        raise ModelFileError(f"{where}: model hash mismatch: the file was modified or corrupted after it was saved")


def check_key(key: bytes, where: str = "a signing key") -> bytes:
    """``key`` if it has at least ``MIN_KEY_BYTES`` bytes; else a UsageError."""
    if len(key) < MIN_KEY_BYTES:
        raise UsageError(f"{where}: a signing key needs at least {MIN_KEY_BYTES} bytes, got {len(key)}")
    return key


def read_key(path: str | os.PathLike[str]) -> bytes:
    """A signing key from a file (its bytes, surrounding whitespace stripped; at least
    ``MIN_KEY_BYTES``). Raises :class:`~clfgmr.errors.UsageError`."""
    p = Path(path)
    try:
        key = p.read_bytes().strip()
    except OSError as err:
        raise UsageError(f"{p}: cannot read the key file ({err.strerror or err})") from err
    return check_key(key, str(p))


def _mac(key: bytes, content: dict[str, Any]) -> str:
    return hmac.new(key, canonical(content), hashlib.sha256).hexdigest()


def signature_field(key: bytes, content: dict[str, Any]) -> dict[str, str]:
    """The file's ``signature`` entry for ``content`` under ``key``."""
    return {"algorithm": SIGNATURE_ALGORITHM, "value": _mac(check_key(key), content)}


def check_signature(doc: dict[str, Any], content: dict[str, Any], key: bytes | None, required: bool,
                    where: str) -> None:
    """Verify ``doc``'s signature with ``key`` (when given); refuse an unsigned file if ``required``."""
    sig = doc.get("signature")
    if sig is None:
        if required:
            raise ModelFileError(f"{where}: the file is not signed, and a signature is required")
        return
    if not (isinstance(sig, dict) and sig.get("algorithm") == SIGNATURE_ALGORITHM and isinstance(sig.get("value"), str)):
        raise ModelFileError(f"{where}: 'signature' must be {{\"algorithm\": \"{SIGNATURE_ALGORITHM}\", \"value\": hex}}")
    if key is not None and not hmac.compare_digest(sig["value"], _mac(key, content)):
        raise ModelFileError(f"{where}: the signature does not match this key: the file was changed by someone "
                             "without the key, or it was signed with another key")
