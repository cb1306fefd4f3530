"""The bundled example: SIMULATED harbour-entry logs of a 10 m boat (see :mod:`.generator`).

``example_path("entry")`` is the training log (3 runs, lat/lon + true heading, 10 Hz);
``example_path("engine_off")`` a fourth run with a 50 s engine-off drift.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["example_path", "EXAMPLES"]

_DATA = Path(__file__).resolve().parent / "data"
EXAMPLES = {"entry": "port_entry.csv", "engine_off": "port_engine_off.csv", "metadata": "metadata.json"}


def example_path(name: str = "entry") -> Path:
    """Path of a bundled example file (``entry``, ``engine_off`` or ``metadata``)."""
    if name not in EXAMPLES:
        raise ValueError(f"unknown example {name!r}; choose from {', '.join(EXAMPLES)}")
    return _DATA / EXAMPLES[name]
