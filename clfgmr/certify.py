"""A certificate for a fitted model: its structural facts, and sampled checks of what they promise.

:func:`certify` evaluates the model (and optionally its generated C) on many states and returns
a :class:`Certificate` of :class:`Check` results, each with the formula it checks, the worst
value found, the limit, and the worst state. Sampled states: uniform over three times the data
box (centred on it; the box the fit recorded, else the scaling's extent round the target; a polar state's distance folded at 0) and
on spheres round the target at 10⁻¹ ... 10⁻⁶ of the scale. Nothing here prints.

Checks (``x ≠ 0``; physical units, ``s(x) = |f| / |v_gmr + u|`` the envelope factor):

* ``energy``: ``V(x) > 0``;
* ``decrease``: ``dV/dt = ∇V·f < 0`` (where ``V`` is above 1e-200, below which doubles underflow);
* ``rate`` (with a decay rate λ): ``dV/dt ≤ −s(x) λ V (1 − 1e-9)``;
* ``rest`` (with rest at the target): ``|f(0)| ≤ 1e-9 ×`` the velocity scale;
* ``speed`` (with an envelope): ``|f_g(x)| ≤ c_g (1 + 1e-12)`` for each group ``g``;
* ``step`` (with a control period ``h``): ``h ‖∂f/∂x‖₂ ≤ 2`` (explicit Euler) — ``‖∂f/∂x‖₂``
  bounds the spectral radius, so this is a sufficient condition for a stable step on the
  linearisation, reported with the largest stable steps of Euler (2/‖J‖) and RK4 (2.78/‖J‖);
* ``c_export`` (with a C export folder): the compiled example program against the model,
  ``max |f_C − f| ≤ 1e-12 (1 + |f|)`` and ``|V_C − V| ≤ 1e-12 (1 + V)`` (it prints both);
* with no-go zones (``model.no_go``), ``decrease`` and ``rate`` are checked on the guidance
  before the modulation ``M`` (which keeps out of the zones and may climb V near them), and two
  checks of ``M`` itself: ``no_go_speed``, ``|M f|_plane ≤ |f|_plane (1 + 1e-12)`` (never
  faster), and ``no_go_barrier``, ``∇h·M f ≥ −(h / h_i) |f| |∇h|`` wherever ``0 ≤ h < h_i``
  (the barrier ``h`` of :func:`clfgmr.modulation.barrier`, ``h_i`` the influence distance): the
  normal speed towards the zones vanishes at ``h = 0``, so the flow cannot cross it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ._threads import threads
from ._typing import FloatArray
from .codegen import compile_c
from .errors import InputFileError
from .model import GuidanceModel
from .modulation import barrier

__all__ = ["Check", "Certificate", "certify", "data_box", "summary_lines", "stored_certificate", "MIN_POINTS",
           "FIT_POINTS"]

#: The fewest sampled states a certificate uses.
MIN_POINTS = 1000
#: States of the cheap certificate that ``clfgmr fit`` stores in the model (``metadata["certificate"]``).
FIT_POINTS = 10_000


@dataclass(frozen=True)
class Check:
    """One sampled check: ``passed`` when ``value`` is within ``limit`` (see the module docstring)."""

    name: str
    formula: str
    passed: bool
    value: float
    limit: float
    worst_state: tuple[float, ...] | None = None
    note: str = ""


@dataclass(frozen=True)
class Certificate:
    """The structural facts of a model and the sampled checks of what they promise."""

    facts: dict[str, Any]
    checks: tuple[Check, ...]
    n_points: int
    box: tuple[tuple[float, ...], tuple[float, ...]]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)

    def record(self) -> dict[str, Any]:
        """The short form a model keeps (``metadata["certificate"]``): passed, failed check
        names, each check's value (None where not finite)."""
        return {"passed": self.passed, "n_points": self.n_points, "failed": [c.name for c in self.failed],
                "values": {c.name: (c.value if math.isfinite(c.value) else None) for c in self.checks}}

    def to_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "facts": self.facts, "n_points": self.n_points,
                "box": {"lo": list(self.box[0]), "hi": list(self.box[1])},
                "checks": [asdict(c) for c in self.checks], **self.extra}


def data_box(model: GuidanceModel) -> tuple[FloatArray, FloatArray]:
    """The demonstrations' bounding box the fit recorded (``metadata["data_box"]``), else the
    scaling's extent round the target."""
    doc = model.metadata.get("data_box")
    if isinstance(doc, dict) and "lo" in doc and "hi" in doc:
        lo, hi = np.asarray(doc["lo"], dtype=float), np.asarray(doc["hi"], dtype=float)
        if lo.shape == hi.shape == (model.n_dims,) and np.all(np.isfinite(lo)) and np.all(hi >= lo):
            return lo, hi
    s = np.asarray(model.scaling.position_scale, dtype=float)
    return -s, s


def _states(model: GuidanceModel, n_points: int, seed: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    lo, hi = data_box(model)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-9) * 3.0
    rng = np.random.default_rng(seed)
    wide = centre + rng.uniform(-1, 1, (n_points, model.n_dims)) * half
    radial = model.state.radial
    if radial is not None:  # a distance is never negative: fold the box at 0
        wide[:, radial] = np.abs(wide[:, radial])
    n_near = max(60, n_points // 10)
    directions = rng.normal(size=(n_near, model.n_dims))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = np.asarray(model.scaling.position_scale, dtype=float) * 10.0 ** -rng.integers(1, 7, (n_near, 1))
    near = directions * radii
    return np.vstack([wide, near]), centre - half, centre + half


def _derivatives(model: GuidanceModel) -> ca.Function:
    """x -> (dV/dt = grad V . f, df/dx), physical units."""
    x = ca.SX.sym("x", model.n_dims)
    e = model.expressions(x)
    vdot = ca.dot(ca.gradient(e["V"], x), e["v"])
    return ca.Function("clfgmr_certify", [x], [vdot, ca.jacobian(e["v"], x)])


def _worst(states: FloatArray, k: int) -> tuple[float, ...]:
    return tuple(float(v) for v in states[k])


def certify(model: GuidanceModel, *, n_points: int = 100_000, seed: int = 0, control_period: float | None = None,
            c_dir: str | Path | None = None) -> Certificate:
    """Check ``model`` on ``n_points`` states over three times its data box and near the target
    (see the module docstring); with ``c_dir`` (a folder written by :func:`clfgmr.codegen.export_c`)
    also the generated C."""
    if n_points < MIN_POINTS:
        raise ValueError(f"n_points must be at least {MIN_POINTS}, got {n_points!r}")
    if control_period is not None and not (math.isfinite(control_period) and control_period > 0):
        raise ValueError(f"control_period must be > 0, got {control_period!r}")
    states, lo, hi = _states(model, n_points, seed)
    base = model if model.no_go is None else dataclasses.replace(model, no_go=None)  # V decreases along base's f
    with np.errstate(all="ignore"):
        ev = model.evaluate(states)
        vdot_dm, _ = _derivatives(base).map(states.shape[0], "thread", threads())(ca.DM(states.T))
        _, jac_dm = _derivatives(model).map(states.shape[0], "thread", threads())(ca.DM(states.T))
    vdot = np.array(vdot_dm).reshape(-1)
    # the mapped Jacobian is (d, d n): block k is df/dx at state k
    jac = np.array(jac_dm).reshape(model.n_dims, states.shape[0], model.n_dims).transpose(1, 0, 2)
    f, v = ev["v"], ev["V"]
    checks: list[Check] = []

    k = int(np.argmin(v))
    checks.append(Check("energy", "V(x) > 0", bool(v[k] > 0), float(v[k]), 0.0, _worst(states, k)))
    live = v > 1e-200
    masked = np.where(live, vdot, -np.inf)
    k = int(np.argmax(masked))
    before = " (f before the no-go modulation)" if model.no_go is not None else ""
    checks.append(Check("decrease", "dV/dt = grad V . f < 0" + before, bool(masked[k] < 0), float(masked[k]), 0.0,
                        _worst(states, k), f"{int(np.sum(~live))} states with V <= 1e-200 skipped"))
    f_base = f if model.no_go is None else base.evaluate(states)["v"]
    if model.decay_rate is not None:
        loop = ev["v_gmr"] + ev["u"]
        with np.errstate(all="ignore"):
            s = np.linalg.norm(f_base, axis=1) / np.linalg.norm(loop, axis=1)
            ratio = np.where(live & np.isfinite(s) & (s > 0), -vdot / (s * model.decay_rate * v), np.inf)
        k = int(np.argmin(ratio))
        checks.append(Check("rate", "dV/dt <= -s(x) lambda V", bool(ratio[k] >= 1 - 1e-9), float(ratio[k]), 1.0,
                            _worst(states, k), f"lambda = {model.decay_rate:g}/s; value = min -dV/dt / (s lambda V)"))
    if model.rest_at_target or model.rest_radius is not None or model.metadata.get("fit_options", {}).get("rest_at_target"):
        f0 = float(np.max(np.abs(model.velocity(np.zeros((1, model.n_dims))))))
        limit = 1e-9 * float(np.max(model.scaling.velocity_scale))
        checks.append(Check("rest", "|f(0)| <= 1e-9 velocity scale", bool(f0 <= limit), f0, limit, (0.0,) * model.n_dims))
    if model.envelope is not None:
        for g, c in zip(model.envelope.groups, model.envelope.limits):
            speed = np.linalg.norm(f[:, list(g)], axis=1)
            k = int(np.argmax(speed))
            checks.append(Check(f"speed{list(g)}", f"|f_{list(g)}| <= c", bool(speed[k] <= c * (1 + 1e-12)),
                                float(speed[k]), float(c), _worst(states, k)))
    if model.no_go is not None:
        checks += _no_go_checks(model, states, f, f_base)
    norms = np.linalg.norm(jac, ord=2, axis=(1, 2))
    norms = np.where(np.isfinite(norms), norms, np.inf)
    k = int(np.argmax(norms))
    steps = {"jacobian_norm_max": float(norms[k]), "euler_stable_step_s": 2.0 / float(norms[k]),
             "rk4_stable_step_s": 2.785 / float(norms[k])}
    if control_period is not None:
        checks.append(Check("step", "h |df/dx|_2 <= 2 (explicit Euler)", bool(control_period * norms[k] <= 2.0),
                            float(control_period * norms[k]), 2.0, _worst(states, k),
                            f"h = {control_period:g} s; largest stable step: Euler {steps['euler_stable_step_s']:.3g} s, "
                            f"RK4 {steps['rk4_stable_step_s']:.3g} s"))
    extra: dict[str, Any] = {"steps": steps}
    if c_dir is not None:
        checks.append(_check_c(model, Path(c_dir), states[:: max(1, states.shape[0] // 2000)]))
    facts = _facts(model)
    return Certificate(facts, tuple(checks), int(states.shape[0]),
                       (tuple(float(a) for a in lo), tuple(float(b) for b in hi)), extra)


def _no_go_checks(model: GuidanceModel, states: FloatArray, f: FloatArray, f_base: FloatArray) -> list[Check]:
    """``no_go_speed`` and ``no_go_barrier`` of the module docstring."""
    term = model.no_go
    assert term is not None
    i, j = term.components
    plane = [i, j]
    speed, speed_base = np.linalg.norm(f[:, plane], axis=1), np.linalg.norm(f_base[:, plane], axis=1)
    excess = np.where(np.isfinite(speed_base), speed - speed_base * (1 + 1e-12), -np.inf)
    k = int(np.argmax(excess))
    out = [Check("no_go_speed", "|M f|_plane <= |f|_plane", bool(excess[k] <= 0), float(speed[k]), float(speed_base[k]),
                 _worst(states, k))]
    pe, pn = ca.SX.sym("e", 1, states.shape[0]), ca.SX.sym("n", 1, states.shape[0])
    h_fn = ca.Function("clfgmr_barrier", [pe, pn], list(barrier(pe, pn, term.segments, term.clearance, term.berth_radius,
                                                                      term.ramp, term.sigma, term.margin, term.influence)))
    h, he, hn = (np.array(v).reshape(-1) for v in h_fn(states[:, i], states[:, j]))
    band = (h >= 0) & (h < term.influence) & np.isfinite(speed_base)
    slack = he * f[:, i] + hn * f[:, j] + (h / term.influence) * speed_base * np.hypot(he, hn)
    slack = np.where(band, slack, np.inf)
    k = int(np.argmin(slack))
    tol = -1e-9 * (1.0 + float(np.nanmax(np.where(band, speed_base, 0.0)))) if band.any() else 0.0
    out.append(Check("no_go_barrier", "grad h . M f >= -(h / h_i) |f| |grad h|  for 0 <= h < h_i",
                     bool(slack[k] >= tol), float(slack[k]) if band.any() else 0.0, 0.0,
                     _worst(states, k) if band.any() else None, f"{int(band.sum())} states within h_i of the barrier"))
    return out


def _facts(model: GuidanceModel) -> dict[str, Any]:
    """What holds by construction, with the numbers it rests on."""
    eig0 = np.linalg.eigvalsh(np.asarray(model.p0, dtype=float))
    eig_l = [np.linalg.eigvalsh(np.asarray(p, dtype=float)).tolist() for p in model.p_asym]
    return {
        "p0_eigenvalues": eig0.tolist(),
        "p_asym_eigenvalues": eig_l,
        "spd": bool(eig0.min() > 0 and all(min(e) > 0 for e in eig_l)),
        # V = W(tau(x)): tau is a diffeomorphism fixing the target when every layer's bound is below 1
        "warp_lipschitz_bounds": model.warp.lipschitz_bounds() if model.warp is not None else None,
        "rho0": model.rho0,
        "rho0_data": model.rho0_data,
        "rho0_data_rule": model.rho0_data_rule if model.rho0_data is not None else None,
        "decay_rate_per_s": model.decay_rate,
        "speed_envelope": model.envelope.to_dict() if model.envelope is not None else None,
        "disturbance_margin": model.margin.to_dict() if model.margin is not None else None,
        "corridor_pull": model.pull.summary() if model.pull is not None else None,
        "control_step": model.control_step.to_dict() if model.control_step is not None else None,
        "no_go": model.no_go.summary() if model.no_go is not None else None,
        "rest_at_target": bool(model.metadata.get("fit_options", {}).get("rest_at_target", False)),
        "rest_radius": model.rest_radius,
    }


def _check_c(model: GuidanceModel, folder: Path, states: FloatArray) -> Check:
    """Compile the exported example program and compare its velocities and energies with the model's."""
    manifest_path = folder / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        prefix = str(manifest["prefix"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputFileError(f"{manifest_path}: not a clfgmr C export (no readable manifest with a prefix: {err})") from err
    with tempfile.TemporaryDirectory() as tmp:
        try:
            exe = compile_c([folder / "main.c", folder / f"{prefix}.c"], Path(tmp) / "demo")
        except RuntimeError as err:
            return Check("c_export", "the C example program compiles", False, math.inf, 0.0, None, str(err)[:300])
        text = "\n".join(" ".join(repr(float(v)) for v in s) for s in states) + "\n"
        proc = subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=300, check=False)
    if proc.returncode != 0:
        return Check("c_export", "the C example program runs", False, math.inf, 0.0, None, proc.stderr.strip()[:300])
    try:
        rows = np.array([[float(t) for t in line.split()] for line in proc.stdout.strip().splitlines()])
    except ValueError:
        rows = np.zeros((0, 0))
    if rows.shape != (states.shape[0], model.n_dims + 1):
        return Check("c_export", "the C example program prints one velocity and V per state", False, math.inf, 0.0, None,
                     f"got output of shape {rows.shape} for {states.shape[0]} states")
    ref = model.evaluate(states)
    want = np.column_stack([ref["v"], ref["V"]])  # the program prints both: a corrupted energy shows too
    dev = np.abs(rows - want) / (1 + np.abs(want))
    k = int(np.unravel_index(np.argmax(dev), dev.shape)[0])
    worst = float(np.max(dev))
    return Check("c_export", "max |f_C - f| / (1 + |f|) and |V_C - V| / (1 + |V|) <= 1e-12", bool(worst <= 1e-12), worst,
                 1e-12, _worst(states, k), f"{states.shape[0]} states through {folder / 'main.c'}")


def stored_certificate(model: GuidanceModel) -> dict[str, Any] | None:
    """The certificate record ``clfgmr fit`` stored in the model, or None (older models, or
    models not fitted through the command line)."""
    doc = model.metadata.get("certificate")
    if doc is None:
        return None
    if not (isinstance(doc, dict) and isinstance(doc.get("passed"), bool) and isinstance(doc.get("failed", []), list)):
        raise InputFileError(f"the model's metadata 'certificate' is not a certificate record: {doc!r:.200}")
    return doc


def summary_lines(cert: Certificate) -> Sequence[str]:
    """The certificate as text lines (for the command line)."""
    lines = [f"{'check':<14s} {'passed':<7s} {'value':>12s} {'limit':>12s}  formula"]
    for c in cert.checks:
        lines.append(f"{c.name:<14s} {'yes' if c.passed else 'NO':<7s} {c.value:12.4g} {c.limit:12.4g}  {c.formula}"
                     + (f"  ({c.note})" if c.note else ""))
        if not c.passed and c.worst_state is not None:
            lines.append(f"{'':<14s} worst state: ({', '.join(f'{v:.6g}' for v in c.worst_state)})")
    return lines
