"""Synthetic vehicle: the truth simulation (roadstream.scenarios) emitted as the v1 input streams.

With ``network`` and ``legs`` the car follows a path over a road network instead of a straight
route: GPS along the ways' polylines, and under the tyre the road of each lane (way, direction)
drawn from the way's ISO class with a seed of the way (roadstream.fleet.network.lane_profile),
so every car sees the same road at the same place and direction (docs/network.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from roadstream.analysis.iso8608 import CLASS_LETTERS
from roadstream.core.batch import Batch
from roadstream.core.stage import Stage


def class_index(letters: np.ndarray) -> np.ndarray:
    """ISO class letters -> 0..7 (A..H) as float, NaN for unknown ('?')."""
    lut = {c: float(i) for i, c in enumerate(CLASS_LETTERS)}
    return np.array([lut.get(str(c), np.nan) for c in letters], float)


@dataclass(frozen=True)
class SyntheticParams:
    scenario: str = field(default="P2", metadata={"doc": "scenario preset: P1, P2, P3-20..P3-70, P4, P5, P6-P1, P6-P2"})
    route: str = field(default="", metadata={"doc": "custom route 'A:100,C:200' (class:metres); overrides scenario"})
    speed_kmh: float = field(default=0.0, metadata={"unit": "km/h", "doc": "speed override; 0 = the scenario's",
                                                    "min": 0.0})
    seed: int = field(default=1, metadata={"doc": "random seed of the sensors (noise, GPS) and, unless road_seed "
                                           "is set, of the road"})
    road_seed: int = field(default=-1, metadata={"doc": "random seed of the road; negative = seed (vehicles sharing "
                                                 "a road share road_seed)"})
    vehicle_scale: str = field(default="", metadata={"doc": "the simulated car differs from the graph's vehicle "
                                                     "file, e.g. 'ms=1.2,kt=0.9' (model mismatch)"})
    heading_deg: float = field(default=60.0, metadata={"unit": "deg", "doc": "GPS route heading from north"})
    start_lat: float = field(default=48.1374, metadata={"unit": "deg", "doc": "GPS route start latitude"})
    start_lon: float = field(default=11.5755, metadata={"unit": "deg", "doc": "GPS route start longitude"})
    duration_s: float = field(default=0.0, metadata={"unit": "s", "doc": "drive length; 0 = the route's", "min": 0.0})
    noise_sigma: float = field(default=-1.0, metadata={"unit": "m/s^2",
                                                       "doc": "accelerometer noise; negative = the scenario's"})
    truth: bool = field(default=True, metadata={"doc": "emit the truth port (simulation only)"})
    network: Path | None = field(default=None, metadata={
        "doc": "road network file (GeoJSON / OSM XML, relative to the graph file): drive ``legs`` over it"})
    legs: str = field(default="", metadata={"doc": "path over the network 'way:from_m:to_m;...' (chainages; "
                                            "to < from drives the way backwards); needs network"})


class SyntheticSource(Stage):
    """The emulated vehicle at 100 Hz: suspension, 50 Hz wheel speed, 10 Hz GPS and the truth road.

    Ports: ``suspension`` (acc_sprung, acc_unsprung, deflection), ``speed`` (speed),
    ``gps`` (latitude, longitude, altitude), ``truth`` (elevation, distance, gq_n0,
    class_index). Each poll emits the samples of one batch interval of stream time
    (10 ms live, large in replay) on every port. Resumes from the next sample index.

    >>> src = SyntheticSource({"scenario": "P1", "duration_s": 0.05})
    >>> out = src.poll()
    >>> sorted(out), len(out["suspension"])
    (['gps', 'speed', 'suspension', 'truth'], 6)
    """

    Params = SyntheticParams
    inputs: Mapping[str, str] = {}
    outputs = {"suspension": "suspension", "speed": "speed", "gps": "gps", "truth": "truth"}

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"scenario": "P2", "duration_s": 3.0}

    def _init(self, state: Any) -> None:
        from roadstream.scenarios import custom_scenario, get_scenario, simulate

        p = self.params
        sc = custom_scenario(p.route, p.speed_kmh or 36.0) if p.route else get_scenario(p.scenario)
        if p.speed_kmh and not p.route:
            sc = sc.with_(speeds_kmh=(p.speed_kmh,))
        if p.noise_sigma >= 0:
            sc = sc.with_(noise_sigma=p.noise_sigma)
        from roadstream.physics.sensors import GpsSpec

        vehicle = self.context.vehicle_params() if self.context.vehicle_params_path is not None else None
        truth = None
        if p.vehicle_scale:
            from roadstream.physics.vehicle import VehicleParams

            factors = {}
            for part in p.vehicle_scale.split(","):
                name, _, val = part.partition("=")
                factors[name.strip()] = float(val)
            truth = (vehicle or VehicleParams()).scaled(**factors)
        gps = GpsSpec(latitude=p.start_lat, longitude=p.start_lon, heading_deg=p.heading_deg)
        if p.network is not None or p.legs:
            if p.network is None or not p.legs:
                from roadstream.core.errors import ConfigError

                raise ConfigError(f"stage {self.stage_id!r}: params 'network' and 'legs' go together "
                                  f"(network = {p.network!r}, legs = {p.legs!r})")
            from roadstream.fleet.network import load_network, parse_legs

            sc = custom_scenario("C:100", p.speed_kmh or 36.0)
            if p.noise_sigma >= 0:
                sc = sc.with_(noise_sigma=p.noise_sigma)
            road_seed = p.seed if p.road_seed < 0 else p.road_seed
            path = NetworkPath(load_network(p.network), parse_legs(p.legs), road_seed)
            self.drive = simulate_path(sc, path, seed=p.seed, duration_s=p.duration_s or None,
                                       vehicle=vehicle, truth_vehicle=truth, gps_noise_m=gps.noise_m)
        else:
            self.drive = simulate(sc, seed=p.seed, duration_s=p.duration_s or None, vehicle=vehicle, gps=gps,
                                  road_seed=None if p.road_seed < 0 else p.road_seed, truth_vehicle=truth)
        self.t_next = 0 if state is None else int(state)  # stream time (ns) of the next batch's start
        d = self.drive
        self._streams = {
            "suspension": (d.t_ns, dict(d.suspension)),
            "speed": (d.speed_t_ns, {"speed": d.speed}),
            "gps": (d.gps_t_ns, dict(d.gps)),
        }
        if p.truth:
            self._streams["truth"] = (d.t_ns, {
                "elevation": d.truth["elevation"], "distance": d.truth["distance"], "gq_n0": d.truth["gq_n0"],
                "class_index": class_index(d.truth["road_class"])})
        self._t_end = int(d.t_ns[-1])

    def _poll(self) -> dict[str, Batch] | None:
        if self.t_next > self._t_end:
            return None
        span = 10_000_000 * max(1, self.context.batch_samples(100.0))
        t0, t1 = self.t_next, self.t_next + span
        out: dict[str, Batch] = {}
        for port, (t, cols) in self._streams.items():
            i0, i1 = np.searchsorted(t, [t0, t1])
            out[port] = Batch(t[i0:i1], {k: v[i0:i1] for k, v in cols.items()})
        self.t_next = t1
        return out

    def _snapshot(self) -> int:
        return self.t_next


class NetworkPath:
    """A path over a road network (legs through intersections): the road and the position along it.

    Path distance ``s`` runs from 0 at the first leg's start; on leg k (way w, direction r, from chainage
    c0) the chainage is ``c0 + r (s - S_k)``. The road under the tyre is the lane profile of (w, r).
    """

    def __init__(self, network: Any, legs: list[Any], road_seed: int, dx: float = 0.05) -> None:
        network.check_legs(legs)
        self.network, self.legs, self.road_seed, self.dx = network, legs, int(road_seed), dx
        self.starts = np.concatenate([[0.0], np.cumsum([leg.length for leg in legs])])
        self.length = float(self.starts[-1])
        self._lanes: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

    def lane(self, way_id: str, direction: int) -> tuple[np.ndarray, np.ndarray]:
        """(chainage ascending, elevation) of one lane's road (cached)."""
        from roadstream.fleet.network import lane_profile

        key = (way_id, direction)
        if key not in self._lanes:
            c, z = lane_profile(self.network.way(way_id), direction, self.road_seed, self.dx)
            self._lanes[key] = (c, z) if direction > 0 else (c[::-1].copy(), z[::-1].copy())
        return self._lanes[key]

    def locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(leg index, chainage) of path distances (clipped to the path)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.legs) - 1)
        c0 = np.array([leg.start for leg in self.legs])[k]
        r = np.array([leg.direction for leg in self.legs])[k]
        return k, c0 + r * (s - self.starts[k])

    def elevation(self, s: np.ndarray) -> np.ndarray:
        k, c = self.locate(s)
        z = np.empty(c.size)
        for i, leg in enumerate(self.legs):
            m = k == i
            if m.any():
                lc, lz = self.lane(leg.way, leg.direction)
                z[m] = np.interp(c[m], lc, lz)
        return z

    def latlon(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k, c = self.locate(s)
        x, y = np.empty(c.size), np.empty(c.size)
        for i, leg in enumerate(self.legs):
            m = k == i
            if m.any():
                x[m], y[m] = self.network.xy_at(leg.way, c[m])
        return self.network.to_latlon(x, y)


def simulate_path(scenario: Any, path: NetworkPath, seed: int = 0, *, duration_s: float | None = None,
                  vehicle: Any = None, truth_vehicle: Any = None, gps_noise_m: float = 1.5) -> Any:
    """roadstream.scenarios.simulate over a network path: the same sensors, clocks and lead-in
    (the path's first metres mirrored before distance 0), with the path's road and positions."""
    from roadstream.physics.road import RoadProfile
    from roadstream.physics.sensors import AccelSpec
    from roadstream.physics.simulate import integrate
    from roadstream.physics.vehicle import VehicleParams
    from roadstream.scenarios import Drive, sample_sensors

    vehicle = vehicle or VehicleParams()
    truth_vehicle = truth_vehicle or vehicle
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    v0 = float(scenario.speeds_kmh[0]) / 3.6
    dx = path.dx
    xs = np.arange(int(np.ceil(path.length / dx)) + 1) * dx
    zs = path.elevation(xs)
    pad = int(np.ceil((scenario.lead_in_s * v0 + 1.0) / dx))
    z = np.concatenate([zs[1:pad + 1][::-1], zs])
    nan = np.full(z.size, np.nan)
    road = RoadProfile(np.arange(z.size) * dx, z, nan, np.full(z.size, "?"), dx)
    lead_m = pad * dx
    run_s = duration_s if duration_s is not None else path.length / v0
    run_s = float(np.floor(run_s * scenario.fs_sensor + 1e-9) / scenario.fs_sensor)
    fs_sim = scenario.fs_sim
    dec = int(round(fs_sim / scenario.fs_sensor))
    sim = integrate(truth_vehicle, road, speeds=(v0,), segment_ends=(float(road.distance[-1]),),
                    duration_s=scenario.lead_in_s + run_s, fs_sim=fs_sim, s0=lead_m - scenario.lead_in_s * v0)
    start = int(round(scenario.lead_in_s * fs_sim))
    accel = AccelSpec(noise_sigma=scenario.noise_sigma, antialias_hz=40.0)
    out = sample_sensors(sim, scenario, accel, rng, start, fs_sim, dec, lead_m,
                         lambda d: (np.full(d.size, "?", object), np.full(d.size, np.nan)))  # no classes on a network
    g_idx = out.gps_idx
    lat, lon = path.latlon(sim.distance[g_idx] - lead_m)
    dn, de = rng.standard_normal(lat.shape) * gps_noise_m, rng.standard_normal(lat.shape) * gps_noise_m
    lat = lat + np.degrees(dn / 6_371_008.8)
    lon = lon + np.degrees(de / (6_371_008.8 * np.cos(np.radians(lat))))
    gps = {"latitude": lat, "longitude": lon, "altitude": np.full(lat.size, 520.0)}
    return Drive(scenario, seed, out.t_ns, out.suspension, out.speed_t_ns, out.speed, out.gps_t_ns, gps, out.truth,
                 truth_vehicle, vehicle)
