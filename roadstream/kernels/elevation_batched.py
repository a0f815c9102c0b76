"""`elevation.integrated_elevation` for many lanes (vehicles on the fast axis), each with its own row count.

zr_out = zr + HP(D), D_k = sum (t_j - t_{j-1}) (zu'_j + zu'_{j-1}) / 2 - (zu_j - zu_{j-1}), D and the
high-pass restarting at a filter re-initialisation; the same arithmetic, sample by sample, as the
single-vehicle kernel (sequential sums, scipy's section recursion). Lane l uses its first
``counts[l]`` rows; padding rows leave its state alone and come out NaN. The state arrays
(``last_t`` (L,) int64, ``last`` (L, 3) = zu', zu, D, ``started`` (L,) bool, ``zi`` (L, sections, 2))
are updated in place, so chunked calls equal one pass.

>>> from roadstream.kernels.elevation import _sos, elevation_init, integrated_elevation
>>> t = np.arange(6, dtype=np.int64) * 10_000_000
>>> x = np.random.default_rng(0).normal(size=(6, 1, 5)) * 1e-3
>>> st = (np.zeros(1, np.int64), np.zeros((1, 3)), np.zeros(1, bool), np.zeros((1, 1, 2)))
>>> z = integrated_elevation_lanes(_sos(0.05, 100.0), *st, t[:, None], x, np.zeros((6, 1), bool), np.array([6]))
>>> ref = integrated_elevation(elevation_init(), t, x[:, 0], np.zeros(6, bool))[1]
>>> bool(np.allclose(z[:, 0], ref, rtol=0, atol=1e-18))
True
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["integrated_elevation_lanes"]


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _run(sos, last_t, last, started, zi, t, x, reinit, counts, out):  # pragma: no cover - compiled
    N, L = t.shape
    ns = sos.shape[0]
    for k in range(N):
        for ll in range(L):
            if k >= counts[ll]:
                out[k, ll] = np.nan
                continue
            vu = x[k, ll, 3]
            zu = x[k, ll, 2]
            if not started[ll]:
                last_t[ll] = t[k, ll]
                last[ll, 0] = vu
                last[ll, 1] = zu
                last[ll, 2] = 0.0
                started[ll] = True
            d = t[k, ll] - last_t[ll]
            d = max(d, 0)
            step = 0.5 * (d * 1e-9) * (vu + last[ll, 0]) - (zu - last[ll, 1])
            if reinit[k, ll]:
                step = 0.0
                last[ll, 2] = 0.0
                for s in range(ns):
                    zi[ll, s, 0] = 0.0
                    zi[ll, s, 1] = 0.0
            cs = last[ll, 2] + step
            xn = cs
            for s in range(ns):
                cur = sos[s, 0] * xn + zi[ll, s, 0]
                zi[ll, s, 0] = sos[s, 1] * xn - sos[s, 4] * cur + zi[ll, s, 1]
                zi[ll, s, 1] = sos[s, 2] * xn - sos[s, 5] * cur
                xn = cur
            out[k, ll] = x[k, ll, 4] + xn
            last_t[ll] = t[k, ll]
            last[ll, 0] = vu
            last[ll, 1] = zu
            last[ll, 2] = cs


def integrated_elevation_lanes(sos: np.ndarray, last_t: np.ndarray, last: np.ndarray, started: np.ndarray,
                               zi: np.ndarray, t_ns: np.ndarray, x: np.ndarray, reinit: np.ndarray,
                               counts: np.ndarray) -> np.ndarray:
    """zr_out (N, L) for filter states x (N, L, >= 5), times t_ns (N, L), re-initialisations reinit (N, L)."""
    t = np.ascontiguousarray(t_ns, dtype=np.int64)
    xx = np.ascontiguousarray(x, dtype=np.float64)
    r = np.ascontiguousarray(reinit, dtype=np.bool_)
    c = np.ascontiguousarray(counts, dtype=np.int64)
    N, L = t.shape
    if xx.shape[:2] != (N, L) or xx.shape[2] < 5 or r.shape != (N, L) or c.shape != (L,):
        raise ValueError(f"integrated elevation lanes: x {xx.shape}, reinit {r.shape}, counts {c.shape} do not fit "
                         f"t_ns {t.shape}")
    out = np.empty((N, L))
    _run(np.ascontiguousarray(sos, dtype=np.float64), last_t, last, started, zi, t, xx, r, c, out)
    return out
