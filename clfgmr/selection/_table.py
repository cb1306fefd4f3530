"""The table of a sweep: one row per configuration, the rule that chooses, the outputs."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._files import atomic_write, check_writable, write_csv
from ..demos import Demonstrations
from ..fit import FitOptions
from ..model import GuidanceModel
from ..modelfile import model_from_document
from ..state import StateSpace

__all__ = ["Selection", "RULE", "TIE_TOLERANCE", "n_parameters", "summarise", "choose", "write_outputs",
           "jsonable"]

#: Relative margin within which two mean held-out scores count as tied (the smaller model wins).
TIE_TOLERANCE = 0.02

RULE = ("lowest mean held-out SEA (DTW per point without a plane) among the configurations whose fits all "
        "succeeded and whose full fit converges from every random start; within "
        f"{TIE_TOLERANCE:.0%} of it, the fewest parameters")


def jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def n_parameters(n_dims: int, n_gaussians: int, n_asym: int) -> int:
    """The numbers that make a model: the GMM over [x, v] (priors, means, symmetric
    covariances) and the WSAQF (symmetric P_0 and P_l, the centres mu_l) — what "smaller
    model" means in the rule."""
    d2 = 2 * n_dims
    sym = n_dims * (n_dims + 1) // 2
    return n_gaussians * (1 + d2 + d2 * (d2 + 1) // 2) + (n_asym + 1) * sym + n_asym * n_dims


@dataclass
class Selection:
    """The outcome of :func:`select`: one row per configuration, the chosen one and its model."""

    configs: list[dict[str, Any]]
    rows: list[dict[str, Any]]
    chosen: int | None
    model: GuidanceModel | None
    rule: str = RULE
    note: str = ""
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    wall_time_s: float = 0.0
    from_cache: int = 0
    score_name: str = "SEA"  # what heldout_score_* measures ("SEA", or "DTW per point" without a plane)

    @property
    def chosen_config(self) -> dict[str, Any] | None:
        return None if self.chosen is None else dict(self.configs[self.chosen])

    def to_csv(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """The table as CSV (one row per configuration; empty cells for missing values)."""
        header = list(self.rows[0]) if self.rows else []
        return write_csv(path, header, [["" if r[h] is None else r[h] for h in header] for r in self.rows], force=force)

    def to_markdown(self, units: str = "") -> str:
        """The table as Markdown, the chosen row in bold, then the rule."""
        cols = [c for c in self.rows[0] if c != "error"] + ["error"] if self.rows else []
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for i, r in enumerate(self.rows):
            cells = [_cell(r[c]) for c in cols]
            if i == self.chosen:
                cells = [f"**{c}**" if c else c for c in cells]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"Rule: {self.rule}." + (f" {self.note}" if self.note else "")]
        if units:
            lines.append(units)
        return "\n".join(lines) + "\n"


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v and len(v) == len(values) else None


def summarise(demos: Demonstrations, configs: list[dict[str, Any]], options: list[FitOptions],
               slots: list[tuple[int, int | None, str]], records: dict[str, dict[str, Any]], state: StateSpace,
               wall: float, from_cache: int) -> Selection:
    d = demos.n_dims
    use_sea = state.plane is not None
    rows: list[dict[str, Any]] = []
    models: list[dict[str, Any] | None] = []
    for ci, (config, opt) in enumerate(zip(configs, options)):
        recs = {fold: records.get(key, {"error": "not run"}) for c, fold, key in slots if c == ci}
        held = [recs[i] for i in range(demos.n_demos)]
        full = recs[None]
        errors = [f"{'full fit' if f is None else 'without ' + demos.labels[f]}: {r['error']}"
                  for f, r in recs.items() if "error" in r]
        scores = [r.get("sea") if use_sea else r.get("dtw_per_point") for r in held]
        ratio = [r["arrival_time_s"] / r["duration_s"] if r.get("arrival_time_s") is not None and r.get("duration_s")
                 else None for r in held]
        row: dict[str, Any] = {
            **{k: jsonable(v) for k, v in config.items()},
            "n_parameters": n_parameters(d, opt.n_gaussians, opt.n_asym),
            "heldout_score_mean": _mean(scores),
            "heldout_score_min": min((s for s in scores if s is not None), default=None),
            "heldout_score_max": max((s for s in scores if s is not None), default=None),
            "heldout_dtw_per_point_mean": _mean([r.get("dtw_per_point") for r in held]),
            "heldout_arrival_ratio_max": max((x for x in ratio if x is not None), default=None)
            if all(x is not None for x in ratio) else None,
            "heldout_end_distance_max": max((r["end_distance"] for r in held if r.get("end_distance") is not None),
                                            default=None),
            "convergence": full.get("convergence"),
            "objective_full": full.get("objective"),
            "fit_time_s_full": full.get("fit_time_s"),
            "warnings": sum(len(r.get("warnings", ())) for r in recs.values()),
            "error": "; ".join(errors) if errors else None,
        }
        for i, s in enumerate(scores):
            row[f"heldout_score_{demos.labels[i]}"] = s
        rows.append(row)
        models.append(full.get("model") if not errors else None)
    chosen, note = choose(rows)
    model = None
    if chosen is not None:
        doc = models[chosen]
        model = model_from_document(doc, "the sweep's full fit") if doc is not None else None
    return Selection(configs, rows, chosen, model, RULE, note, records, wall, from_cache,
                     "SEA" if use_sea else "DTW per point")


def choose(rows: list[dict[str, Any]]) -> tuple[int | None, str]:
    ok = [i for i, r in enumerate(rows) if r["error"] is None and r["heldout_score_mean"] is not None
          and r["convergence"] is not None]
    if not ok:
        return None, "No configuration could be scored (every one has an error)."
    best_conv = max(rows[i]["convergence"] for i in ok)
    note = ""
    if best_conv < 1.0:
        note = (f"No configuration converges from every random start: the best fraction, {best_conv:.1%}, "
                "was taken first.")
    pool = [i for i in ok if rows[i]["convergence"] == best_conv]
    best = min(rows[i]["heldout_score_mean"] for i in pool)
    tied = [i for i in pool if rows[i]["heldout_score_mean"] <= best * (1 + TIE_TOLERANCE)]
    return min(tied, key=lambda i: (rows[i]["n_parameters"], rows[i]["heldout_score_mean"], i)), note


def write_outputs(selection: Selection, directory: str | os.PathLike[str], *, force: bool = False,
                  units: str = "") -> dict[str, Path]:
    """``sweep.csv`` and ``sweep.md`` in ``directory`` (refusing to overwrite unless ``force``)."""
    out = Path(directory)
    paths = {"csv": out / "sweep.csv", "markdown": out / "sweep.md"}
    for p in paths.values():
        check_writable(p, force)
    selection.to_csv(paths["csv"], force=force)
    atomic_write(paths["markdown"], selection.to_markdown(units), force=force)
    return paths
