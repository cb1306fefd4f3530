"""What a fit reports while it runs (``fit(..., progress=callable)``)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FitProgress"]


@dataclass(frozen=True)
class FitProgress:
    """One progress report: stage ('clf', 'joint_subsampled' or 'joint'), iteration (Ipopt's or the
    Levenberg-Marquardt loop's), J (of that stage's data), seconds since the fit started."""

    stage: str
    iteration: int
    objective: float
    elapsed: float
