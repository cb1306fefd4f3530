"""SIMULATED pilot logs of a ~10 m boat entering a harbour (the bundled example; not real data).

No real port-maneuver logs are public, so clfgmr ships simulated ones with the features of real
ones: a vessel with inertia and drift, a human-like pilot, a current, GNSS and compass noise.
Regenerate the bundled files with ``python -m problems.port.generator`` from the repository root
(deterministic:
seeded, and the output is rounded, so the same files come out).

Vessel: Fossen's 3-DOF maneuvering model (T. I. Fossen, *Handbook of Marine Craft
Hydrodynamics and Motion Control*, 2nd ed., Wiley 2021, ch. 6-7), in the horizontal plane with
the velocity ``nu_r = [u, v, r]`` relative to the water and an irrotational current ``V_c``::

    eta_dot = R(psi) nu_r + [V_c,N, V_c,E, 0]                 eta = [north, east, psi]
    M nu_r_dot + C(nu_r) nu_r + D(nu_r) nu_r = tau             tau = [T, 0, N]

    M = diag(m11, m22, m33)          (rigid body + added mass, decoupled, CG at the origin)
    C(nu) = [[0, 0, -m22 v], [0, 0, m11 u], [m22 v, -m11 u, 0]]
    D(nu) = diag(Xu + Xuu |u|, Yv + Yvv |v|, Nr + Nrr |r|)

with values for a 10 m, 4 t planing-hull workboat (``VESSEL``): about 3.2 m/s at 55 % thrust,
a turning circle of a few boat lengths. Thrust and yaw moment saturate and have first-order
actuator lags.

Pilot: line-of-sight waypoint following (Fossen ch. 12) towards a lookahead point on the
current leg, a PD heading loop and a speed schedule that slows down near the berth; a human
reaction delay (0.6-0.9 s), steering noise (Ornstein-Uhlenbeck) and a slightly different
lookahead per run.

Environment: a current of ~0.25 m/s setting east-south-east (as in the Strait of Gibraltar), with
slow fluctuations; GNSS fixes with 0.7 m white noise plus a 0.3 m first-order Gauss-Markov bias
(60 s), a compass with 1 degree noise; logged at 10 Hz.

Scene (local east/north metres from the berth, placed at Ceuta harbour): three starts outside the
harbour to the north-east, through the entrance between the breakwaters, to one berth. The
``engine_off`` scenario is a fourth run with the engine off between 120 s and 170 s (the boat
drifts with the current), then the pilot takes over again.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clfgmr._typing import FloatArray
from clfgmr.vessel.geo import LocalFrame

#: The package's data folder: what ``clfgmr demo`` reads (shipped in the wheel).
DATA_DIR = Path(__file__).resolve().parents[2] / "clfgmr" / "data"
SEED = 20261215
#: Where the scene is placed (a berth in Ceuta's harbour; ETRS89 / UTM zone 30N).
BERTH_LAT, BERTH_LON = 35.8918, -5.3142
CRS = "EPSG:25830"
RATE_HZ = 10.0


@dataclass(frozen=True)
class Vessel:
    m11: float = 4400.0  # kg      (m - X_udot)
    m22: float = 6500.0  # kg      (m - Y_vdot)
    m33: float = 32000.0  # kg m^2 (Iz - N_rdot)
    xu: float = 120.0  # N s/m
    xuu: float = 330.0  # N s^2/m^2
    yv: float = 1800.0
    yvv: float = 3200.0
    nr: float = 9000.0  # N m s
    nrr: float = 21000.0
    max_thrust: float = 6500.0  # N
    max_moment: float = 16000.0  # N m
    thrust_lag: float = 1.5  # s
    moment_lag: float = 0.6  # s


VESSEL = Vessel()

#: Waypoints (east, north) in metres from the berth: off the entrance, the entrance between the
#: breakwaters (it opens to the east), the inner basin; then the berth at the origin.
APPROACH = (540.0, 210.0)
ENTRANCE = (350.0, 150.0)
INNER = (130.0, 60.0)
STARTS = ((700.0, 650.0, 200.0), (800.0, 560.0, 215.0), (610.0, 720.0, 190.0))  # east, north, true heading
#: Pilot's heading loop: yaw moment / max = clip(KP * heading error [rad] - KD * yaw rate [rad/s]).
PILOT_KP, PILOT_KD = 0.5, 3.0
#: The log ends when the boat is alongside: within this distance of the berth, or at its
#: closest approach once within twice this distance (the offline correction does the rest).
ALONGSIDE_M = 2.5


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _dynamics(state: FloatArray, tau: FloatArray, current: FloatArray, p: Vessel) -> FloatArray:
    """d/dt of [north, east, psi, u, v, r] (psi clockwise from north, radians)."""
    _, _, psi, u, v, r = state
    c, s = math.cos(psi), math.sin(psi)
    north_dot = c * u - s * v + current[0]
    east_dot = s * u + c * v + current[1]
    du = (tau[0] + p.m22 * v * r - (p.xu + p.xuu * abs(u)) * u) / p.m11
    dv = (-p.m11 * u * r - (p.yv + p.yvv * abs(v)) * v) / p.m22
    dr = (tau[1] - (p.m22 - p.m11) * u * v - (p.nr + p.nrr * abs(r)) * r) / p.m33
    return np.array([north_dot, east_dot, r, du, dv, dr])


def simulate_run(start: tuple[float, float, float], rng: np.random.Generator, *, engine_off: tuple[float, float] | None = None,
                 max_time: float = 900.0) -> dict[str, FloatArray]:
    """One maneuver. Returns true and measured tracks sampled at RATE_HZ (local metres, degrees)."""
    p = VESSEL
    h = 0.02  # integration step, s
    sample_every = int(round(1 / (RATE_HZ * h)))
    delay_steps = int(round(rng.uniform(0.6, 0.9) / h))
    lookahead = rng.uniform(35.0, 55.0)
    cruise = rng.uniform(3.0, 3.5)
    waypoints = [np.array(start[:2]), np.array(APPROACH) + rng.normal(0, 12, 2), np.array(ENTRANCE) + rng.normal(0, 5, 2),
                 np.array(INNER) + rng.normal(0, 4, 2), np.zeros(2)]
    psi0 = math.radians(start[2])
    state = np.array([start[1], start[0], psi0, cruise * 0.9, 0.0, 0.0])
    tau = np.zeros(2)
    cmd_buffer = [np.zeros(2)] * delay_steps
    steer_noise = 0.0
    current_base = np.array([-0.10, 0.23])  # north, east (m/s): 0.25 m/s setting ESE
    current_phase = rng.uniform(0, 2 * math.pi, 2)
    leg = 1
    out_t, out_ne, out_psi = [], [], []
    t = 0.0
    step = 0
    closest = math.inf
    while t < max_time:
        current = current_base * (1 + 0.2 * np.sin(2 * math.pi * t / np.array([240.0, 410.0]) + current_phase))
        east, north, psi = state[1], state[0], state[2]
        pos = np.array([east, north])
        # leg switching: next waypoint once within 30 m of the current one (not for the berth)
        while leg < len(waypoints) - 1 and np.linalg.norm(waypoints[leg] - pos) < 30.0:
            leg += 1
        a, b = waypoints[leg - 1], waypoints[leg]
        seg = b - a
        seg_len = float(np.linalg.norm(seg))
        along = float(np.clip(np.dot(pos - a, seg) / seg_len, 0, seg_len))
        dist_target = float(np.linalg.norm(pos))
        look = min(lookahead, max(4.0, 0.5 * dist_target)) if leg == len(waypoints) - 1 else lookahead
        aim = a + seg / seg_len * min(seg_len, along + look)
        course = math.atan2(aim[0] - east, aim[1] - north)
        steer_noise += h * (-steer_noise / 3.0) + math.sqrt(h) * 0.02 * rng.normal()
        heading_err = _wrap(course - psi + steer_noise)
        speed_goal = min(cruise, math.sqrt(2 * 0.035 * dist_target))  # brake at ~0.035 m/s^2
        moment_cmd = p.max_moment * np.clip(PILOT_KP * heading_err - PILOT_KD * state[5], -1, 1)
        thrust_cmd = np.clip(p.xu * speed_goal + p.xuu * speed_goal**2 + 3000.0 * (speed_goal - state[3]), -0.4 * p.max_thrust,
                             p.max_thrust)
        cmd_buffer.append(np.array([thrust_cmd, moment_cmd]))
        delayed = cmd_buffer.pop(0)
        off = engine_off is not None and engine_off[0] <= t < engine_off[1]
        goal = np.zeros(2) if off else delayed
        tau = tau + h * (goal - tau) / np.array([p.thrust_lag, p.moment_lag])
        # RK4 with the force held over the step
        k1 = _dynamics(state, tau, current, p)
        k2 = _dynamics(state + h / 2 * k1, tau, current, p)
        k3 = _dynamics(state + h / 2 * k2, tau, current, p)
        k4 = _dynamics(state + h * k3, tau, current, p)
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
        step += 1
        if step % sample_every == 0:
            out_t.append(t)
            out_ne.append((state[1], state[0]))
            out_psi.append(state[2])
        # alongside: within ALONGSIDE_M, or at the closest approach once within twice that
        if dist_target < ALONGSIDE_M or (dist_target < 2 * ALONGSIDE_M and dist_target > closest + 0.05):
            break
        closest = min(closest, dist_target)
    t_arr = np.array(out_t)
    true_en = np.array(out_ne)
    psi = np.unwrap(np.array(out_psi))
    n = t_arr.size
    # sensors: GNSS white noise + Gauss-Markov bias, compass noise
    bias = np.zeros((n, 2))
    dt = 1 / RATE_HZ
    phi = math.exp(-dt / 60.0)
    for i in range(1, n):
        bias[i] = phi * bias[i - 1] + math.sqrt(1 - phi**2) * 0.3 * rng.normal(size=2)
    meas_en = true_en + bias + rng.normal(0, 0.7, (n, 2))
    heading = np.mod(np.degrees(psi + rng.normal(0, math.radians(1.0), n)), 360.0)
    return {"t": t_arr, "true_en": true_en, "en": meas_en, "heading_grid_deg": heading}


def _to_rows(label: str, run: dict[str, FloatArray]) -> list[str]:
    frame = LocalFrame.at(CRS, BERTH_LAT, BERTH_LON)
    lat, lon = frame.to_geodetic(run["en"])
    true_heading = frame.true_heading_deg(run["heading_grid_deg"], lat, lon)
    return [f"{label},{t:.2f},{la:.8f},{lo:.8f},{hd:.2f}" for t, la, lo, hd in zip(run["t"], lat, lon, true_heading)]


def generate(directory: Path = DATA_DIR) -> dict[str, Path]:
    """Write the bundled example files into ``directory`` and return their paths."""
    rng = np.random.default_rng(SEED)
    runs = {f"run{i + 1}": simulate_run(s, rng) for i, s in enumerate(STARTS)}
    drift = simulate_run((740.0, 620.0, 205.0), rng, engine_off=(120.0, 170.0))
    header = "demo,t,lat,lon,heading_deg"
    directory.mkdir(parents=True, exist_ok=True)
    files = {"entry": directory / "port_entry.csv", "engine_off": directory / "port_engine_off.csv"}
    files["entry"].write_text("\n".join([header] + [r for k, v in runs.items() for r in _to_rows(k, v)]) + "\n")
    files["engine_off"].write_text("\n".join([header] + _to_rows("drift", drift)) + "\n")
    meta = {
        "simulated": True,
        "description": "SIMULATED pilot logs of a 10 m boat entering a harbour (not real data); "
        "see problems/port/generator.py for the vessel, pilot and sensor models",
        "generator": "python -m problems.port.generator",
        "seed": SEED,
        "place": {"berth_lat": BERTH_LAT, "berth_lon": BERTH_LON, "crs": CRS,
                  "note": "placed at Ceuta harbour for realism of the geodesy only"},
        "rate_hz": RATE_HZ,
        "noise": {"gnss_white_m": 0.7, "gnss_bias_m": 0.3, "gnss_bias_tau_s": 60.0, "heading_deg": 1.0},
        "current": {"north_m_s": -0.10, "east_m_s": 0.23, "fluctuation": "+-20 %, periods 240 s and 410 s"},
        "files": {
            "port_entry.csv": {"demos": list(runs), "samples": {k: int(v["t"].size) for k, v in runs.items()},
                               "final_true_distance_m": {k: float(np.linalg.norm(v["true_en"][-1])) for k, v in runs.items()}},
            "port_engine_off.csv": {"demos": ["drift"], "samples": {"drift": int(drift["t"].size)},
                                    "engine_off_s": [120.0, 170.0]},
        },
        "columns": {"demo": "run label", "t": "seconds", "lat": "degrees (ETRS89)", "lon": "degrees (ETRS89)",
                    "heading_deg": "true heading, degrees clockwise from north"},
    }
    files["metadata"] = directory / "metadata.json"
    files["metadata"].write_text(json.dumps(meta, indent=1) + "\n")
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Regenerate the bundled SIMULATED harbour-entry logs.")
    parser.add_argument("-o", "--output", type=Path, default=DATA_DIR, help="directory (default: the package's data/)")
    args = parser.parse_args(argv)
    for name, path in generate(args.output).items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
