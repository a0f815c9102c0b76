"""Second-order-section filters over many lanes (vehicles on the fast axis), each with its own row count.

``sos_run_lanes`` is ``scipy.signal.sosfilt(sos, x, axis=0, zi=zi)`` lane by lane (the
transposed direct form II of scipy's kernel, the same arithmetic), except that lane l
only uses its first ``counts[l]`` rows: padding rows leave the lane's state alone and
come out NaN. It updates the state array in place and is chunk-invariant.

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

import numba as nb
import numpy as np

__all__ = ["sos_run_lanes"]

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
