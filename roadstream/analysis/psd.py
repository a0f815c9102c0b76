"""Displacement power spectral density of a road profile in spatial frequency.

Symbols:

    y(x)     profile elevation on a uniform distance grid, spacing dx      (m)
    n        spatial frequency                                              (cycles/m)
    Gd(n)    one-sided displacement PSD, integral_0^inf Gd dn = var(y)     (m^2/(cycles/m) = m^3)

Gd is estimated with Welch's method (:func:`welch`, equal to scipy.signal.welch): Hann-windowed segments with 50 %
overlap, each detrended (linear by default: a road profile wanders like integrated noise),
one-sided density scaling, sampling rate 1/dx samples per metre. The ISO 8608 class fit
(roadstream.analysis.iso8608) builds on this PSD.

A signal sampled in time (distance(t), elevation(t)) is mapped onto a uniform distance grid
with resample_to_distance before any spatial analysis.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from scipy import signal

__all__ = ["DEFAULT_WELCH_SEGMENT_M", "Psd", "displacement_psd", "resample_to_distance", "welch"]

#: Default Welch segment length (m): 0.01 cycles/m resolution, so the lowest bin of the
#: default ISO fit band (0.05 cycles/m) is bin 5, clear of the window's leakage from DC.
DEFAULT_WELCH_SEGMENT_M = 100.0


@dataclass(frozen=True)
class Psd:
    """One-sided displacement PSD: frequencies n (cycles/m) and density g (m^3).

    nperseg and noverlap record the Welch segmentation (samples), window the taper.

    >>> p = displacement_psd(np.random.default_rng(0).normal(size=4000), 0.05)
    >>> p.n.shape == p.g.shape, p.nperseg
    (True, 2000)
    """

    n: np.ndarray
    g: np.ndarray
    dx: float
    nperseg: int
    noverlap: int
    n_segments: int
    window: str


def check_profile(elevation: np.ndarray, dx: float, min_samples: int = 2, name: str = "elevation",
                  purpose: str = "") -> np.ndarray:
    """A uniformly sampled profile as float64, or a ValueError naming the field and the bad value."""
    if not (np.isfinite(dx) and dx > 0):
        raise ValueError(f"sample interval dx must be a positive finite number of metres, got {dx!r}")
    y = np.asarray(elevation, dtype=float)
    if y.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {y.shape}")
    if y.size < min_samples:
        raise ValueError(f"{name} needs at least {min_samples} samples{purpose}, got {y.size}")
    bad = np.flatnonzero(~np.isfinite(y))
    if bad.size:
        raise ValueError(f"{name} has a non-finite value {y[bad[0]]!r} at index {bad[0]}")
    return y


def displacement_psd(
    elevation: np.ndarray,
    dx: float,
    segment_m: float | None = None,
    detrend: Literal["linear", "constant"] = "linear",
) -> Psd:
    """Welch estimate of the one-sided displacement PSD Gd(n) of a uniformly sampled profile.

    segment_m is the Welch segment length in metres (default DEFAULT_WELCH_SEGMENT_M, or the
    whole record when it is shorter). Segments overlap by 50 %, Hann window.

    >>> x = np.arange(0, 400, 0.05)
    >>> p = displacement_psd(0.01 * np.sin(2 * np.pi * 0.5 * x), 0.05)
    >>> round(float(np.trapezoid(p.g, p.n)), 6)  # variance of a 1 cm sine: 5e-5 m^2
    5e-05
    """
    y = check_profile(elevation, dx, 8, purpose=" for a PSD")
    seg = DEFAULT_WELCH_SEGMENT_M if segment_m is None else float(segment_m)
    if not (np.isfinite(seg) and seg > 0):
        raise ValueError(f"segment_m must be a positive number of metres, got {segment_m!r}")
    nperseg = min(max(round(seg / dx), 8), y.size)
    noverlap = nperseg // 2
    if detrend not in ("linear", "constant"):
        raise ValueError(f"detrend must be 'linear' or 'constant', got {detrend!r}")
    n, g = welch(y, 1.0 / dx, nperseg, noverlap, detrend)
    n_segments = 1 + (y.size - nperseg) // (nperseg - noverlap)
    return Psd(
        n=n, g=g, dx=float(dx), nperseg=nperseg, noverlap=noverlap, n_segments=n_segments, window="hann"
    )


@lru_cache(maxsize=64)
def _welch_tables(nperseg: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(periodic Hann window, centred sample index, its sum of squares) for one segment length."""
    win = signal.get_window("hann", nperseg)
    t = np.arange(nperseg, dtype=float) - 0.5 * (nperseg - 1)
    win.setflags(write=False)
    t.setflags(write=False)
    return win, t, float(t @ t)


def welch(y: np.ndarray, fs: float, nperseg: int, noverlap: int,
          detrend: Literal["linear", "constant"] = "linear") -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch density, Hann window: ``scipy.signal.welch(y, fs, 'hann', nperseg, noverlap,
    detrend=detrend, scaling='density')`` to rounding (tests/analysis/test_psd.py), in one vectorised pass.

    scipy detrends segment by segment through a general routine (~0.2 ms each); here every
    segment's mean and linear trend are removed at once by projection onto the centred index
    (the least-squares line), which is what made the road-class fit of the NARX stage cost
    ~3 ms per update (measured: 17.8 us per sample before, tools/bench.py --case replay).

    >>> f, g = welch(np.sin(np.arange(4096) * 0.3), 1.0, 256, 128)
    >>> f.shape, int(np.argmax(g)) == round(0.3 / (2 * np.pi) * 256)
    ((129,), True)
    """
    y = np.asarray(y, dtype=float)
    step = nperseg - noverlap
    win, t, tt = _welch_tables(nperseg)
    segs = np.lib.stride_tricks.sliding_window_view(y, nperseg)[::step]
    segs = segs - segs.mean(axis=1, keepdims=True)
    if detrend == "linear":
        segs = segs - np.outer(segs @ t / tt, t)
    spec = np.fft.rfft(segs * win, axis=1)
    g = (spec.real**2 + spec.imag**2).mean(axis=0) / (fs * float(win @ win))
    if nperseg % 2:
        g[1:] *= 2.0
    else:
        g[1:-1] *= 2.0
    return np.fft.rfftfreq(nperseg, 1.0 / fs), g


def resample_to_distance(
    distance: np.ndarray, values: np.ndarray, dx: float, name: str = "values"
) -> tuple[np.ndarray, np.ndarray]:
    """Map a time series (distance(t), values(t)) onto the uniform grid distance[0] + k dx.

    Distance must be non-decreasing (the car may stop); samples taken while standing
    still (equal distance) are averaged into one. Linear interpolation between samples.

    >>> grid, y = resample_to_distance(np.array([0.0, 1.0, 1.0, 3.0]), np.array([0.0, 1.0, 3.0, 4.0]), 0.5)
    >>> grid.tolist(), y.tolist()
    ([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0], [0.0, 1.0, 2.0, 2.5, 3.0, 3.5, 4.0])
    """
    if not (np.isfinite(dx) and dx > 0):
        raise ValueError(f"grid spacing dx must be a positive finite number of metres, got {dx!r}")
    d = np.asarray(distance, dtype=float)
    v = np.asarray(values, dtype=float)
    if d.ndim != 1 or d.shape != v.shape:
        raise ValueError(f"distance and {name} must be 1-D of equal length, got {d.shape} and {v.shape}")
    if d.size < 2:
        raise ValueError(f"need at least 2 samples to resample, got {d.size}")
    for label, arr in (("distance", d), (name, v)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(f"{label} has a non-finite value {arr[bad[0]]!r} at index {bad[0]}")
    steps = np.diff(d)
    back = np.flatnonzero(steps < 0)
    if back.size:
        i = int(back[0])
        raise ValueError(f"distance decreases at index {i + 1}: {d[i]!r} -> {d[i + 1]!r} m")
    # Collapse standing-still runs to their mean value so the abscissa is strictly increasing.
    starts = np.concatenate([[0], np.flatnonzero(steps > 0) + 1])
    counts = np.diff(np.concatenate([starts, [d.size]]))
    d_u = d[starts]
    v_u = np.add.reduceat(v, starts) / counts
    if d_u.size < 2:
        raise ValueError(f"distance does not advance (all samples at {d[0]!r} m)")
    # The tolerance keeps the last sample when dx is the float-rounded step of the input.
    n_pts = int(np.floor((d_u[-1] - d_u[0]) / dx + 1e-6)) + 1
    grid = d_u[0] + dx * np.arange(n_pts)
    return grid, np.interp(grid, d_u, v_u)
