"""Truth simulation: the nonlinear quarter car driven over a road in distance.

The car (roadstream.physics.vehicle, Eq. 3-5) is integrated with classic RK4 at ``fs_sim``
(1 kHz by default, >= 1 kHz in the realistic protocol), with the road elevation linearly
interpolated between its distance samples at every RK4 stage. The vehicle's distance follows
its speed profile (piecewise-constant speeds per route segment, ramped linearly over
``speed_ramp_m``), so changing the speed changes the time history but never the road.

The recorded part starts after ``lead_in_s`` seconds on road of the first segment's class,
so the car is in its driven steady state at t = 0 and distance = 0.

Twin protocol (``twin=True``): the truth is the estimator's own discrete model: RK4 at the
sensor rate (100 Hz) with the road sampled at the sensor instants and linearly interpolated,
no anti-alias filter.

>>> from roadstream.physics.road import generate_route
>>> road = generate_route("C:50", seed=1, lead_in_m=20.0)
>>> out = integrate(VehicleParams(), road, speeds=(10.0,), segment_ends=(70.0,), duration_s=1.0)
>>> out.t.shape
(1001,)
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from roadstream.kernels.force_law import accel as _acc

from .road import RoadProfile
from .vehicle import VehicleParams

__all__ = ["Integration", "integrate"]


@numba.njit(cache=True)
def _road_at(x: float, dx: float, z: np.ndarray) -> float:
    u = x / dx
    i = int(np.floor(u))
    if i < 0:
        return z[0]
    if i >= z.shape[0] - 1:
        return z[z.shape[0] - 1]
    w = u - i
    return z[i] * (1.0 - w) + z[i + 1] * w


@numba.njit(cache=True)
def _speed_at(x: float, ends: np.ndarray, speeds: np.ndarray, ramp: float) -> float:
    # piecewise-constant speed per segment, linear ramp of length `ramp` centred on each boundary
    n = speeds.shape[0]
    for j in range(n - 1):
        if x < ends[j] - 0.5 * ramp:
            return speeds[j]
        if x < ends[j] + 0.5 * ramp:
            w = (x - (ends[j] - 0.5 * ramp)) / ramp
            return speeds[j] * (1.0 - w) + speeds[j + 1] * w
    return speeds[n - 1]


@numba.njit(cache=True)
def _rk4_loop(p: np.ndarray, h: float, n: int, dx: float, z: np.ndarray, ends: np.ndarray,
              speeds: np.ndarray, ramp: float, x0: np.ndarray, s0: float, out_state: np.ndarray,
              out_acc: np.ndarray, out_dist: np.ndarray, out_speed: np.ndarray, out_zr: np.ndarray) -> None:
    zs, vs, zu, vu = x0[0], x0[1], x0[2], x0[3]
    s = s0
    for k in range(n):
        v = _speed_at(s, ends, speeds, ramp)
        zr0 = _road_at(s, dx, z)
        a1s, a1u = _acc(p, zs, vs, zu, vu, zr0)
        out_state[k, 0] = zs
        out_state[k, 1] = vs
        out_state[k, 2] = zu
        out_state[k, 3] = vu
        out_acc[k, 0] = a1s
        out_acc[k, 1] = a1u
        out_dist[k] = s
        out_speed[k] = v
        out_zr[k] = zr0
        if k == n - 1:
            break
        # distance advances with the speed (midpoint rule), then the road is read at each RK4 stage
        vm = _speed_at(s + 0.5 * h * v, ends, speeds, ramp)
        s_half = s + 0.5 * h * vm
        s_next = s + h * vm
        zr_half = _road_at(s_half, dx, z)
        zr1 = _road_at(s_next, dx, z)
        # stages 2-4 of RK4 share one call of the force law (inlined by numba at every call site: fewer
        # sites, faster compile); k_j = (stage velocity, a_s, stage velocity, a_u) and the sums run in the
        # order of h/6 (k1 + 2 k2 + 2 k3 + k4), bit for bit
        c0, c1, c2, c3 = vs, a1s, vu, a1u
        q0, q1, q2, q3 = c0, c1, c2, c3
        for j in range(3):
            c = h if j == 2 else 0.5 * h
            zr_j = zr1 if j == 2 else zr_half
            tv = vs + c * c1
            tw = vu + c * c3
            a_s, a_u = _acc(p, zs + c * c0, tv, zu + c * c2, tw, zr_j)
            c0, c1, c2, c3 = tv, a_s, tw, a_u
            if j == 2:
                q0, q1, q2, q3 = q0 + c0, q1 + c1, q2 + c2, q3 + c3
            else:
                q0, q1, q2, q3 = q0 + 2.0 * c0, q1 + 2.0 * c1, q2 + 2.0 * c2, q3 + 2.0 * c3
        zs += h / 6.0 * q0
        vs += h / 6.0 * q1
        zu += h / 6.0 * q2
        vu += h / 6.0 * q3
        s = s_next


@dataclass(frozen=True)
class Integration:
    """Truth at the integrator rate: t (s), state [zs, zs', zu, zu'], acc [zs'', zu''], distance, speed, zr."""

    t: np.ndarray
    state: np.ndarray
    acc: np.ndarray
    distance: np.ndarray
    speed: np.ndarray
    zr: np.ndarray


def integrate(vehicle: VehicleParams, road: RoadProfile, *, speeds: tuple[float, ...],
              segment_ends: tuple[float, ...], duration_s: float, fs_sim: float = 1000.0,
              speed_ramp_m: float = 10.0, x0: np.ndarray | None = None, s0: float = 0.0) -> Integration:
    """Integrate the car over ``road`` from distance ``s0`` for ``duration_s`` seconds.

    ``speeds`` (m/s) hold on the route segments that end at ``segment_ends`` (m, along ``road``).
    ``x0`` defaults to rest at static equilibrium on the road at the start distance ``s0`` (m).
    """
    if duration_s <= 0:
        raise ValueError(f"simulation duration {duration_s!r}: must be > 0 s")
    sp = np.asarray(speeds, float)
    if sp.size == 0 or np.any(~np.isfinite(sp)) or np.any(sp <= 0):
        raise ValueError(f"simulation speed {speeds!r}: every speed must be a positive number of m/s")
    h = 1.0 / fs_sim
    n = int(round(duration_s * fs_sim)) + 1
    if x0 is None:
        z0 = float(road.at(np.array([s0]))[0])
        x0 = np.array([z0, 0.0, z0, 0.0])
    state = np.empty((n, 4))
    acc = np.empty((n, 2))
    dist = np.empty(n)
    speed = np.empty(n)
    zr = np.empty(n)
    _rk4_loop(vehicle.as_array(), h, n, road.dx, road.elevation, np.asarray(segment_ends, float), sp,
              float(speed_ramp_m), np.asarray(x0, float), float(s0), state, acc, dist, speed, zr)
    return Integration(np.arange(n) * h, state, acc, dist, speed, zr)
