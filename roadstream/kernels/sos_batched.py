"""Second-order-section filters over many lanes (vehicles on the fast axis), each with its own row count.

``sos_run_lanes`` is ``scipy.signal.sosfilt(sos, x, axis=0, zi=zi)`` lane by lane (the
transposed direct form II of scipy's kernel, the same arithmetic), except that lane l
only uses its first ``counts[l]`` rows: padding rows leave the lane's state alone and
come out NaN. ``hold_highpass_lanes`` is the arbiter stage's high-pass of the PASCKF
estimate: a lane starts in the steady state of its first finite value, holds the last
finite value through non-finite ones (whose output is NaN) and is NaN before it started.
Both update the state arrays in place and are chunk-invariant.

>>> from scipy.signal import butter, sosfilt
>>> sos = butter(2, 0.02, btype="highpass", fs=100.0, output="sos")
>>> x = np.random.default_rng(0).normal(size=(50, 3))
>>> zi = np.zeros((3, 1, 2))
>>> y = sos_run_lanes(sos, zi, x, np.array([50, 50, 20]))
>>> ref = sosfilt(sos, x[:20, 2], zi=np.zeros((1, 2)))[0]
>>> bool(np.allclose(y[:20, 2], ref, rtol=0, atol=1e-15)), bool(np.isnan(y[20, 2]))
(True, True)
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["hold_highpass_lanes", "sos_run_lanes"]

_jit = nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")


@_jit
def _sos_lanes(sos, zi, x, counts, y):  # pragma: no cover - compiled
    N, A = x.shape
    ns = sos.shape[0]
    for k in range(N):
        for ll in range(A):
            if k < counts[ll]:
                xn = x[k, ll]
                for s in range(ns):
                    cur = sos[s, 0] * xn + zi[ll, s, 0]
                    zi[ll, s, 0] = sos[s, 1] * xn - sos[s, 4] * cur + zi[ll, s, 1]
                    zi[ll, s, 1] = sos[s, 2] * xn - sos[s, 5] * cur
                    xn = cur
                y[k, ll] = xn
            else:
                y[k, ll] = np.nan


@_jit
def _hold_hp(sos, zi_unit, zi, started, last, x, counts, y):  # pragma: no cover - compiled
    N, A = x.shape
    ns = sos.shape[0]
    for k in range(N):
        for ll in range(A):
            y[k, ll] = np.nan
            if k >= counts[ll]:
                continue
            v = x[k, ll]
            ok = math.isfinite(v)
            if not started[ll]:
                if not ok:
                    continue
                for s in range(ns):
                    zi[ll, s, 0] = zi_unit[s, 0] * v
                    zi[ll, s, 1] = zi_unit[s, 1] * v
                started[ll] = True
            if ok:
                last[ll] = v
            xn = last[ll]
            for s in range(ns):
                cur = sos[s, 0] * xn + zi[ll, s, 0]
                zi[ll, s, 0] = sos[s, 1] * xn - sos[s, 4] * cur + zi[ll, s, 1]
                zi[ll, s, 1] = sos[s, 2] * xn - sos[s, 5] * cur
                xn = cur
            if ok:
                y[k, ll] = xn


def _check(sos: np.ndarray, zi: np.ndarray, x: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xx = np.ascontiguousarray(x, dtype=np.float64)
    if xx.ndim != 2:
        raise ValueError(f"sos lanes: x must be (N, lanes), got {xx.shape}")
    c = np.ascontiguousarray(counts, dtype=np.int64)
    if c.shape != (xx.shape[1],):
        raise ValueError(f"sos lanes: counts must be ({xx.shape[1]},), got {c.shape}")
    if zi.shape != (xx.shape[1], sos.shape[0], 2) or zi.dtype != np.float64 or not zi.flags.c_contiguous:
        raise ValueError(f"sos lanes: zi must be C-contiguous float64 ({xx.shape[1]}, {sos.shape[0]}, 2), "
                         f"got {zi.shape} {zi.dtype}")
    return xx, c


def sos_run_lanes(sos: np.ndarray, zi: np.ndarray, x: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Filter x (N, lanes) along axis 0; zi (lanes, sections, 2) is updated in place."""
    xx, c = _check(sos, zi, x, counts)
    y = np.empty_like(xx)
    _sos_lanes(np.ascontiguousarray(sos, dtype=np.float64), zi, xx, c, y)
    return y


def hold_highpass_lanes(sos: np.ndarray, zi_unit: np.ndarray, zi: np.ndarray, started: np.ndarray,
                        last: np.ndarray, x: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The arbiter's hold-and-high-pass of x (N, lanes); zi, started (bool), last (lanes,) updated in place."""
    xx, c = _check(sos, zi, x, counts)
    if started.dtype != np.bool_ or last.dtype != np.float64 or started.shape != c.shape or last.shape != c.shape:
        raise ValueError("sos lanes: started (bool) and last (float64) must have one entry per lane")
    y = np.empty_like(xx)
    _hold_hp(np.ascontiguousarray(sos, dtype=np.float64), np.ascontiguousarray(zi_unit, dtype=np.float64), zi,
             started, last, xx, c, y)
    return y
