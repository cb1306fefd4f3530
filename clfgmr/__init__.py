"""clfgmr: provably convergent guidance fields learned from demonstrations.

GMR velocity field + WSAQF control Lyapunov function + Sontag's universal formula, fitted
jointly with CasADi/Ipopt (Becerra-Mora, Acosta, Rodriguez Castano: *Learning port maneuvers
from data for automatic guidance of Unmanned Surface Vehicles*).

>>> from clfgmr import Demonstrations, fit, save_model, load_model   # doctest: +SKIP
>>> model = fit(Demonstrations.from_arrays(positions, dt=0.1))        # doctest: +SKIP
>>> save_model(model, "model.json")                                   # doctest: +SKIP

Vessel logs, geodesy and preprocessing: :mod:`clfgmr.vessel`; metrics, rollouts with
disturbances, figures and the C export: :mod:`clfgmr.metrics`, :mod:`clfgmr.simulate`,
:mod:`clfgmr.plot`, :mod:`clfgmr.codegen`; the command line: :mod:`clfgmr.cli`.
"""

from ._version import __version__
from .demos import Demonstrations, Scaling
from .errors import (
    ClfgmrError,
    DemonstrationError,
    ExportError,
    FitError,
    FitWarning,
    GeoError,
    InputFileError,
    ModelFileError,
    OutputExistsError,
    SimulationError,
    UsageError,
)
from .fit import FitOptions, FitProgress, fit
from .model import ControlStep, CorridorPull, DisturbanceMargin, FitResult, GuidanceModel, NoGoModulation, SpeedEnvelope, StageResult
from .modelfile import load_model, model_hash, save_model
from .state import Frame, StateSpace, Target

__all__ = [
    "Demonstrations",
    "Scaling",
    "fit",
    "FitOptions",
    "FitProgress",
    "FitResult",
    "StageResult",
    "GuidanceModel",
    "SpeedEnvelope",
    "DisturbanceMargin",
    "CorridorPull",
    "ControlStep",
    "NoGoModulation",
    "StateSpace",
    "Frame",
    "Target",
    "save_model",
    "load_model",
    "model_hash",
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
    "__version__",
    "GuidanceEstimator",
    "select",
]

#: Names the package front gives on first use (PEP 562): the estimator needs ``sklearn.base``
#: (0.7 s to import) and the selection its own module; ``import clfgmr`` stays light.
_LAZY = {"GuidanceEstimator": "estimator", "select": "selection"}


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'clfgmr' has no attribute {name!r}")
    import importlib  # standard library: the lazy names are resolved here, on first use

    value = getattr(importlib.import_module(f"clfgmr.{module}"), name)
    globals()[name] = value
    return value
