"""Synthetic vehicle: the truth simulation (roadstream.scenarios) emitted as the v1 input streams."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage

CLASS_LETTERS = "ABCDEFGH"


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
