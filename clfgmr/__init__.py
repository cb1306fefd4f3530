"""clfgmr: provably convergent guidance fields learned from demonstrations.

GMR velocity field + WSAQF control Lyapunov function + Sontag's universal formula, fitted
jointly with CasADi/Ipopt (Becerra-Mora, Acosta, Rodriguez Castano: *Learning port maneuvers
from data for automatic guidance of Unmanned Surface Vehicles*).

>>> from clfgmr import Demonstrations, fit, load_model          # doctest: +SKIP
>>> model = fit(Demonstrations.from_arrays(positions, dt=0.1))   # doctest: +SKIP
"""

from .demos import DemonstrationError, Demonstrations, Scaling
from .fit import FitError, FitOptions, FitProgress, FitResult, FitWarning, fit
from .io import ModelFileError
from .model import GuidanceModel, load_model

__version__ = "0.1.0"

__all__ = [
    "Demonstrations",
    "DemonstrationError",
    "Scaling",
    "fit",
    "FitOptions",
    "FitProgress",
    "FitResult",
    "FitError",
    "FitWarning",
    "GuidanceModel",
    "load_model",
    "ModelFileError",
    "__version__",
]
