"""The errors clfgmr raises: one base class, one subclass per kind.

Every error the library raises on purpose is a :class:`ClfgmrError`; its kind tells what went
wrong, and the command line maps kinds to exit codes in one place (:mod:`clfgmr.cli`):

=====================  ==========================================================  ====
kind                   raised for                                                   exit
=====================  ==========================================================  ====
UsageError             an argument or option value that cannot be used                 2
OutputExistsError      an output that exists and may not be overwritten (no force)    2
InputFileError         an input file (a recorded log) or the data read from it         2
DemonstrationError     demonstrations (arrays) that cannot be learned from             2
GeoError               coordinates or a CRS that cannot be used                        2
ModelFileError         a model file that is missing, corrupt, tampered with, invalid   2
ExportError            C code that cannot be written (e.g. a bad C prefix)             2
SimulationError        a rollout diverged (its state stopped being finite)             2
FitError               the solver failed                                               3
=====================  ==========================================================  ====

Each also derives from the matching built-in (``ValueError``, ``FileExistsError``,
``RuntimeError``), so ``except ValueError`` keeps working. Messages name the file, line and
column where there is one, and never a command-line flag (the CLI adds those).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = [
    "ClfgmrError",
    "UsageError",
    "OutputExistsError",
    "InputFileError",
    "DemonstrationError",
    "GeoError",
    "ModelFileError",
    "ExportError",
    "SimulationError",
    "FitError",
    "FitWarning",
]


class ClfgmrError(Exception):
    """Base class of every error clfgmr raises on purpose."""


class UsageError(ClfgmrError, ValueError):
    """An argument or option value that cannot be used."""


class OutputExistsError(UsageError, FileExistsError):
    """Outputs exist and overwriting them was not allowed.

    ``reason`` is the message without the hint; ``paths`` the existing outputs. ``str(err)``
    adds how to allow it from Python (``force=True``); the CLI names its own flag instead.
    """

    def __init__(self, reason: str, paths: Sequence[str]) -> None:
        super().__init__(f"{reason} (pass force=True to overwrite)")
        self.reason = reason
        self.paths = tuple(paths)


class InputFileError(ClfgmrError, ValueError):
    """An input file (a recorded log) or the data read from it is unusable. The message names
    the file, line/column and the problem."""


class DemonstrationError(InputFileError):
    """Demonstrations that cannot be used (bad shapes, non-finite values, no motion, ...)."""


class GeoError(InputFileError):
    """Coordinates or a CRS that cannot be used."""


class ModelFileError(ClfgmrError, ValueError):
    """A model file is missing, unreadable, corrupt, tampered with or invalid."""


class ExportError(UsageError):
    """The C export cannot be written (bad prefix, an output folder that is a file, ...)."""


class SimulationError(ClfgmrError, ArithmeticError):
    """A rollout diverged: its state stopped being finite (a start far from the data, an absurd
    disturbance or step). Nothing of it is reported as a result."""


class FitError(ClfgmrError, RuntimeError):
    """The solver failed. ``status`` is the stage's status, ``result`` the partial record
    (a :class:`clfgmr.FitResult`, or None)."""

    def __init__(self, message: str, status: str, result: Any = None) -> None:
        super().__init__(message)
        self.status = status
        self.result = result


class FitWarning(UserWarning):
    """The fit stopped early (iteration limit) but improved the objective."""
