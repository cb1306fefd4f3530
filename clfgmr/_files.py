"""Writing user files: one atomic writer that never overwrites without ``force``, and JSON.

Every file clfgmr writes for a user (model files, CSV trajectories, summaries, figures) goes
through :func:`atomic_write`: the content is written to a new temporary file in the target's
folder (created exclusively by :func:`tempfile.mkstemp`, so a planted file or symlink there is
never followed), then renamed over the target, so a crash never leaves a half-written file.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import OutputExistsError, UsageError

__all__ = ["check_writable", "atomic_write", "write_csv", "write_json", "jsonable"]


def check_writable(path: str | os.PathLike[str], force: bool) -> Path:
    """Check, before any work, that ``path`` may be written: it must not exist unless
    ``force``, must not be a directory, and its folder must exist and take a new file."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{p}: is a directory")
    if p.exists() and not force:
        raise OutputExistsError(f"{p}: already exists", [str(p)])
    if not p.parent.exists():
        raise UsageError(f"{p}: directory {p.parent} does not exist")
    if not p.parent.is_dir():
        raise UsageError(f"{p}: {p.parent} is not a directory")
    try:  # the one sure test of writability: create (exclusively) and remove a file there
        fd, probe = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise UsageError(f"{p}: cannot write in {p.parent} ({err.strerror or err})") from err
    return p


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def atomic_write(path: str | os.PathLike[str], data: str | bytes, *, force: bool = False) -> Path:
    """Write ``data`` (text is UTF-8 encoded, newlines untouched) to ``path`` atomically;
    refuse to overwrite an existing file unless ``force``."""
    target = check_writable(path, force)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    try:
        fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as err:
        raise UsageError(f"{target}: cannot write in {target.parent} ({err.strerror or err})") from err
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), 0o666 & ~_umask())
            fh.write(payload)
        os.replace(tmp, target)
    except OSError as err:  # disk full, quota, the folder went away: nothing half-written is left
        raise UsageError(f"{target}: cannot write ({err.strerror or err})") from err
    finally:
        if tmp.exists():
            tmp.unlink()
    return target


def write_csv(path: str | os.PathLike[str], header: Sequence[str], rows: Sequence[Sequence[Any]], *,
              force: bool = False) -> Path:
    """Write a CSV (``csv`` module defaults) atomically; refuse to overwrite unless ``force``."""
    buffer = io.StringIO(newline="")
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    return atomic_write(path, buffer.getvalue(), force=force)


def write_json(path: str | os.PathLike[str], value: Any, *, force: bool = False, strict: bool = True) -> Path:
    """Write ``value`` as indented JSON atomically. ``strict`` refuses NaN/inf (not JSON)."""
    return atomic_write(path, json.dumps(value, indent=1, allow_nan=not strict) + "\n", force=force)


def jsonable(value: Any, where: str = "value") -> Any:
    """``value`` as plain JSON types (numpy arrays and scalars, mappings, sequences). A NaN or
    inf anywhere is refused: JSON has no such numbers, and writing ``null`` instead would change
    the content silently. ``where`` names the value in the message (``model.metadata.note``)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, dict) or hasattr(value, "items"):
        return {str(k): jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"cannot save {where} = {value!r}: only finite numbers can be written")
    return value
