"""The fit's record: what each solver stage did and what the fit did (kept with a model and in
its file; :mod:`clfgmr.model` re-exports both)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["StageResult", "FitResult"]


@dataclass(frozen=True)
class StageResult:
    """What one solver stage did (``stage`` is 'clf', 'joint_subsampled' or 'joint').

    ``objective`` is J (internal units, that stage's data) at the returned iterate, projected
    onto the equality constraints; ``history`` J at every Ipopt iteration (not saved in model
    files); ``time`` seconds.
    """

    stage: str
    objective: float
    status: str
    iterations: int
    time: float
    history: tuple[float, ...] = ()


@dataclass(frozen=True)
class FitResult:
    """What the fit did (kept with the model and in its file).

    ``objective_*`` values are J in internal (scaled) units: of GMR alone at the warm start, of
    the closed loop at the warm start, after the CLF pre-fit, and final. ``status`` is the last
    stage's (an Ipopt return status, or ``Stalled`` for the stall rule).
    """

    success: bool
    status: str
    message: str
    iterations: int
    objective_gmr: float
    objective_warm_start: float
    objective_after_clf_prefit: float
    objective: float
    wall_time: float
    stages: tuple[StageResult, ...] = ()

    @property
    def stopped_by(self) -> str:
        """What ended the fit: ``"stall rule"`` (clfgmr's, not an Ipopt status), ``"Levenberg-Marquardt"``
        (clfgmr's loop, ``solver="lm"``) or ``"Ipopt"``."""
        if self.status == "Stalled":
            return "stall rule"
        return "Levenberg-Marquardt" if self.status.startswith("LM_") else "Ipopt"
