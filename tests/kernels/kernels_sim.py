"""Direct test-data simulation for the kernel tests (not the project's truth simulator).

Road: exact OU of Eq. 1 in distance at the 1 kHz spacing; car: RK4 at 1 kHz with the road
linearly interpolated; accelerations sampled at 100 Hz from the exact state, plus noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.signal import butter, sosfiltfilt

from roadstream.kernels.road_model import ROAD_CLASS_GQ, simulate_ou_road
from roadstream.physics.vehicle import VehicleParams


@nb.njit(cache=True)
def _acc(veh, zs, vs, zu, vu, zr):
    d = zs - zu
    w = vs - vu
    aw = abs(w)
    sg = 1.0 if w > 0 else (-1.0 if w < 0 else 0.0)
    fs = veh[2] * d + veh[3] * d * d * d
    fd = veh[4] * w + veh[5] * math.sqrt(aw) * sg + veh[6] * aw  # Eq. 3 as printed: +cs_a |v|
    ft = veh[7] * (zu - zr)
    return (-fs - fd) / veh[0], (fs + fd - ft) / veh[1]


@nb.njit(cache=True)
def _car(veh, zr, h, decim):
    n = zr.shape[0]
    m = (n - 1) // decim + 1
    out = np.zeros((m, 6))  # zs, vs, zu, vu, as, au
    s = np.array([zr[0], 0.0, zr[0], 0.0])
    k = np.zeros((4, 4))
    j = 0
    for i in range(n):
        if i % decim == 0:
            a_s, a_u = _acc(veh, s[0], s[1], s[2], s[3], zr[i])
            out[j, 0:4] = s
            out[j, 4] = a_s
            out[j, 5] = a_u
            j += 1
        if i == n - 1:
            break
        r0 = zr[i]
        r1 = zr[i + 1]
        rm = 0.5 * (r0 + r1)
        for st in range(4):
            c = 0.0 if st == 0 else (0.5 if st < 3 else 1.0)
            rr = r0 if st == 0 else (rm if st < 3 else r1)
            t = s.copy()
            if st > 0:
                t += c * h * k[st - 1]
            a_s, a_u = _acc(veh, t[0], t[1], t[2], t[3], rr)
            k[st, 0] = t[1]
            k[st, 1] = a_s
            k[st, 2] = t[3]
            k[st, 3] = a_u
        s = s + (h / 6.0) * (k[0] + 2 * k[1] + 2 * k[2] + k[3])
    return out


@dataclass
class SimData:
    t_ns: np.ndarray
    z: np.ndarray  # (N, 2) measured
    z_clean: np.ndarray
    truth: np.ndarray  # (N, 5) [zs, vs, zu, vu, zr]
    speed: float
    dt: float


def simulate(duration_s: float = 30.0, speed: float = 10.0, road_class: str = "C", sigma: float = 0.001,
             bias: float = 0.0, seed: int = 1, vehicle: VehicleParams | None = None) -> SimData:
    veh = (vehicle or VehicleParams()).as_array()
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * 1000)) + 1
    zr = simulate_ou_road(n, speed / 1000.0, ROAD_CLASS_GQ[road_class], rng)
    out = _car(veh, zr, 1e-3, 10)
    truth = np.column_stack([out[:, :4], zr[::10][: out.shape[0]]])
    zc = out[:, 4:6].copy()
    z = zc + sigma * rng.standard_normal(zc.shape) + bias
    t = np.arange(out.shape[0], dtype=np.int64) * 10_000_000
    return SimData(t_ns=t, z=z, z_clean=zc, truth=truth, speed=speed, dt=0.01)


def band(y: np.ndarray, ds: float, lam_min: float = 0.5, lam_max: float = 30.0) -> np.ndarray:
    sos = butter(4, [1.0 / lam_max, 1.0 / lam_min], btype="band", fs=1.0 / ds, output="sos")
    return sosfiltfilt(sos, y)


def inband(est: np.ndarray, true: np.ndarray, ds: float, skip: int) -> tuple[float, float, float]:
    """(R^2, RMSE, rms of truth) of the in-band (0.5-30 m) profiles, from sample `skip`."""
    e = band(est, ds)[skip:]
    r = band(true, ds)[skip:]
    sse = float(np.sum((e - r) ** 2))
    sst = float(np.sum((r - r.mean()) ** 2))
    return 1.0 - sse / sst, math.sqrt(sse / r.size), float(np.sqrt(np.mean(r**2)))
