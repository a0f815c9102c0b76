"""Accuracy metrics M1-M4 of shared/EVALUATION.md section 4.

Symbols:

    y_k, y_hat_k   true and estimated road elevation at sample k (m)
    e_k = y_hat_k - y_k,  y_bar = mean(y),  N samples

    RMSE = sqrt((1/N) sum e_k^2)                          (Eq. 29)
    MAE  = (1/N) sum |e_k|                                 (Eq. 30)
    R^2  = 1 - sum e_k^2 / sum (y_k - y_bar)^2             (Eq. 31)

RMSE >= MAE always (Cauchy-Schwarz); the paper's Tables 5 and 6 print the opposite.

    M1  paper metrics on the raw elevation, from t = t[0] + 5 s.
    M2  in-band metrics: both signals on a uniform distance grid, band-passed zero-phase
        (Butterworth, scipy.signal.sosfiltfilt) between wavelengths 0.5 m and 30 m
        (0.033-2 cycles/m), edge_m trimmed from both ends against filter transients, then
        RMSE, MAE, R^2, the correlation r and the amplitude gain
        gain = cov(y_hat, y) / var(y) (least-squares slope of estimate on truth; 1 when
        perfect, the 0.67 of EVALUATION section 3), and std_ratio = std(y_hat) / std(y).
    M3  ISO 8608 class accuracy over 100 m segments: the class of each estimated segment's
        Gd(n0) (iso8608.fit_gd_n0) against the class of the true segment's.
    M4  standard IRI error per 100 m segment (iri.iri_segments of each profile):
        median |IRI_hat - IRI| / IRI.

Inputs are numpy arrays; a NaN or inf in any input raises ValueError naming the field
and the first bad index. Pure functions, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import signal

from roadstream.analysis.iri import iri_segments
from roadstream.analysis.iso8608 import CLASS_LETTERS, DEFAULT_BAND, fit_gd_n0
from roadstream.analysis.psd import resample_to_distance

__all__ = [
    "ClassAccuracy",
    "ClassSegment",
    "InBandMetrics",
    "IriError",
    "IriSegmentError",
    "PaperMetrics",
    "bandpass_distance",
    "m1_paper",
    "m2_inband",
    "m3_class_accuracy",
    "m4_iri_error",
    "paper_metrics",
]

M2_WAVELENGTHS_M: tuple[float, float] = (0.5, 30.0)


@dataclass(frozen=True)
class PaperMetrics:
    """M1: RMSE, MAE (m), R^2 (Eq. 29-31) over n samples.

    >>> m1_paper(np.arange(1000) * 0.01, np.sin(np.arange(1000.0)), np.sin(np.arange(1000.0))).r2
    1.0
    """

    rmse: float
    mae: float
    r2: float
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class InBandMetrics:
    """M2: metrics of the band-passed profiles on a uniform distance grid dx (m).

    >>> x = np.arange(0, 300, 0.05); y = 0.01 * np.sin(2 * np.pi * x / 5)
    >>> round(m2_inband(x, y, y + 0.02 * np.sin(2 * np.pi * x / 60)).r2, 3)  # a 60 m drift is out of band
    1.0
    """

    rmse: float
    mae: float
    r2: float
    r: float
    gain: float
    std_ratio: float
    n: int
    dx: float
    wavelengths_m: tuple[float, float]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["wavelengths_m"] = list(self.wavelengths_m)
        return d


@dataclass(frozen=True)
class ClassSegment:
    """One M3 segment: distance span (m), fitted Gd(n0) (m^3) and class of truth and estimate."""

    start_m: float
    end_m: float
    gd_truth: float
    gd_estimate: float
    class_truth: str
    class_estimate: str


@dataclass(frozen=True)
class ClassAccuracy:
    """M3: share of segments whose estimated class equals the true class.

    within_one: share within one class; gd_ratio_median: median Gd_hat / Gd.

    >>> x = np.arange(0, 200, 0.05)
    >>> y = np.cumsum(np.random.default_rng(0).normal(0, 1e-3, x.size))
    >>> m3_class_accuracy(x, y, y).accuracy
    1.0
    """

    accuracy: float
    within_one: float
    gd_ratio_median: float
    n_segments: int
    segment_length_m: float
    segments: tuple[ClassSegment, ...]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["segments"] = [asdict(s) for s in self.segments]
        return d


@dataclass(frozen=True)
class IriSegmentError:
    """One M4 segment: standard IRI (m/km) of truth and estimate and their relative error."""

    start_m: float
    end_m: float
    iri_truth: float
    iri_estimate: float
    rel_error: float


@dataclass(frozen=True)
class IriError:
    """M4: median (and mean) absolute relative IRI error over the segments.

    >>> x = np.arange(0, 200.01, 0.05)
    >>> y = np.cumsum(np.random.default_rng(0).normal(0, 1e-3, x.size))
    >>> round(m4_iri_error(x, y, 1.1 * y).median_abs_rel_error, 9)  # IRI is linear in the profile
    0.1
    """

    median_abs_rel_error: float
    mean_abs_rel_error: float
    n_segments: int
    segment_length_m: float
    segments: tuple[IriSegmentError, ...]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["segments"] = [asdict(s) for s in self.segments]
        return d


def _array(name: str, values: np.ndarray) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(
            f"{name} has {bad.size} non-finite value(s) ({a[bad[0]]!r} first, at index {bad[0]}); "
            "metrics do not drop samples silently: fill or cut them first"
        )
    return a


def _inputs(
    axis_name: str, axis: np.ndarray, truth: np.ndarray, estimate: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = _array(axis_name, axis)
    y = _array("truth", truth)
    yh = _array("estimate", estimate)
    if not (a.shape == y.shape == yh.shape):
        raise ValueError(
            f"{axis_name}, truth and estimate must have equal length, got {a.size}, {y.size} and {yh.size}"
        )
    if a.size < 2:
        raise ValueError(f"need at least 2 samples, got {a.size}")
    return a, y, yh


def paper_metrics(truth: np.ndarray, estimate: np.ndarray) -> PaperMetrics:
    """RMSE, MAE and R^2 (Eq. 29-31) of all samples, no windowing.

    >>> paper_metrics(np.array([0.0, 1.0, 2.0]), np.array([1.0, 2.0, 3.0])).rmse
    1.0
    """
    y = _array("truth", truth)
    yh = _array("estimate", estimate)
    if y.shape != yh.shape or y.size == 0:
        raise ValueError(
            f"truth and estimate must be non-empty and of equal length, got {y.size} and {yh.size}"
        )
    e = yh - y
    sse = float(np.sum(e * e))
    sst = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - sse / sst if sst > 0 else (1.0 if sse == 0 else -math.inf)
    return PaperMetrics(rmse=math.sqrt(sse / y.size), mae=float(np.mean(np.abs(e))), r2=r2, n=int(y.size))


def m1_paper(t: np.ndarray, truth: np.ndarray, estimate: np.ndarray, skip_s: float = 5.0) -> PaperMetrics:
    """M1: paper metrics on the raw elevation from t = t[0] + skip_s seconds (default 5 s).

    >>> t = np.arange(0, 10, 0.01)
    >>> round(m1_paper(t, 0 * t, 0 * t + 0.002).mae, 9)
    0.002
    """
    tt, y, yh = _inputs("t", t, truth, estimate)
    keep = tt >= tt[0] + skip_s
    if not np.any(keep):
        raise ValueError(f"no sample after t = {tt[0] + skip_s!r} s (record ends at {tt[-1]!r} s)")
    return paper_metrics(y[keep], yh[keep])


def _grid_pair(
    distance: np.ndarray, truth: np.ndarray, estimate: np.ndarray, dx: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    d, y, yh = _inputs("distance", distance, truth, estimate)
    if dx is None:
        steps = np.diff(d)
        pos = steps[steps > 0]
        if pos.size == 0:
            raise ValueError("distance does not advance")
        dx = float(np.median(pos))
    grid, yg = resample_to_distance(d, y, dx, name="truth")
    _, yhg = resample_to_distance(d, yh, dx, name="estimate")
    return grid, yg, yhg, dx


def bandpass_distance(
    values: np.ndarray, dx: float, wavelengths_m: tuple[float, float] = M2_WAVELENGTHS_M, order: int = 4
) -> np.ndarray:
    """Zero-phase Butterworth band-pass of a profile on a uniform grid dx (m), by wavelength.

    If the short-wavelength edge is at or above 0.95 Nyquist, only the high-pass is applied.

    >>> x = np.arange(0, 600, 0.05)
    >>> float(np.abs(bandpass_distance(np.sin(2 * np.pi * x / 200), 0.05)[2000:-2000]).max()) < 1e-3
    True
    """
    lam_short, lam_long = float(wavelengths_m[0]), float(wavelengths_m[1])
    if not (0 < lam_short < lam_long):
        raise ValueError(f"wavelengths_m must be 0 < short < long (m), got {wavelengths_m!r}")
    fs = 1.0 / dx
    f_lo, f_hi = 1.0 / lam_long, 1.0 / lam_short
    if f_lo >= 0.95 * fs / 2:
        raise ValueError(f"long-wavelength edge {lam_long} m is above Nyquist for dx = {dx} m")
    if f_hi < 0.95 * fs / 2:
        sos = signal.butter(order, [f_lo, f_hi], btype="bandpass", fs=fs, output="sos")
    else:
        sos = signal.butter(order, f_lo, btype="highpass", fs=fs, output="sos")
    return signal.sosfiltfilt(sos, values)


def m2_inband(
    distance: np.ndarray,
    truth: np.ndarray,
    estimate: np.ndarray,
    dx: float | None = None,
    wavelengths_m: tuple[float, float] = M2_WAVELENGTHS_M,
    edge_m: float = 30.0,
    order: int = 4,
) -> InBandMetrics:
    """M2: in-band RMSE, MAE, R^2, r and gain between wavelengths 0.5 and 30 m.

    distance (m) is where each sample was taken (non-decreasing, e.g. integrated wheel
    speed); both signals are resampled onto a uniform grid of spacing dx (default: the
    median step), band-passed zero-phase, and edge_m metres at each end are dropped.

    >>> x = np.arange(0, 300, 0.05); y = 0.01 * np.sin(2 * np.pi * x / 5)
    >>> round(m2_inband(x, y, 2 * y).gain, 3)
    2.0
    """
    grid, y, yh, dx = _grid_pair(distance, truth, estimate, dx)
    yf = bandpass_distance(y, dx, wavelengths_m, order)
    yhf = bandpass_distance(yh, dx, wavelengths_m, order)
    n_edge = round(edge_m / dx)
    if grid.size <= 2 * n_edge + 2:
        raise ValueError(
            f"record of {grid[-1] - grid[0]:.1f} m is too short for M2 with edge_m = {edge_m} m at each end"
        )
    sl = slice(n_edge, grid.size - n_edge)
    yf, yhf = yf[sl], yhf[sl]
    base = paper_metrics(yf, yhf)
    yc, yhc = yf - yf.mean(), yhf - yhf.mean()
    var_t = float(np.dot(yc, yc))
    var_e = float(np.dot(yhc, yhc))
    cov = float(np.dot(yc, yhc))
    r = cov / math.sqrt(var_t * var_e) if var_t > 0 and var_e > 0 else math.nan
    return InBandMetrics(
        rmse=base.rmse,
        mae=base.mae,
        r2=base.r2,
        r=r,
        gain=cov / var_t if var_t > 0 else math.nan,
        std_ratio=math.sqrt(var_e / var_t) if var_t > 0 else math.nan,
        n=int(yf.size),
        dx=dx,
        wavelengths_m=(float(wavelengths_m[0]), float(wavelengths_m[1])),
    )


def m3_class_accuracy(
    distance: np.ndarray,
    truth: np.ndarray,
    estimate: np.ndarray,
    segment_length: float = 100.0,
    dx: float | None = None,
    band: tuple[float, float] = DEFAULT_BAND,
) -> ClassAccuracy:
    """M3: ISO 8608 class of each full segment_length segment, estimate against truth.

    >>> x = np.arange(0, 200, 0.05)
    >>> y = np.cumsum(np.random.default_rng(0).normal(0, 1e-3, x.size))
    >>> m3_class_accuracy(x, y, 4 * y).accuracy  # 16 x the PSD: two classes up
    0.0
    """
    grid, y, yh, dx = _grid_pair(distance, truth, estimate, dx)
    n_seg = round(segment_length / dx)
    segs: list[ClassSegment] = []
    for i in range(0, grid.size - n_seg + 1, n_seg):
        ft = fit_gd_n0(y[i : i + n_seg], dx, band=band)
        fe = fit_gd_n0(yh[i : i + n_seg], dx, band=band)
        segs.append(
            ClassSegment(
                start_m=float(grid[i]),
                end_m=float(grid[i] + n_seg * dx),
                gd_truth=ft.gd_n0,
                gd_estimate=fe.gd_n0,
                class_truth=ft.road_class,
                class_estimate=fe.road_class,
            )
        )
    if not segs:
        raise ValueError(
            f"record of {grid[-1] - grid[0]:.1f} m holds no full {segment_length} m segment for M3"
        )
    letters = CLASS_LETTERS
    same = [s.class_truth == s.class_estimate for s in segs]
    near = [abs(letters.index(s.class_truth) - letters.index(s.class_estimate)) <= 1 for s in segs]
    ratios = [s.gd_estimate / s.gd_truth if s.gd_truth > 0 else math.inf for s in segs]
    return ClassAccuracy(
        accuracy=float(np.mean(same)),
        within_one=float(np.mean(near)),
        gd_ratio_median=float(np.median(ratios)),
        n_segments=len(segs),
        segment_length_m=float(segment_length),
        segments=tuple(segs),
    )


def m4_iri_error(
    distance: np.ndarray,
    truth: np.ndarray,
    estimate: np.ndarray,
    segment_length: float = 100.0,
    dx: float | None = None,
) -> IriError:
    """M4: median absolute relative error of the standard IRI per segment.

    Both profiles go through iri.iri_segments on the same uniform grid (golden car started
    at the first sample and run continuously). With dx < 0.25 m the 250 mm moving average
    needs 0.25 m of profile beyond a segment's end, so a record of exactly k segments
    yields k - 1.

    >>> x = np.arange(0, 200.01, 0.05)
    >>> y = np.cumsum(np.random.default_rng(0).normal(0, 1e-3, x.size))
    >>> m4_iri_error(x, y, y).median_abs_rel_error
    0.0
    """
    grid, y, yh, dx = _grid_pair(distance, truth, estimate, dx)
    seg_t = iri_segments(grid, y, segment_length)
    seg_e = iri_segments(grid, yh, segment_length)
    if not seg_t:
        raise ValueError(
            f"record of {grid[-1] - grid[0]:.1f} m holds no full {segment_length} m segment for M4"
        )
    segs = tuple(
        IriSegmentError(
            start_m=st.start_m,
            end_m=st.end_m,
            iri_truth=st.iri_m_per_km,
            iri_estimate=se.iri_m_per_km,
            rel_error=(se.iri_m_per_km - st.iri_m_per_km) / st.iri_m_per_km
            if st.iri_m_per_km > 0
            else math.inf,
        )
        for st, se in zip(seg_t, seg_e, strict=True)
    )
    abs_err = np.abs([s.rel_error for s in segs])
    return IriError(
        median_abs_rel_error=float(np.median(abs_err)),
        mean_abs_rel_error=float(np.mean(abs_err)),
        n_segments=len(segs),
        segment_length_m=float(segment_length),
        segments=segs,
    )
