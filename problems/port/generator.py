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

Scenes (:class:`Scene`; local east/north metres from the berth): ``ENTRY``, the bundled one, placed
at Ceuta harbour: three starts outside the harbour to the north-east, through the entrance
between the breakwaters, to one berth; its ``engine_off`` file is a fourth run with the engine off
between 120 s and 170 s (the boat drifts with the current), then the pilot takes over again.
``BASIN``, held out for benchmarks and generated on demand (``--scene basin -o DIR``): another
harbour shape, a stronger current, noisier sensors and two engine-off runs.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clfgmr._typing import FloatArray
from clfgmr.vessel.geo import LocalFrame

#: The package's data folder: what ``clfgmr demo`` reads (shipped in the wheel).
DATA_DIR = Path(__file__).resolve().parents[2] / "clfgmr" / "data"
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

@dataclass(frozen=True)
class Scene:
    """A harbour scene: where it is, the pilot's waypoints, the starts, the water and the sensors.

    Positions are (east, north) metres from the berth; headings true, degrees.
    """

    name: str
    seed: int
    place: str
    berth_lat: float
    berth_lon: float
    crs: str
    approach: tuple[float, float]
    entrance: tuple[float, float]
    inner: tuple[float, float]
    waypoint_noise_m: tuple[float, float, float]
    starts: tuple[tuple[float, float, float], ...]
    #: engine-off runs: (start, (t0, t1)) each
    drifts: tuple[tuple[tuple[float, float, float], tuple[float, float]], ...]
    current_north_east: tuple[float, float]
    current_fluctuation: float
    current_periods_s: tuple[float, float]
    gnss_white_m: float
    gnss_bias_m: float
    gnss_bias_tau_s: float
    heading_noise_deg: float
    #: the harbour (local metres): land as a half-plane ``n . x > offset`` (``coast``: n, offset)
    #: clipped to a box ``land_box`` (min east, min north, max east, max north) around the scene,
    #: with the basin carved out of it: channel pieces (polyline, half-width; flat ends), the last
    #: polyline ending ``quay_m`` past the berth, where the quay face is
    coast: tuple[tuple[float, float], float] = ((-1.0, 0.0), -350.0)
    land_box: tuple[float, float, float, float] = (-400.0, -500.0, 1100.0, 1000.0)
    basin: tuple[tuple[tuple[tuple[float, float], ...], float], ...] = ()
    quay_m: float = 8.0
    entry_file: str = "port_entry.csv"
    engine_off_file: str = "port_engine_off.csv"
    harbour_file: str = "port_harbour.geojson"

    @property
    def current_speed(self) -> float:
        return math.hypot(*self.current_north_east)


#: The bundled example: a berth in Ceuta's harbour (ETRS89 / UTM zone 30N); off the entrance,
#: the entrance between the breakwaters (it opens to the east), the inner basin, the berth; a
#: 0.25 m/s current setting east-south-east (as in the Strait of Gibraltar).
ENTRY = Scene(
    name="entry", seed=20261215, place="Ceuta", berth_lat=35.8918, berth_lon=-5.3142, crs="EPSG:25830",
    approach=(540.0, 210.0), entrance=(350.0, 150.0), inner=(130.0, 60.0), waypoint_noise_m=(12.0, 5.0, 4.0),
    starts=((700.0, 650.0, 200.0), (800.0, 560.0, 215.0), (610.0, 720.0, 190.0)),
    drifts=(((740.0, 620.0, 205.0), (120.0, 170.0)),),
    current_north_east=(-0.10, 0.23), current_fluctuation=0.2, current_periods_s=(240.0, 410.0),
    gnss_white_m=0.7, gnss_bias_m=0.3, gnss_bias_tau_s=60.0, heading_noise_deg=1.0,
    coast=((-1.0, 0.0), -380.0), land_box=(-400.0, -500.0, 1100.0, 1000.0),
    basin=((((480.0, 197.0), (350.0, 150.0), (300.0, 128.0)), 55.0),
           (((300.0, 128.0), (120.0, 55.0)), 95.0),
           (((120.0, 55.0), (0.0, 0.0)), 40.0)),
)
#: A second, held-out scene for benchmarks (not shipped: ``generate(BASIN, DIR)``): another
#: harbour (Cartagena) whose entrance opens to the south-west and whose berth lies round a
#: left turn at the end of a concave basin, a 0.34 m/s current setting north-west, noisier
#: GNSS and compass, and two engine-off runs.
BASIN = Scene(
    name="basin", seed=20270118, place="Cartagena", berth_lat=37.5965, berth_lon=-0.9797, crs="EPSG:25830",
    approach=(-620.0, -480.0), entrance=(-330.0, -260.0), inner=(-60.0, -170.0), waypoint_noise_m=(15.0, 6.0, 4.0),
    starts=((-1050.0, -700.0, 50.0), (-900.0, -950.0, 30.0), (-1150.0, -450.0, 70.0)),
    drifts=(((-980.0, -820.0, 40.0), (90.0, 130.0)), ((-1100.0, -600.0, 60.0), (150.0, 190.0))),
    current_north_east=(0.22, -0.26), current_fluctuation=0.25, current_periods_s=(300.0, 520.0),
    gnss_white_m=0.9, gnss_bias_m=0.4, gnss_bias_tau_s=90.0, heading_noise_deg=2.5,
    coast=((0.7071067811865476, 0.7071067811865476), -417.2), land_box=(-1500.0, -1300.0, 500.0, 600.0),
    basin=((((-420.0, -330.0), (-330.0, -260.0), (-250.0, -232.0)), 60.0),
           (((-250.0, -232.0), (-60.0, -170.0)), 90.0),
           (((-60.0, -170.0), (0.0, 0.0)), 45.0)),
)
SCENES = {scene.name: scene for scene in (ENTRY, BASIN)}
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
                 max_time: float = 900.0, scene: Scene = ENTRY) -> dict[str, FloatArray]:
    """One maneuver. Returns true and measured tracks sampled at RATE_HZ (local metres, degrees)."""
    p = VESSEL
    h = 0.02  # integration step, s
    sample_every = int(round(1 / (RATE_HZ * h)))
    delay_steps = int(round(rng.uniform(0.6, 0.9) / h))
    lookahead = rng.uniform(35.0, 55.0)
    cruise = rng.uniform(3.0, 3.5)
    noise = scene.waypoint_noise_m
    waypoints = [np.array(start[:2]), np.array(scene.approach) + rng.normal(0, noise[0], 2),
                 np.array(scene.entrance) + rng.normal(0, noise[1], 2), np.array(scene.inner) + rng.normal(0, noise[2], 2),
                 np.zeros(2)]
    psi0 = math.radians(start[2])
    state = np.array([start[1], start[0], psi0, cruise * 0.9, 0.0, 0.0])
    tau = np.zeros(2)
    cmd_buffer = [np.zeros(2)] * delay_steps
    steer_noise = 0.0
    current_base = np.array(scene.current_north_east)  # north, east (m/s)
    periods = np.array(scene.current_periods_s)
    current_phase = rng.uniform(0, 2 * math.pi, 2)
    leg = 1
    out_t, out_ne, out_psi = [], [], []
    t = 0.0
    step = 0
    closest = math.inf
    while t < max_time:
        current = current_base * (1 + scene.current_fluctuation * np.sin(2 * math.pi * t / periods + current_phase))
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
    phi = math.exp(-dt / scene.gnss_bias_tau_s)
    for i in range(1, n):
        bias[i] = phi * bias[i - 1] + math.sqrt(1 - phi**2) * scene.gnss_bias_m * rng.normal(size=2)
    meas_en = true_en + bias + rng.normal(0, scene.gnss_white_m, (n, 2))
    heading = np.mod(np.degrees(psi + rng.normal(0, math.radians(scene.heading_noise_deg), n)), 360.0)
    return {"t": t_arr, "true_en": true_en, "en": meas_en, "heading_grid_deg": heading}


def _to_rows(label: str, run: dict[str, FloatArray], scene: Scene) -> list[str]:
    frame = LocalFrame.at(scene.crs, scene.berth_lat, scene.berth_lon)
    lat, lon = frame.to_geodetic(run["en"])
    true_heading = frame.true_heading_deg(run["heading_grid_deg"], lat, lon)
    return [f"{label},{t:.2f},{la:.8f},{lo:.8f},{hd:.2f}" for t, la, lo, hd in zip(run["t"], lat, lon, true_heading)]


def harbour(scene: Scene) -> Any:
    """The scene's land as a shapely Polygon in local east/north metres: the half-plane of
    ``scene.coast`` within ``scene.land_box``, less the basin (each channel piece a polyline
    buffered by its half-width with flat ends; the last one runs ``scene.quay_m`` past the berth,
    so the quay face stands that far ahead of the berth; where two pieces meet, a disc of the
    narrower half-width joins them)."""
    from shapely.geometry import LineString, Point, Polygon, box
    from shapely.ops import unary_union

    (nx, ny), offset = scene.coast
    x0, y0, x1, y1 = scene.land_box
    big = 10.0 * max(x1 - x0, y1 - y0)
    # the half-plane n . x > offset as a large polygon: a point on the line, along it, and inward
    px, py = nx * offset, ny * offset
    tx, ty = -ny, nx
    half = Polygon([(px - big * tx, py - big * ty), (px + big * tx, py + big * ty),
                    (px + big * tx + big * nx, py + big * ty + big * ny), (px - big * tx + big * nx, py - big * ty + big * ny)])
    pieces = []
    for k, (line, width) in enumerate(scene.basin):
        pts = [tuple(q) for q in line]
        if k == len(scene.basin) - 1:  # the last piece ends quay_m past the berth
            (ax, ay), (bx, by) = pts[-2], pts[-1]
            norm = math.hypot(bx - ax, by - ay)
            pts[-1] = (bx + scene.quay_m * (bx - ax) / norm, by + scene.quay_m * (by - ay) / norm)
        pieces.append(LineString(pts).buffer(width, cap_style="flat", join_style="mitre"))
        if k > 0:  # where two pieces meet, a disc of the narrower width closes the wedge between their flat ends
            pieces.append(Point(pts[0]).buffer(min(width, scene.basin[k - 1][1]), quad_segs=16))
    land = half.intersection(box(x0, y0, x1, y1)).difference(unary_union(pieces))
    return land.buffer(0)


def harbour_geojson(scene: Scene) -> dict[str, Any]:
    """The scene's land (:func:`harbour`) as an RFC 7946 FeatureCollection in lon/lat."""
    frame = LocalFrame.at(scene.crs, scene.berth_lat, scene.berth_lon)
    land = harbour(scene)
    polys = list(land.geoms) if hasattr(land, "geoms") else [land]
    features = []
    for i, poly in enumerate(polys):
        rings = []
        for ring in [poly.exterior, *poly.interiors]:
            lat, lon = frame.to_geodetic(np.asarray(ring.coords))
            rings.append([[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat)])
        features.append({"type": "Feature", "properties": {"name": f"land {i + 1}" if len(polys) > 1 else "land"},
                         "geometry": {"type": "Polygon", "coordinates": rings}})
    return {"type": "FeatureCollection",
            "name": f"SIMULATED harbour outline of the {scene.name} scene (not real charts)", "features": features}


def generate(directory: Path = DATA_DIR, scene: Scene = ENTRY) -> dict[str, Path]:
    """Write ``scene``'s log files (training runs; engine-off runs) and their metadata into
    ``directory`` and return their paths. Deterministic: the same bytes every time."""
    rng = np.random.default_rng(scene.seed)
    runs = {f"run{i + 1}": simulate_run(s, rng, scene=scene) for i, s in enumerate(scene.starts)}
    labels = ["drift"] if len(scene.drifts) == 1 else [f"drift{i + 1}" for i in range(len(scene.drifts))]
    drifts = {lab: simulate_run(start, rng, engine_off=off, scene=scene) for lab, (start, off) in zip(labels, scene.drifts)}
    header = "demo,t,lat,lon,heading_deg"
    directory.mkdir(parents=True, exist_ok=True)
    files = {"entry": directory / scene.entry_file, "engine_off": directory / scene.engine_off_file}
    files["entry"].write_text("\n".join([header] + [r for k, v in runs.items() for r in _to_rows(k, v, scene)]) + "\n")
    files["engine_off"].write_text("\n".join([header] + [r for k, v in drifts.items() for r in _to_rows(k, v, scene)]) + "\n")
    files["harbour"] = directory / scene.harbour_file
    files["harbour"].write_text(json.dumps(harbour_geojson(scene), indent=1) + "\n")
    offs = {lab: [float(t0), float(t1)] for lab, (_, (t0, t1)) in zip(labels, scene.drifts)}
    north, east = scene.current_north_east
    pct = round(100 * scene.current_fluctuation)
    meta = {
        "simulated": True,
        "description": "SIMULATED pilot logs of a 10 m boat entering a harbour (not real data); "
        "see problems/port/generator.py for the vessel, pilot and sensor models",
        "generator": "python -m problems.port.generator" + ("" if scene is ENTRY else f" --scene {scene.name} -o DIR"),
        "seed": scene.seed,
        "place": {"berth_lat": scene.berth_lat, "berth_lon": scene.berth_lon, "crs": scene.crs,
                  "note": f"placed at {scene.place} harbour for realism of the geodesy only"},
        "rate_hz": RATE_HZ,
        "noise": {"gnss_white_m": scene.gnss_white_m, "gnss_bias_m": scene.gnss_bias_m,
                  "gnss_bias_tau_s": scene.gnss_bias_tau_s, "heading_deg": scene.heading_noise_deg},
        "current": {"north_m_s": north, "east_m_s": east,
                    "fluctuation": f"+-{pct} %, periods {scene.current_periods_s[0]:g} s and {scene.current_periods_s[1]:g} s"},
        "files": {
            scene.entry_file: {"demos": list(runs), "samples": {k: int(v["t"].size) for k, v in runs.items()},
                               # to the millimetre: the last digits of a simulated
                               # path differ between numpy versions (the CSV files, written rounded, do not)
                               "final_true_distance_m": {k: round(float(np.linalg.norm(v["true_en"][-1])), 3)
                                                         for k, v in runs.items()}},
            scene.engine_off_file: {"demos": labels, "samples": {k: int(v["t"].size) for k, v in drifts.items()},
                                    # one drift: the plain list the bundled metadata.json has always had
                                    "engine_off_s": offs[labels[0]] if len(labels) == 1 else offs},
            scene.harbour_file: {"what": "the land of the simulated harbour (GeoJSON, lon/lat): no-go zones for "
                                         "--no-go; the berth lies at its quay",
                                 "quay_m": scene.quay_m},
        },
        "columns": {"demo": "run label", "t": "seconds", "lat": "degrees (ETRS89)", "lon": "degrees (ETRS89)",
                    "heading_deg": "true heading, degrees clockwise from north"},
    }
    files["metadata"] = directory / "metadata.json"
    files["metadata"].write_text(json.dumps(meta, indent=1) + "\n")
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Regenerate the bundled SIMULATED harbour-entry logs (or another scene's).")
    parser.add_argument("--scene", choices=sorted(SCENES), default=ENTRY.name, help="which scene (default: entry, the bundled one)")
    parser.add_argument("-o", "--output", type=Path, default=None,
                        help="directory (default: the package's data/ for the bundled scene; required for others)")
    args = parser.parse_args(argv)
    scene = SCENES[args.scene]
    if args.output is None and scene is not ENTRY:
        parser.error("give -o DIR for a scene that is not the bundled one")
    for name, path in generate(args.output or DATA_DIR, scene).items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
