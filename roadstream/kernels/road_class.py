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

from roadstream.analysis.iso8608 import CLASS_LETTERS, GD_A
from roadstream.analysis.psd import resample_to_distance
from roadstream.kernels.window import append_tail

__all__ = ["RoadClassParams", "RoadClassState", "RoadClassOutput", "road_class_init_state", "road_class_run",
           "CLASS_LETTERS", "fit_gd", "class_hysteresis", "RoadClassLanes", "road_class_lanes_init",
           "road_class_lanes"]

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


def fit_gd(params: RoadClassParams, y: np.ndarray, ds: np.ndarray) -> float:
    """Gd(n0) of one window: y (m) at distance steps ds (m), resampled to dx, Welch PSD, the band mean of
    G_i (n_i / n0)^2 (fit_gd_n0's arithmetic, without its confidence statistics); NaN where the window is
    too short (min_distance_m), not finite or has no bin in the band."""
    from roadstream.analysis.iso8608 import N0
    from roadstream.analysis.psd import displacement_psd

    dist = np.cumsum(ds)
    if not np.all(np.isfinite(y)) or dist[-1] - dist[0] < params.min_distance_m:
        return math.nan
    try:
        _, z = resample_to_distance(dist, y, params.dx)
        psd = displacement_psd(z, params.dx, segment_m=params.segment_m)
    except ValueError:
        return math.nan
    n_lo, n_hi = float(params.band[0]), float(params.band[1])
    nyq = 0.5 / psd.dx
    sel = np.flatnonzero((psd.n >= n_lo) & (psd.n <= n_hi) & (psd.n > 0) & (psd.n < nyq * (1 - 1e-9)))
    if sel.size == 0:
        return math.nan
    return float(np.mean(psd.g[sel] * (psd.n[sel] / N0) ** 2.0))


def class_hysteresis(params: RoadClassParams, held: int, gd: float) -> int:
    """The held class after a fit ``gd``: c = log4(gd / Gd_A); a new class round(c) (clipped to A-H) only
    when none is held yet or |c - held| > 1/2 + hysteresis; a fit that is not finite and positive keeps it."""
    if not (math.isfinite(gd) and gd > 0):
        return held
    c = math.log(gd / GQ_A, 4.0)
    if held < 0 or abs(c - held) > 0.5 + params.hysteresis:
        return int(min(max(round(c), 0), len(CLASS_LETTERS) - 1))
    return held


def road_class_run(params: RoadClassParams, state: RoadClassState, narx_y: np.ndarray,
                   speed: np.ndarray) -> tuple[RoadClassState, RoadClassOutput]:
    """Class estimate per sample. narx_y: NARX road estimate (m); speed: m/s at the same instants."""
    y_new = np.asarray(narx_y, float)
    v = np.asarray(speed, float)
    if y_new.ndim != 1 or y_new.shape != v.shape:
        raise ValueError(f"road class: narx_y and speed must be 1-D of equal length, got {y_new.shape} and {v.shape}")
    ds_new = np.where(np.isfinite(v), np.abs(v), 0.0) * params.dt
    # the window and the new samples, as views of growing backings (append_tail: no copy of the window)
    y_all = append_tail(state.y, y_new)
    ds_all = append_tail(state.ds, ds_new)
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
            f = fit_gd(params, y_all[lo: off + i + 1], ds_all[lo: off + i + 1])
            gd = f if math.isfinite(f) and f > 0 else gd
            k_cls = class_hysteresis(params, k_cls, f)
        start = i
    cls[start:] = k_cls
    fits[start:] = gd
    # the class set at sample i applies from sample i on (it used samples up to i)
    keep = min(W, y_all.size)
    new_state = RoadClassState(y_all[y_all.size - keep:], ds_all[ds_all.size - keep:], state.n + N, k_cls, gd)
    held = np.where(cls >= 0, cls, CLASS_LETTERS.index(params.initial_class))
    gq = GQ_A * 4.0 ** held.astype(float)
    gamma = gq / _gq(CLASS_LETTERS.index(params.reference_class))
    return new_state, RoadClassOutput(cls, gq, gamma, fits)


@dataclass(frozen=True)
class RoadClassLanes:
    """The class estimate's state per lane (fleet-ingest: one lane per vehicle): ring buffers of the last
    samples (lane, R) with R >= window_samples + the rows of a step, and per lane (A,) the samples seen,
    the held class, the latest fit and the fit phase."""

    y: np.ndarray  # (A, R) m
    ds: np.ndarray  # (A, R) m
    n: np.ndarray  # (A,) int64
    class_index: np.ndarray  # (A,) int64, -1 before the first fit
    gd_fit: np.ndarray  # (A,) m^3
    phase: np.ndarray  # (A,) int64: fit after sample g when (g + 1 + phase) % update_every == 0


def road_class_lanes_init(params: RoadClassParams, lanes: int, ring: int) -> RoadClassLanes:
    if ring < params.window_samples:
        raise ValueError(f"road class lanes: ring {ring} shorter than the window {params.window_samples}")
    return RoadClassLanes(np.zeros((lanes, ring)), np.zeros((lanes, ring)), np.zeros(lanes, np.int64),
                          np.full(lanes, -1, np.int64), np.full(lanes, math.nan),
                          np.full(lanes, params.phase, np.int64))


def road_class_lanes(params: RoadClassParams, state: RoadClassLanes, narx_y: np.ndarray, speed: np.ndarray,
                     counts: np.ndarray, inplace: bool = False) -> tuple[RoadClassLanes, np.ndarray, int]:
    """:func:`road_class_run` over lanes: narx_y, speed (N, A), lane a using its first counts[a] rows.

    Returns (new state, the held class per row (N, A), 0 = A ..., ``initial_class`` before the first fit,
    the number of fits). The ring writes are vectorised; each fit (once per lane per update_every samples)
    is :func:`fit_gd` on the lane's window, then :func:`class_hysteresis`. N + window_samples must not
    exceed the ring length. Pure: the state passed in is not modified, unless ``inplace`` (the caller owns
    the state and drops the old one): then the two ring buffers are written in place instead of copied,
    the same result (fleet-ingest: 2 x 9 MB less to copy per 1000-vehicle step, ~4.5 ms of ~55 ms).
    """
    N, A = narx_y.shape
    R, W, U = state.y.shape[1], params.window_samples, params.update_every
    if N + W > R:
        raise ValueError(f"road class lanes: {N} rows and the window {W} do not fit the ring {R}")
    cnt = np.asarray(counts, np.int64)
    ds = np.where(np.isfinite(speed), np.abs(speed), 0.0) * params.dt
    n0 = state.n
    ri, li = np.nonzero(np.arange(N)[:, None] < cnt[None, :])
    pos = (n0[li] + ri) % R
    ring_y, ring_ds = (state.y, state.ds) if inplace else (state.y.copy(), state.ds.copy())
    ring_y[li, pos] = narx_y[ri, li]
    ring_ds[li, pos] = ds[ri, li]
    held, gd = state.class_index.copy(), state.gd_fit.copy()
    cls = np.broadcast_to(held, (N, A)).copy()
    # fit after sample g when (g + 1 + phase) % U == 0 and g + 1 >= W: row i = g - n0
    first = (-(n0 + 1 + state.phase)) % U
    fit_rows, fit_lanes = [], []
    for k in range(N // U + 2):
        i = first + k * U
        ok = (i < cnt) & (n0 + i + 1 >= W)
        fit_rows.append(i[ok])
        fit_lanes.append(np.flatnonzero(ok))
    fr, fl = np.concatenate(fit_rows), np.concatenate(fit_lanes)
    order = np.lexsort((fr, fl))
    for i, lane in zip(fr[order].tolist(), fl[order].tolist(), strict=True):
        idx = np.arange(int(n0[lane]) + i + 1 - W, int(n0[lane]) + i + 1) % R
        f = fit_gd(params, ring_y[lane, idx], ring_ds[lane, idx])
        if math.isfinite(f) and f > 0:
            gd[lane] = f
        k_new = class_hysteresis(params, int(held[lane]), f)
        if k_new != held[lane]:
            held[lane] = k_new
            cls[i:, lane] = k_new
    new = RoadClassLanes(ring_y, ring_ds, n0 + cnt, held, gd, state.phase)
    return new, np.where(cls >= 0, cls, CLASS_LETTERS.index(params.initial_class)), int(fr.size)
