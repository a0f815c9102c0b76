"""Named evaluation scenarios P1-P6 (../shared/EVALUATION.md section 2) and the drive simulator.

``simulate(scenario, seed)`` produces a :class:`Drive`: the sensor streams of the v1 input
contract (suspension at 100 Hz, speed at 50 Hz, GPS at 10 Hz, int64 ns timestamps) and the
truth (road under the tyre, car states) at the suspension instants.

| id      | route                      | speed (km/h)     | noise     | mismatch in the truth |
|---------|----------------------------|------------------|-----------|-----------------------|
| P1      | C, 60 s                    | 36               | paper     | none                  |
| P2      | A-B-D-C-E, 10 s each       | 36               | paper     | none                  |
| P3-20 ... P3-70 | C, 60 s            | 20, 30, 50, 70   | realistic | none                  |
| P4      | A-B-D-C-E, 10 s each       | 36               | realistic | ms +20 %, kt -10 %    |
| P5      | real_profile_1 (544 m)     | 36               | realistic | none                  |
| P6-P1, P6-P2 | as P1, P2             | 36               | paper     | twin protocol         |

>>> d = simulate(get_scenario("P2"), seed=1, duration_s=2.0)
>>> d.t_ns[:3].tolist(), d.suspension["acc_sprung"].shape
([0, 10000000, 20000000], (201,))
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources
from typing import Any, Callable, Mapping

import numpy as np

from .physics.road import RoadError, RoadProfile, Segment, generate_route, parse_route, profile_from_samples
from .physics.sensors import PAPER_NOISE, REALISTIC_NOISE, AccelSpec, GpsSpec, gps_track
from .physics.simulate import integrate
from .physics.vehicle import VehicleParams

__all__ = ["Scenario", "ScenarioError", "SCENARIOS", "get_scenario", "Drive", "SensorSamples", "sample_sensors",
           "simulate"]

KMH = 1 / 3.6
NS = 1_000_000_000


class ScenarioError(ValueError):
    """Unknown scenario or an invalid scenario setting."""


@dataclass(frozen=True)
class Scenario:
    """A reproducible drive: route, speeds, sensor noise, truth-vs-estimator model mismatch."""

    name: str
    description: str
    route: tuple[Segment, ...] = ()
    speeds_kmh: tuple[float, ...] = (36.0,)  # one for the whole route, or one per segment
    noise_sigma: float = PAPER_NOISE
    truth_scale: Mapping[str, float] = field(default_factory=dict)  # e.g. {"ms": 1.2, "kt": 0.9}
    twin: bool = False
    profile: str | None = None  # packaged measured profile, instead of a generated route
    road_method: str = "ou"
    fs_sim: float = 1000.0
    fs_sensor: float = 100.0
    lead_in_s: float = 2.0
    bias: float = 0.0
    scale_error: float = 0.0

    def __post_init__(self) -> None:
        for v in self.speeds_kmh:
            if not (np.isfinite(v) and v > 0):
                raise ScenarioError(f"scenario {self.name!r}: speed {v!r} km/h must be > 0")
        if len(self.speeds_kmh) not in (1, max(1, len(self.route))):
            raise ScenarioError(f"scenario {self.name!r}: {len(self.speeds_kmh)} speeds for {len(self.route)} segments")

    def with_(self, **changes: object) -> "Scenario":
        return replace(self, **changes)  # type: ignore[arg-type]

    def length_m(self) -> float:
        return float(sum(s.length_m for s in self.route))


def _seconds(road_class: str, seconds: float, kmh: float) -> Segment:
    return Segment(road_class, seconds * kmh * KMH)


JOINT = tuple(_seconds(c, 10.0, 36.0) for c in "ABDCE")

SCENARIOS: dict[str, Scenario] = {
    "P1": Scenario("P1", "C class, 60 s, 36 km/h, paper noise", (_seconds("C", 60, 36),)),
    "P2": Scenario("P2", "joint road A-B-D-C-E, 10 s each, 36 km/h, paper noise", JOINT),
    **{f"P3-{v}": Scenario(f"P3-{v}", f"C class, 60 s, {v} km/h, realistic noise", (_seconds("C", 60, v),), (float(v),),
                           REALISTIC_NOISE) for v in (20, 30, 50, 70)},
    "P4": Scenario("P4", "joint road A-B-D-C-E, 36 km/h, realistic noise, truth ms +20 %, kt -10 %", JOINT,
                   noise_sigma=REALISTIC_NOISE, truth_scale={"ms": 1.2, "kt": 0.9}),
    "P5": Scenario("P5", "measured profile real_profile_1 (544 m), 36 km/h, realistic noise",
                   noise_sigma=REALISTIC_NOISE, profile="real_profile_1.txt"),
    "P6-P1": Scenario("P6-P1", "twin protocol of P1", (_seconds("C", 60, 36),), twin=True),
    "P6-P2": Scenario("P6-P2", "twin protocol of P2", JOINT, twin=True),
}
SCENARIO_GROUPS = {"P3": [f"P3-{v}" for v in (20, 30, 50, 70)], "P6": ["P6-P1", "P6-P2"]}


def get_scenario(name: str) -> Scenario:
    key = name.strip().upper()
    if key not in SCENARIOS:
        raise ScenarioError(f"scenario {name!r}: unknown; known: {', '.join(SCENARIOS)}")
    return SCENARIOS[key]


def custom_scenario(route: str, speed_kmh: float = 36.0, noise_sigma: float = PAPER_NOISE) -> Scenario:
    """A scenario from a route string ``"A:100,C:200"`` (class:length_m)."""
    return Scenario("custom", f"route {route} at {speed_kmh} km/h", tuple(parse_route(route)), (float(speed_kmh),),
                    float(noise_sigma))


@dataclass(frozen=True)
class Drive:
    """A simulated drive: input streams (v1 contract) and the truth at the suspension instants."""

    scenario: Scenario
    seed: int
    t_ns: np.ndarray  # suspension / truth instants, int64 ns
    suspension: dict[str, np.ndarray]  # acc_sprung, acc_unsprung, deflection
    speed_t_ns: np.ndarray
    speed: np.ndarray
    gps_t_ns: np.ndarray
    gps: dict[str, np.ndarray]  # latitude, longitude, altitude
    truth: dict[str, np.ndarray]  # elevation, distance, gq_n0, road_class (object), zs, vs, zu, vu, acc_*
    truth_vehicle: VehicleParams
    vehicle: VehicleParams  # what the estimator is told

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) / NS


def _load_profile(name: str) -> tuple[np.ndarray, np.ndarray]:
    from .io.profile import read_profile

    with resources.as_file(resources.files("roadstream") / "data" / name) as path:
        return read_profile(path)


def simulate(scenario: Scenario, seed: int = 0, *, duration_s: float | None = None,
             vehicle: VehicleParams | None = None, gps: GpsSpec | None = None,
             road_seed: int | None = None, truth_vehicle: VehicleParams | None = None) -> Drive:
    """Simulate ``scenario`` (seeded, reproducible). ``duration_s`` truncates or extends the route.

    ``seed`` seeds the sensors (noise, GPS) and, unless ``road_seed`` is given, the road too:
    several vehicles on the same road share ``road_seed``. ``vehicle`` is what the estimator
    is told; ``truth_vehicle`` (default: ``vehicle`` with the scenario's mismatch) is what drives.
    """
    if duration_s is not None and not (np.isfinite(duration_s) and duration_s > 0):
        raise ScenarioError(f"duration {duration_s!r} s: must be > 0")
    vehicle = vehicle or VehicleParams()
    if truth_vehicle is None:
        truth_vehicle = vehicle.scaled(**dict(scenario.truth_scale)) if scenario.truth_scale else vehicle
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    speeds = np.asarray(scenario.speeds_kmh, float) * KMH
    v0 = float(speeds[0])
    lead_m = scenario.lead_in_s * v0 + 1.0

    if scenario.profile:
        d_meas, z_meas = _load_profile(scenario.profile)
        measured = profile_from_samples(d_meas, z_meas)
        segments = [Segment("C", float(measured.distance[-1]))]  # label unused for a measured profile
    else:
        segments = list(scenario.route)
        if duration_s is not None:
            need = duration_s * float(speeds.max()) + 1.0 - scenario.length_m()
            if need > 0:
                segments[-1] = Segment(segments[-1].road_class, segments[-1].length_m + need)
        measured = generate_route(segments, seed=seed if road_seed is None else road_seed,
                                  method=scenario.road_method)
    # lead-in: the road's first metres mirrored before distance 0, so the car enters the route
    # already moving and the road itself (a function of distance and seed only) never depends on speed
    pad = int(np.ceil(lead_m / measured.dx))
    z = np.concatenate([measured.elevation[1:pad + 1][::-1], measured.elevation])
    road = RoadProfile(np.arange(z.size) * measured.dx, z,
                       np.concatenate([measured.gq_n0[1:pad + 1][::-1], measured.gq_n0]),
                       np.concatenate([measured.road_class[1:pad + 1][::-1], measured.road_class]), measured.dx)
    lead_m = pad * measured.dx
    seg_ends = tuple(np.cumsum([lead_m] + [sg.length_m for sg in segments])[1:])
    total_route = float(sum(sg.length_m for sg in segments))

    seg_speeds = tuple(speeds) if len(speeds) > 1 else (v0,)
    if len(seg_speeds) == 1:
        seg_ends = (seg_ends[-1],)
    # the time to drive the route (piecewise speeds); the lead-in is driven at v0
    if len(seg_speeds) == 1:
        route_time = total_route / v0
    else:
        lengths = np.diff(np.concatenate([[lead_m], seg_ends]))
        route_time = float(np.sum(lengths / speeds))
    run_s = duration_s if duration_s is not None else route_time
    run_s = float(np.floor(run_s * scenario.fs_sensor + 1e-9) / scenario.fs_sensor)

    fs_sim = scenario.fs_sensor if scenario.twin else scenario.fs_sim
    dec = int(round(fs_sim / scenario.fs_sensor))
    if abs(dec * scenario.fs_sensor - fs_sim) > 1e-9:
        raise ScenarioError(f"scenario {scenario.name!r}: fs_sim {fs_sim} is not a multiple of {scenario.fs_sensor}")
    if scenario.twin:
        # the estimator's own discrete model: road as seen at the sensor instants, RK4 at 100 Hz
        step = v0 / scenario.fs_sensor
        xs = np.arange(0.0, road.distance[-1], step)
        road = RoadProfile(xs, road.at(xs), np.interp(xs, road.distance, road.gq_n0),
                           road.class_at(xs)[0], step)
    total_s = scenario.lead_in_s + run_s
    # start so that the lead-in, driven at v0, ends exactly at the route's distance 0
    sim = integrate(truth_vehicle, road, speeds=seg_speeds, segment_ends=seg_ends, duration_s=total_s,
                    fs_sim=fs_sim, s0=lead_m - scenario.lead_in_s * v0)
    start = int(round(scenario.lead_in_s * fs_sim))

    accel = AccelSpec(noise_sigma=scenario.noise_sigma, bias=scenario.bias, scale_error=scenario.scale_error,
                      antialias_hz=None if scenario.twin else 40.0)
    out = sample_sensors(sim, scenario, accel, rng, start, fs_sim, dec, lead_m, road.class_at)
    gspec = gps or GpsSpec()
    lat, lon = gps_track(sim.distance[out.gps_idx] - lead_m, gspec, rng)
    return Drive(scenario, seed, out.t_ns, out.suspension, out.speed_t_ns, out.speed, out.gps_t_ns,
                 {"latitude": lat, "longitude": lon, "altitude": np.full(lat.size, gspec.altitude)},
                 out.truth, truth_vehicle, vehicle)


@dataclass(frozen=True)
class SensorSamples:
    """What :func:`sample_sensors` takes from a simulation: the streams at their instants and the truth."""

    t_ns: np.ndarray  # suspension / truth instants
    suspension: dict[str, np.ndarray]  # acc_sprung, acc_unsprung, deflection
    truth: dict[str, np.ndarray]
    speed_t_ns: np.ndarray
    speed: np.ndarray
    gps_idx: np.ndarray  # simulation steps of the GPS fixes (the caller places them)
    gps_t_ns: np.ndarray


def sample_sensors(sim: Any, scenario: Scenario, accel: AccelSpec, rng: np.random.Generator, start: int,
                   fs_sim: float, dec: int, lead_m: float,
                   classes: Callable[[np.ndarray], tuple[Any, Any]]) -> SensorSamples:
    """The sensors of a simulation at ``fs_sim`` (:func:`roadstream.physics.simulate.integrate`) from step
    ``start`` on, the route's distance 0 at ``lead_m``: accelerometers (anti-aliased over the whole run,
    then decimated by ``dec``) and deflection at the sensor
    rate, wheel speed at 50 Hz, the GPS instants at 10 Hz, and the truth at the sensor instants;
    ``classes(distance)`` gives the truth's road class and gq_n0 there. Draws from ``rng`` in this order:
    sprung and unsprung accelerometer noise, deflection noise, speed noise (the caller's GPS noise comes
    after), so a seed gives the same drive."""
    # filter over the whole run (lead-in included) so the anti-alias filter is settled at t = 0
    a_s = _sample(sim.acc[:, 0], fs_sim, dec, accel, rng, start)
    a_u = _sample(sim.acc[:, 1], fs_sim, dec, accel, rng, start)
    idx = np.arange(start, sim.t.size, dec)
    n = idx.size
    t_ns = np.arange(n, dtype=np.int64) * int(round(NS / scenario.fs_sensor))
    defl = sim.state[idx, 0] - sim.state[idx, 2] + rng.standard_normal(n) * 1e-4

    dist = sim.distance[idx] - lead_m
    cls, gq = classes(sim.distance[idx])
    truth = {
        "elevation": sim.zr[idx], "distance": dist, "gq_n0": np.asarray(gq, float),
        "road_class": np.asarray(cls, object),
        "zs": sim.state[idx, 0], "vs": sim.state[idx, 1], "zu": sim.state[idx, 2], "vu": sim.state[idx, 3],
        "acc_sprung": sim.acc[idx, 0], "acc_unsprung": sim.acc[idx, 1], "speed": sim.speed[idx],
    }
    # wheel speed at 50 Hz, GPS at 10 Hz (both from the same truth, on their own clocks)
    sp_idx = np.arange(start, sim.t.size, max(1, int(round(fs_sim / 50.0))))
    speed_t = ((sim.t[sp_idx] - scenario.lead_in_s) * NS).round().astype(np.int64)
    speed = np.maximum(sim.speed[sp_idx] + rng.standard_normal(sp_idx.size) * 0.02, 0.0)
    g_idx = np.arange(start, sim.t.size, max(1, int(round(fs_sim / 10.0))))
    gps_t = ((sim.t[g_idx] - scenario.lead_in_s) * NS).round().astype(np.int64)
    return SensorSamples(t_ns, {"acc_sprung": a_s, "acc_unsprung": a_u, "deflection": defl}, truth, speed_t, speed,
                         g_idx, gps_t)


def _sample(a: np.ndarray, fs: float, dec: int, spec: AccelSpec, rng: np.random.Generator, start: int) -> np.ndarray:
    from .physics.sensors import sample_accelerometer

    full = sample_accelerometer(a, fs, 1, AccelSpec(0.0, 0.0, 0.0, spec.antialias_hz, spec.antialias_order), rng)
    picked = full[start::dec]
    return picked * (1.0 + spec.scale_error) + spec.bias + rng.standard_normal(picked.size) * spec.noise_sigma


__all__ += ["SCENARIO_GROUPS", "custom_scenario", "RoadError"]
