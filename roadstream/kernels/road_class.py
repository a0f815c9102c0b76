"""Sliding-window ISO 8608 road-class estimate from the NARX road estimate (feeds PASCKF's gamma).

Every ``update_every`` samples, the last ``window_s`` seconds of the NARX estimate y(t) are
mapped to distance with the speed (s_k = sum v_j dt), resampled onto a uniform grid (dx),
and the PSD level is fitted over ``band`` (cycles/m) with waviness 2
(roadstream.analysis.iso8608.fit_gd_n0: the unbiased band mean of G_i (n_i / n0)^2):

    Gd_hat(n0)   fitted level (m^3)
    c = log4(Gd_hat / 16e-6)          continuous class index (A = 0, B = 1, ...)

Hysteresis: the held class k changes only when |c - k| > 1/2 + hysteresis, i.e. the fit lies
``hysteresis`` class-widths beyond the boundary; then k = round(c). The output per sample:

    class_index   held class (0 = A ... 7 = H), -1 before the first fit
    gq            the held class's geometric-mean Gd(n0) (m^3): the PASCKF's Q scale (Eq. 26-27)
    gamma         gq / gq of ``reference_class`` (the Table 3 style ratio; 1 for C by default)
    gd_fit        the latest raw fit (m^3), NaN before the first

Before the first fit the class is ``initial_class``. Band default 0.1-1 cycles/m (1-10 m): well
inside the NARX's band at 20-70 km/h. The update instants depend only on the global sample
count, so chunked processing equals one pass.

>>> p = RoadClassParams()
>>> s = road_class_init_state(p)
>>> s, out = road_class_run(p, s, np.zeros(50), np.full(50, 10.0))
>>> out.class_index[:2].tolist(), float(out.gq[0])
([-1, -1], 0.000256)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from roadstream.analysis.iso8608 import CLASS_LETTERS, GD_A, fit_gd_n0
from roadstream.analysis.psd import resample_to_distance

__all__ = ["RoadClassParams", "RoadClassState", "RoadClassOutput", "road_class_init_state", "road_class_run",
           "CLASS_LETTERS"]

GQ_A = GD_A


def _gq(index: int) -> float:
    return GQ_A * 4.0**index


@dataclass(frozen=True)
class RoadClassParams:
    window_s: float = 10.0
    update_every: int = 100  # samples (1 s at 100 Hz)
    dt: float = 0.01
    band: tuple[float, float] = (0.1, 1.0)  # cycles/m
    dx: float = 0.05  # m
    segment_m: float = 20.0  # Welch segment
    min_distance_m: float = 40.0  # no fit over a shorter window (car slow or stopped)
    hysteresis: float = 0.2  # class widths beyond the boundary
    initial_class: str = "C"
    reference_class: str = "C"
    phase: int = 0  # fit after sample g when (g + 1 + phase) % update_every == 0 (fleet-ingest staggers vehicles)

    def __post_init__(self) -> None:
        if self.initial_class not in CLASS_LETTERS or self.reference_class not in CLASS_LETTERS:
            raise ValueError(f"road class params: classes must be one of {CLASS_LETTERS!r}")
        if not (self.window_s > 0 and self.update_every >= 1 and self.dt > 0 and 0 < self.band[0] < self.band[1]
                and self.phase >= 0):
            raise ValueError(f"road class params: invalid window/update/band {self!r}")

    @property
    def window_samples(self) -> int:
        return int(round(self.window_s / self.dt))


@dataclass(frozen=True)
class RoadClassState:
    y: np.ndarray  # last <= window_samples NARX samples (m)
    ds: np.ndarray  # their distance steps v dt (m)
    n: int  # samples seen
    class_index: int  # held class, -1 before the first fit
    gd_fit: float  # latest raw fit (m^3)


@dataclass(frozen=True)
class RoadClassOutput:
    class_index: np.ndarray  # int64, -1 before the first fit
    gq: np.ndarray  # m^3
    gamma: np.ndarray
    gd_fit: np.ndarray  # m^3

    def letters(self) -> np.ndarray:
        return np.array([CLASS_LETTERS[i] if i >= 0 else "?" for i in self.class_index], dtype=object)


def road_class_init_state(params: RoadClassParams) -> RoadClassState:
    return RoadClassState(np.empty(0), np.empty(0), 0, -1, math.nan)


def _fit(params: RoadClassParams, y: np.ndarray, ds: np.ndarray) -> float:
    dist = np.cumsum(ds)
    if not np.all(np.isfinite(y)) or dist[-1] - dist[0] < params.min_distance_m:
        return math.nan
    _, z = resample_to_distance(dist, y, params.dx)
    try:
        return float(fit_gd_n0(z, params.dx, band=params.band, segment_m=params.segment_m).gd_n0)
    except ValueError:
        return math.nan


def road_class_run(params: RoadClassParams, state: RoadClassState, narx_y: np.ndarray,
                   speed: np.ndarray) -> tuple[RoadClassState, RoadClassOutput]:
    """Class estimate per sample. narx_y: NARX road estimate (m); speed: m/s at the same instants."""
    y_new = np.asarray(narx_y, float)
    v = np.asarray(speed, float)
    if y_new.ndim != 1 or y_new.shape != v.shape:
        raise ValueError(f"road class: narx_y and speed must be 1-D of equal length, got {y_new.shape} and {v.shape}")
    ds_new = np.where(np.isfinite(v), np.abs(v), 0.0) * params.dt
    y_all = np.concatenate([state.y, y_new])
    ds_all = np.concatenate([state.ds, ds_new])
    off = state.y.size  # index of the chunk's first sample in y_all
    W = params.window_samples
    N = y_new.size
    cls = np.empty(N, dtype=np.int64)
    fits = np.empty(N)
    k_cls, gd = state.class_index, state.gd_fit
    start = 0
    # global sample number of chunk sample i is state.n + i; update after sample g when (g + 1 + phase) % U == 0
    first = (-(state.n + 1 + params.phase)) % params.update_every
    for i in range(first, N, params.update_every):
        cls[start:i] = k_cls
        fits[start:i] = gd
        g = state.n + i
        if g + 1 >= W:
            lo = off + i + 1 - W
            f = _fit(params, y_all[lo: off + i + 1], ds_all[lo: off + i + 1])
            if math.isfinite(f) and f > 0:
                gd = f
                c = math.log(f / GQ_A, 4.0)
                if k_cls < 0 or abs(c - k_cls) > 0.5 + params.hysteresis:
                    k_cls = int(min(max(round(c), 0), len(CLASS_LETTERS) - 1))
        start = i
    cls[start:] = k_cls
    fits[start:] = gd
    # the class set at sample i applies from sample i on (it used samples up to i)
    keep = min(W, y_all.size)
    new_state = RoadClassState(y_all[y_all.size - keep:].copy(), ds_all[ds_all.size - keep:].copy(),
                               state.n + N, k_cls, gd)
    held = np.where(cls >= 0, cls, CLASS_LETTERS.index(params.initial_class))
    gq = GQ_A * 4.0 ** held.astype(float)
    gamma = gq / _gq(CLASS_LETTERS.index(params.reference_class))
    return new_state, RoadClassOutput(cls, gq, gamma, fits)
