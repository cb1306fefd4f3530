"""The fit: one NLP built symbolically in CasADi and solved by Ipopt (paper Algorithm 1).

Minimise ``J = 1/(2 N M) sum |v - f(x)|^2`` over every sample, with the closed-loop field
``f = v_hat + u`` (GMR plus Sontag's correction), jointly over the GMR parameters (priors on the
simplex, means, precisions, regression gains) and the Lyapunov function (``P_0``, ``P_l``,
``mu_l``).

Procedure (:func:`fit`)
-----------------------
1. Scale the data (:class:`clfgmr.demos.Scaling`).
2. Warm start (:mod:`._warm_start`): scikit-learn GMM on ``[x, v]`` (EM from k-means, or from
   :func:`phase_mixture`, pieces along the demos: ``gmm_seeding``), then least-squares experts
   ``(A_k, c_k)`` for its gating (``refit_experts``); ``P_l = I``, ``mu_l = 0`` (the paper's start).
3. CLF pre-fit (``clf_prefit=True``, default): Ipopt over the Lyapunov parameters alone with the
   GMR fixed, so that the correction starts where it is needed instead of fighting the demos.
4. Joint fit: Ipopt over every parameter, first on a subsample (``subsample``), then on all
   data. Constraints (:mod:`._nlp`): priors on the simplex, ``trace(P_0) = d`` (fixes the
   scale of V); after each stage the chosen iterate is projected onto them exactly. With
   ``rest_at_target`` the field rests at the target by its parametrisation (:class:`Layout`).
   Each stage (:mod:`._ipopt`) uses a Gauss-Newton Hessian and a stall rule.

The house of this package: ``_options`` (options, progress record), ``_layout`` (the decision
vector), ``_warm_start``, ``_nlp`` (stages, residual, constraints, projection), ``_ipopt`` (the
driver), ``_procedure`` (:func:`fit` itself). The fit record types (:class:`FitResult`,
:class:`StageResult`) travel with the model and are defined in :mod:`clfgmr.model`.
"""

from ..errors import FitError, FitWarning
from ..model import FitResult, StageResult
from ._layout import Layout
from ._nlp import objective_function
from ._options import FAITHFUL, GMM_SEEDINGS, PAPER, SOLVERS, FitOptions
from ._procedure import fit
from ._progress import FitProgress
from ._warm_start import phase_mixture

__all__ = [
    "fit",
    "FitOptions",
    "PAPER",
    "FAITHFUL",
    "FitProgress",
    "FitResult",
    "StageResult",
    "FitError",
    "FitWarning",
    "Layout",
    "objective_function",
    "phase_mixture",
    "GMM_SEEDINGS",
    "SOLVERS",
]
