"""Square-root cubature Rauch-Tung-Striebel smoother (offline reprocessing).

Arasaratnam and Haykin (2011), "Cubature Kalman smoothers", square-root form. The paper
(Qian et al. 2024) has no smoother; non-causal estimation is what offline users need, and it
removes most of the causal filter's in-band amplitude loss.

Input: the forward pass's stored posteriors (x_k, S_k) and the links between them
(sckf_numba.sckf_run_traced -> SckfTrace). The prediction from k to k+1 is recomputed (the
same f, Q, speed and Gq as the forward pass), so nothing else needs storing.

Backward step, from the smoothed (xs_{k+1}, Ss_{k+1}):

    X_i = S_k xi_i + x_k,  X*_i = f(X_i),  x- = (1/2n) sum X*_i
    Xc = (X - x_k)/sqrt(2n),  X*c = (X* - x-)/sqrt(2n)
    S- = Tria([X*c, SQ])                                   (= the forward S- of k+1)
    P_{k,k+1} = Xc X*c^T
    G = P_{k,k+1} S-^-T S-^-1                             (smoother gain)
    xs_k = x_k + G (xs_{k+1} - x-)
    Ss_k = Tria([Xc - G X*c, G SQ, G Ss_{k+1}])

Links: m > 1 predict steps (a propagated gap) are smoothed through the m - 1 intermediate
predictions, regenerated from x_k, S_k; m = 0 (repeated time stamp) means the same state, so
xs_k = xs_{k+1}; a broken link (re-initialisation) ends a segment: there the smoothed estimate
equals the filtered one.

>>> import numpy as np
>>> from roadstream.kernels.sckf import SckfParams, sckf_init
>>> from roadstream.kernels.sckf_numba import sckf_run_traced
>>> p = SckfParams()
>>> t = np.arange(5, dtype=np.int64) * 10_000_000
>>> _, out, tr = sckf_run_traced(sckf_init(p), t, np.zeros((5, 2)), 10.0, p)
>>> sm = srcks_smooth(tr, p)
>>> sm.x.shape
(5, 7)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from roadstream.kernels.sckf import SckfParams, _sq_total, _xi, f_numpy, tria_numpy
from roadstream.kernels.sckf_numba import SckfTrace

__all__ = ["SmootherOutputs", "srcks_smooth"]


@dataclass(frozen=True)
class SmootherOutputs:
    """x (N, nx): smoothed mean; S (N, nx, nx): its lower factor; sigma_zr (N,)."""

    x: np.ndarray
    S: np.ndarray
    sigma_zr: np.ndarray


def _predict(x: np.ndarray, S: np.ndarray, v: float, gq: float, p: SckfParams):
    n = x.shape[0]
    X = x[:, None] + S @ _xi(n)
    Xs = f_numpy(p.vehicle, X, v, p)
    xm = Xs.mean(axis=1)
    c = 1.0 / math.sqrt(2 * n)
    Xc = (X - x[:, None]) * c
    Xsc = (Xs - xm[:, None]) * c
    SQ = _sq_total(p, v, gq)
    Sm = tria_numpy(np.hstack([Xsc, SQ]))
    return xm, Sm, Xc, Xsc, SQ


def _back(x: np.ndarray, S: np.ndarray, xs1: np.ndarray, Ss1: np.ndarray, v: float, gq: float, p: SckfParams):
    xm, Sm, Xc, Xsc, SQ = _predict(x, S, v, gq, p)
    Pxx1 = Xc @ Xsc.T  # P_{k,k+1}
    # G^T = S-^-T (S-^-1 P_{k,k+1}^T); np.linalg.solve on the triangular factors (scipy's
    # solve_triangular costs ms per call on these 7 x 7 systems)
    G = np.linalg.solve(Sm.T, np.linalg.solve(Sm, Pxx1.T)).T
    xs = x + G @ (xs1 - xm)
    Ss = tria_numpy(np.hstack([Xc - G @ Xsc, G @ SQ, G @ Ss1]))
    return xs, Ss


def srcks_smooth(trace: SckfTrace, params: SckfParams) -> SmootherOutputs:
    """Smooth a whole forward trace (one pass of sckf_run_traced, or concatenated chunks)."""
    n = trace.x.shape[0]
    xs = trace.x.copy()
    Ss = trace.S.copy()
    for k in range(n - 2, -1, -1):
        m = int(trace.link[k + 1])
        if m < 0:
            continue  # segment boundary: smoothed = filtered at k
        if m == 0:
            xs[k], Ss[k] = xs[k + 1], Ss[k + 1]
            continue
        v, gq = float(trace.v[k + 1]), float(trace.gq[k + 1])
        chain = [(trace.x[k], trace.S[k])]
        for _ in range(m - 1):
            xm, Sm, *_ = _predict(chain[-1][0], chain[-1][1], v, gq, params)
            chain.append((xm, Sm))
        x1, S1 = xs[k + 1], Ss[k + 1]
        for xf, Sf in reversed(chain):
            x1, S1 = _back(xf, Sf, x1, S1, v, gq, params)
        if np.all(np.isfinite(x1)) and np.all(np.isfinite(S1)):
            xs[k], Ss[k] = x1, S1
    sig = np.sqrt(np.einsum("kj,kj->k", Ss[:, 4, :], Ss[:, 4, :]))
    return SmootherOutputs(x=xs, S=Ss, sigma_zr=sig)
