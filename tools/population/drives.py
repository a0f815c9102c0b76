"""What each car drives: route, speed profile and sensors, a deterministic function of the car's seed.

Drive kinds, by ``seed % 10`` (5 joint, 3 single, 2 measured in every 10 consecutive seeds):

    joint     0 2 4 6 8   all five classes A-E in a random order (A-B-D-C-E ...), equal lengths,
                          cross-faded over 10 m; 80-120 s
    single    1 5 9       one class drawn from A-E; 60-120 s
    measured  3 7         a random part (class A-C, >= 15 s), the measured profile (533 m), a random
                          tail (>= 10 s); 60-120 s, longer when the profile needs it at low speed

Speed: v_a uniform in 20-90 km/h, v_b = v_a x U(0.85, 1.15) (clipped to the range), the change
centred at 30-70 % of the drive over tau = 2-6 s, a 1 % wobble with a period of 8-30 s.
Every drive has a 10 s lead-in (same road, cut from the recording). Sensors: sensors.draw_sensor_spec.

Random streams (numpy SeedSequence([seed, k])): k = 1 the car (cars.py), 2 the plan, 3 the road,
4 the sensor noise.

>>> plan = drive_plan(900000)
>>> plan.kind, [p.kind for p in plan.parts] == [p.kind for p in drive_plan(900000).parts]
('joint', True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .roads import CLASS_GD, Part, Road, build_road
from .sensors import SensorSpec, draw_sensor_spec
from .truth import SpeedProfile

__all__ = ["KIND_BY_DIGIT", "DrivePlan", "drive_plan", "plan_road", "rng_for"]

KIND_BY_DIGIT = ("joint", "single", "joint", "measured", "joint", "single", "joint", "measured", "joint", "single")
MEASURED_LENGTH_M = 533.0
LEAD_S = 10.0
V_MIN, V_MAX = 20.0 / 3.6, 90.0 / 3.6
WOBBLE = 0.01


def rng_for(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(stream)]))


@dataclass(frozen=True)
class DrivePlan:
    """A drive: its parts from x = 0 (the first one extended back over the lead-in), speed, length, sensors."""

    seed: int
    kind: str
    parts: tuple[Part, ...]
    speed: SpeedProfile
    duration_s: float
    lead_s: float
    sensors: SensorSpec
    road_x0: float  # where the road starts (m, negative: the lead-in)

    def describe(self) -> str:
        route = "-".join(p.kind for p in self.parts)
        return (f"{self.kind} {route}, {self.duration_s:.0f} s, {self.speed.v_a * 3.6:.0f}->"
                f"{self.speed.v_b * 3.6:.0f} km/h")


def drive_plan(seed: int, duration_s: float | None = None, lead_s: float = LEAD_S) -> DrivePlan:
    """The drive of car ``seed``; ``duration_s`` overrides the drawn length and ``lead_s`` the lead-in (quick mode)."""
    rng = rng_for(seed, 2)
    kind = KIND_BY_DIGIT[int(seed) % 10]
    lo_T, hi_T = (80.0, 120.0) if kind == "joint" else (60.0, 120.0)
    T = float(rng.uniform(lo_T, hi_T))  # drawn even when overridden: the other draws stay the same
    T = T if duration_s is None else float(duration_s)
    lo_v, hi_v = V_MIN / (1 - WOBBLE), V_MAX / (1 + WOBBLE)
    v_a = float(rng.uniform(lo_v, hi_v))
    v_b = float(np.clip(v_a * rng.uniform(0.85, 1.15), lo_v, hi_v))
    classes = list(CLASS_GD)
    if kind == "measured":
        pre_s = max(15.0, 0.25 * T)
        need = pre_s + MEASURED_LENGTH_M / min(v_a, v_b) + 10.0
        if duration_s is None:
            T = max(T, need)
    speed = SpeedProfile(v_a, v_b, t_c=float(rng.uniform(0.3, 0.7)) * T, tau=float(rng.uniform(2.0, 6.0)),
                         wobble=WOBBLE * min(v_a, v_b), period=float(rng.uniform(8.0, 30.0)),
                         phase=float(rng.uniform(0, 2 * np.pi)))
    d_total = float(speed.distance(T))
    x0 = float(speed.distance(-lead_s)) - 2.0
    tail = 20.0
    if kind == "single":
        parts = [Part(classes[int(rng.integers(0, 5))], d_total + tail - x0)]
    elif kind == "joint":
        order = [classes[i] for i in rng.permutation(5)]
        seg = d_total / 5
        parts = [Part(c, seg) for c in order]
        parts[0] = Part(order[0], seg - x0)
        parts[-1] = Part(order[-1], seg + tail)
    else:
        pre_m = float(speed.distance(pre_s))
        if pre_m + MEASURED_LENGTH_M > d_total - 5.0:  # quick mode: a short drive ends inside the profile
            pre_m = max(10.0, 0.3 * d_total)
        rest = max(d_total + tail - pre_m - MEASURED_LENGTH_M, 20.0)
        parts = [Part(classes[int(rng.integers(0, 3))], pre_m - x0), Part("M", MEASURED_LENGTH_M),
                 Part(classes[int(rng.integers(0, 3))], rest)]
    return DrivePlan(seed=int(seed), kind=kind, parts=tuple(parts), speed=speed, duration_s=T, lead_s=float(lead_s),
                     sensors=draw_sensor_spec(rng), road_x0=x0)


def plan_road(plan: DrivePlan, n_harmonics: int = 1500) -> Road:
    """The road of ``plan`` (its own random stream)."""
    return build_road(plan.parts, rng_for(plan.seed, 3), x0=plan.road_x0, n_harmonics=n_harmonics)
