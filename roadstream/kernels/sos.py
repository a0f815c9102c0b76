"""``scipy.signal.sosfilt`` for the stages' small live batches, compiled: the same arithmetic, without
scipy's ~30 us of per-call overhead (a live graph calls it several times per 10 ms tick).

The transposed direct form II of scipy's kernel, section by section and sample by sample, in
the same order (no fast-math, so no fused multiply-adds): bit-identical to scipy
(tests/kernels/test_sos.py).

>>> from scipy.signal import butter, sosfilt
>>> sos = butter(2, 0.05, btype="highpass", fs=100.0, output="sos")
>>> x = np.random.default_rng(0).normal(size=(40, 2))
>>> y, zf = sosfilt_fast(sos, x, np.zeros((1, 2, 2)))
>>> ref, zr = sosfilt(sos, x, axis=0, zi=np.zeros((1, 2, 2)))
>>> bool(np.array_equal(y, ref) and np.array_equal(zf, zr))
True
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["sosfilt_fast"]


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _sos(sos, x, zi, y):  # pragma: no cover - compiled
    n_sec = sos.shape[0]
    for c in range(x.shape[1]):
        for n in range(x.shape[0]):
            x_cur = x[n, c]
            for s in range(n_sec):
                x_new = sos[s, 0] * x_cur + zi[s, 0, c]
                zi[s, 0, c] = sos[s, 1] * x_cur - sos[s, 4] * x_new + zi[s, 1, c]
                zi[s, 1, c] = sos[s, 2] * x_cur - sos[s, 5] * x_new
                x_cur = x_new
            y[n, c] = x_cur


def sosfilt_fast(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sosfilt(sos, x, axis=0, zi=zi)`` for x (N,) with zi (sections, 2) or x (N, C) with zi (sections, 2, C)."""
    xa = np.asarray(x, dtype=np.float64)
    one_d = xa.ndim == 1
    x2 = np.ascontiguousarray(xa.reshape(-1, 1) if one_d else xa)
    z = np.array(zi, dtype=np.float64)  # a copy: the caller's state is not modified
    z3 = z.reshape(z.shape[0], 2, 1) if one_d else z  # scipy's layout: the 2 sits where the time axis was
    if x2.ndim != 2 or z3.shape != (sos.shape[0], 2, x2.shape[1]):
        raise ValueError(f"sosfilt_fast: x {xa.shape} and zi {np.shape(zi)} do not match sos {sos.shape}")
    y = np.empty_like(x2)
    _sos(np.ascontiguousarray(sos, dtype=np.float64), x2, z3, y)
    return (y[:, 0] if one_d else y), z
