"""The road from Eq. 5 inverted: a linear, car-parameterised estimator that needs no training.

Eq. 5 (with Eq. 3 and 4, whatever the spring and damper are) gives the road exactly:

    mu zu'' = Fs + Fd - kt (zu - zr),   ms zs'' = -Fs - Fd
    =>  zr = zu + (mu zu'' + ms zs'') / kt = zu + (a_u + r a_s) / W^2,   r = ms/mu, W^2 = kt/mu

The NARX's target is this road high-passed in time (2nd-order Butterworth at ``hp_hz``, 0.05 Hz):

    HP(zr) = HP(zu) + HP((a_u + r a_s) / W^2),   HP(zu) = HP(I^2 a_u)

with I^2 a fourth-order double integration (:func:`_filters`): two second-order IIR filters of
the two accelerations. It is the linear core of the NARX's own
structure (feedback 1:2, inputs 0:2), with the car's two ratios instead of trained weights, so it
holds for any car whose (ms/mu, kt/mu) is known (identified online: roadstream.kernels.online_id)
and at any speed, and it cannot saturate or run away. Measured (tools/compare_road_inverse.py):
in-band R^2 0.98-0.99 on P1, P2, P4 and P5 where the NARX gives 0.62-0.98; docs/narx.md.

The output convention is the NARX's: sample k estimates the road at t_{k - delay} (the sensors'
anti-alias filter delays the accelerations by about one 10 ms sample). Non-finite accelerations
are read as 0 (as the NARX does). Pure kernel: ``road_inverse_run(params, state, a_s, a_u, car)``;
chunked processing equals one pass to the bit (compiled sosfilt, bit-identical to scipy's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import butter

from roadstream.kernels.sos import sosfilt_fast

__all__ = ["RoadInverseParams", "RoadInverseState", "road_inverse_init", "road_inverse_run"]


@dataclass(frozen=True)
class RoadInverseParams:
    hp_hz: float = 0.05
    fs: float = 100.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hp_hz) and 0 < self.hp_hz < 0.5 * self.fs and math.isfinite(self.fs)):
            raise ValueError(f"road inverse: hp_hz {self.hp_hz!r} must lie in (0, fs/2), fs {self.fs!r}")


@dataclass(frozen=True)
class RoadInverseState:
    zi: np.ndarray  # (sections, 2, 2): the low-pass of a_u and the high-pass of the tyre term


@lru_cache(maxsize=8)
def _filters(hp_hz: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """(HP(zu) from a_u, HP of the tyre term): one biquad each.

    The double integral of a_u is Numerov's (Stormer's) rule, x_k - 2 x_{k-1} + x_{k-2} =
    T^2 (a_k + 10 a_{k-1} + a_{k-2}) / 12, fourth-order accurate: its gain at 10 Hz, 100 Hz
    sampling, is 1.0006 (the trapezoid's, i.e. the bilinear 1/s^2, 0.935). Its double pole at
    z = 1 cancels the high-pass's double zero, which leaves one stable biquad."""
    hp = butter(2, hp_hz, "high", fs=fs, output="sos")
    b, a = hp[0, :3], hp[0, 3:]
    g = b[0]  # b = g [1, -2, 1]
    t2 = 1.0 / (fs * fs)
    zu = np.array([[g * t2 / 12.0, 10.0 * g * t2 / 12.0, g * t2 / 12.0, a[0], a[1], a[2]]])
    return zu, hp


def road_inverse_init(params: RoadInverseParams) -> RoadInverseState:
    zu, _ = _filters(params.hp_hz, params.fs)
    return RoadInverseState(np.zeros((zu.shape[0], 2, 2)))


def road_inverse_run(params: RoadInverseParams, state: RoadInverseState, acc_sprung: np.ndarray,
                     acc_unsprung: np.ndarray, car: tuple[float, float]) -> tuple[RoadInverseState, np.ndarray]:
    """(new state, HP(zr) estimates): ``car`` = (ms/mu, kt/mu) of the car driven."""
    r, w2 = car
    if not (math.isfinite(r) and math.isfinite(w2) and r > 0 and w2 > 0):
        raise ValueError(f"road inverse: car (ms/mu, kt/mu) must be finite and > 0, got {car!r}")
    a_s = np.nan_to_num(np.asarray(acc_sprung, float), nan=0.0, posinf=0.0, neginf=0.0)
    a_u = np.nan_to_num(np.asarray(acc_unsprung, float), nan=0.0, posinf=0.0, neginf=0.0)
    zu, hp = _filters(params.hp_hz, params.fs)
    y_zu, zi_zu = sosfilt_fast(zu, a_u, state.zi[:, :, 0])
    y_hp, zi_hp = sosfilt_fast(hp, (a_u + r * a_s) / w2, state.zi[:, :, 1])
    return RoadInverseState(np.stack([zi_zu, zi_hp], axis=2)), y_zu + y_hp
