"""Files that ship with the package, read with :mod:`importlib.resources` (so a non-editable
install runs ``clfgmr demo`` too): the bundled SIMULATED harbour-entry logs of a 10 m boat,
written by ``python -m problems.port.generator`` from a checkout.

``example_path("entry")`` is the training log (3 runs, lat/lon + true heading, 10 Hz);
``example_path("engine_off")`` a fourth run with a 50 s engine-off drift; ``example_path("harbour")``
the simulated harbour's land as GeoJSON (lon/lat), the no-go zones of ``--no-go``;
``example_path("metadata")`` describes how they were simulated.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["example_path", "EXAMPLES"]

EXAMPLES = {"entry": "port_entry.csv", "engine_off": "port_engine_off.csv", "harbour": "port_harbour.geojson",
            "metadata": "metadata.json"}


def example_path(name: str = "entry") -> Path:
    """Path of a bundled example file (``entry``, ``engine_off``, ``harbour`` or ``metadata``)."""
    if name not in EXAMPLES:
        raise ValueError(f"unknown example {name!r}; choose from {', '.join(EXAMPLES)}")
    return Path(str(files(__package__) / EXAMPLES[name]))
