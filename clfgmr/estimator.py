"""clfgmr as a scikit-learn estimator: model selection with scikit-learn's own tools.

:class:`GuidanceEstimator` wraps :func:`clfgmr.fit` with scikit-learn's conventions
(``get_params``/``set_params``, ``clone``, ``fit``, ``score``), so that ``GridSearchCV`` with a
group splitter over demonstrations selects K, L and ρ₀ by held-out demonstrations::

    from sklearn.model_selection import GridSearchCV, LeaveOneGroupOut
    X, groups = to_samples(demos)
    search = GridSearchCV(GuidanceEstimator(), {"n_gaussians": [3, 5, 8]}, cv=LeaveOneGroupOut())
    search.fit(X, groups=groups)

``X`` is one row per sample, ``[demo, t, x_1 ... x_d]`` (:func:`to_samples` builds it from
:class:`~clfgmr.Demonstrations`, :func:`from_samples` back): the splitter keeps whole demos
together, and ``fit``/``score`` rebuild the demonstrations from the rows they get. ``score`` is
the negative mean SEA of the reproductions (RK4 from each demo's first point, its dt, its
number of steps; the SEA of :mod:`clfgmr.metrics`), or the negative mean DTW per point for a
state without a plane: higher is better, as scikit-learn expects.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator  # scikit-learn is already a dependency (the GMM warm start)

from ._typing import FloatArray
from .demos import Demonstrations
from .fit import FitOptions, fit
from .metrics import evaluate_demos
from .model import GuidanceModel

__all__ = ["GuidanceEstimator", "to_samples", "from_samples"]


def to_samples(demos: Demonstrations) -> tuple[FloatArray, FloatArray]:
    """Rows ``[demo, t, x_1 ... x_d]`` of every sample, and the demo index of each row (the
    ``groups`` of a scikit-learn splitter)."""
    rows = [np.column_stack([np.full(len(t), i, dtype=float), t, p])
            for i, (p, t) in enumerate(zip(demos.positions, demos.times))]
    x = np.vstack(rows)
    return x, x[:, 0].copy()


def from_samples(x: ArrayLike) -> Demonstrations:
    """The demonstrations of rows ``[demo, t, x_1 ... x_d]`` (in the rows' order within a demo)."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] < 3:
        raise ValueError(f"samples must be rows [demo, t, x_1 ... x_d] (at least 3 columns), got shape {a.shape}")
    ids = a[:, 0]
    order = list(dict.fromkeys(ids.tolist()))  # demos in order of first appearance
    positions = [a[ids == k, 2:] for k in order]
    times = [a[ids == k, 1] for k in order]
    return Demonstrations.from_arrays(positions, times=times, labels=[f"{k:g}" for k in order])


class GuidanceEstimator(BaseEstimator):  # type: ignore[misc]  # scikit-learn ships no type information
    """A scikit-learn estimator of :func:`clfgmr.fit` (see the module docstring).

    Parameters are those of :class:`clfgmr.FitOptions` that model selection varies, with its
    defaults; ``options`` holds any other FitOptions fields. After ``fit``: ``model_`` (the :class:`GuidanceModel`).
    """

    def __init__(self, n_gaussians: int = 5, n_asym: int = 1, rho0: float = 0.2, rest_at_target: bool = True,
                 decay_rate: float | str | None = None, random_state: int | None = 0,
                 options: Mapping[str, Any] | None = None, rho0_data: float | str | None = "auto") -> None:
        self.n_gaussians = n_gaussians
        self.n_asym = n_asym
        self.rho0 = rho0
        self.rho0_data = rho0_data
        self.rest_at_target = rest_at_target
        self.decay_rate = decay_rate
        self.random_state = random_state
        self.options = options

    def fit_options(self) -> FitOptions:
        """The :class:`FitOptions` of the current parameters."""
        return FitOptions(**{**dict(self.options or {}), "n_gaussians": self.n_gaussians, "n_asym": self.n_asym,
                             "rho0": self.rho0, "rho0_data": self.rho0_data, "rest_at_target": self.rest_at_target,
                             "decay_rate": self.decay_rate, "random_state": self.random_state})

    def fit(self, X: ArrayLike | Demonstrations, y: Any = None) -> GuidanceEstimator:  # noqa: N803 (scikit-learn's name)
        """Fit on the demonstrations of ``X`` (rows, or a :class:`Demonstrations`); ``y`` is ignored."""
        demos = X if isinstance(X, Demonstrations) else from_samples(X)
        self.model_: GuidanceModel = fit(demos, self.fit_options())
        return self

    def score(self, X: ArrayLike | Demonstrations, y: Any = None) -> float:  # noqa: N803
        """Negative mean SEA of the reproductions of the demonstrations in ``X`` (negative mean
        DTW per point for a state without a plane)."""
        model = getattr(self, "model_", None)
        if model is None:
            raise ValueError("this GuidanceEstimator is not fitted yet: call fit first")
        demos = X if isinstance(X, Demonstrations) else from_samples(X)
        with np.errstate(all="ignore"):
            scores = evaluate_demos(model, demos)
        values = [s.sea if s.sea is not None else s.dtw_per_point for s in scores]
        finite = [v for v in values if np.isfinite(v)]
        return -float(np.mean(values)) if len(finite) == len(values) else -float("inf")
