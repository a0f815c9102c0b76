"""Batched NARX: many vehicles' closed-loop NARX side by side, the vehicle axis in SIMD lanes.

The arithmetic of `narx.narx_run` (same normalisation, clipping, summation order, logsig),
lane by lane, for V vehicles sharing one model. Layout: accelerations (N, V) with the
vehicle axis last (the fast axis), so every inner loop runs over lanes with unit stride.
Each lane has its own sample count ``counts[v]`` (rows at and beyond it are padding: read,
never used, and the lane's state does not move), and its own ``gap`` column: a row with
gap > 0 resets the lane's delay lines before that sample (as the NARX stage does).

State: ``NarxBatchState`` (acc (V, 2, 2), y (V, n_feedback), n (V,)), the per-vehicle
``NarxState`` stacked; the kernel is a pure function ``(state, inputs) -> (state, y)``, so
chunked processing equals one pass, to the bit, and lane v equals ``narx_run`` on vehicle v.

>>> from roadstream.kernels.narx import load_model, narx_init_state, narx_run
>>> m = load_model()
>>> a = np.random.default_rng(0).normal(0, 1, (20, 3)); u = 5 * a[::-1].copy()
>>> st, y = narx_run_batched(m, narx_batch_init(m, 3), a, u, np.array([20, 7, 0]))
>>> ref = narx_run(m, narx_init_state(m), a[:7, 1], u[:7, 1])[1]
>>> bool(np.array_equal(y[:7, 1], ref)), st.n.tolist()
(True, [20, 7, 0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from roadstream.kernels.narx import N_ACC_DELAYS, NarxError, NarxModel, NarxState

__all__ = ["NarxBatchState", "narx_batch_init", "narx_run_batched"]


@dataclass(frozen=True)
class NarxBatchState:
    """Delay lines of V vehicles: acc (V, 2, 2), y (V, n_feedback), n (V,) samples seen."""

    acc: np.ndarray
    y: np.ndarray
    n: np.ndarray

    @property
    def n_vehicles(self) -> int:
        return int(self.acc.shape[0])

    def vehicle(self, i: int) -> NarxState:
        return NarxState(self.acc[i].copy(), self.y[i].copy(), int(self.n[i]))

    def take(self, idx: np.ndarray) -> NarxBatchState:
        return NarxBatchState(self.acc[idx], self.y[idx], self.n[idx])


def narx_batch_init(model: NarxModel, n_vehicles: int) -> NarxBatchState:
    """Zero delay lines for V vehicles (narx_init_state of each)."""
    return NarxBatchState(np.zeros((n_vehicles, 2, N_ACC_DELAYS - 1)), np.zeros((n_vehicles, model.n_feedback)),
                          np.zeros(n_vehicles, np.int64))


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", inline="always")
def _clean(a: float) -> float:  # pragma: no cover - compiled
    """An input sample as the network takes it: NaN and +-inf (and beyond 1e300) as 0, clipped to +-100 m/s^2."""
    if not (a == a) or a > 1e300 or a < -1e300:
        a = 0.0
    return min(max(a, -100.0), 100.0)


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", inline="always")
def _hidden_b(W1, b1, W2, X, zl, acc, V: int) -> None:  # pragma: no cover - compiled
    """acc += W2 . logsig(W1 X + b1), lane by lane (X: (n_in, V))."""
    n_h, n_in = W1.shape
    for i in range(n_h):
        for ll in range(V):
            zl[ll] = b1[i]
        for j in range(n_in):
            w = W1[i, j]
            for ll in range(V):
                zl[ll] += w * X[j, ll]
        w2 = W2[i]
        for ll in range(V):
            acc[ll] += w2 / (1.0 + math.exp(-zl[ll]))  # logsig


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _run_b(W1, b1, W2, b2, acc_mean, acc_std, out_mean, out_std, acc_h, y_h, a_s, a_u, gap, counts,
           out):  # pragma: no cover - compiled
    n_h, n_in = W1.shape
    n_fb = y_h.shape[1]
    N, V = a_s.shape
    inv_s = 1.0 / acc_std[0]
    inv_u = 1.0 / acc_std[1]
    inv_y = 1.0 / out_std
    s0 = np.empty(V)
    s1 = np.empty(V)
    s2 = np.zeros(V)
    u0 = np.empty(V)
    u1 = np.empty(V)
    u2 = np.zeros(V)
    y1 = np.zeros(V)
    y2 = np.zeros(V)
    X = np.empty((n_in, V))
    zl = np.empty(V)
    acc = np.empty(V)
    for ll in range(V):
        s0[ll] = acc_h[ll, 0, 0]
        s1[ll] = acc_h[ll, 0, 1]
        u0[ll] = acc_h[ll, 1, 0]
        u1[ll] = acc_h[ll, 1, 1]
        if n_fb > 0:
            y1[ll] = y_h[ll, 0]
        if n_fb > 1:
            y2[ll] = y_h[ll, 1]
    for k in range(N):
        for ll in range(V):
            if k < counts[ll]:
                if gap[k, ll] > 0.0:  # a gap: the delay lines hold stale samples
                    s0[ll] = 0.0
                    s1[ll] = 0.0
                    u0[ll] = 0.0
                    u1[ll] = 0.0
                    y1[ll] = 0.0
                    y2[ll] = 0.0
                a = _clean(a_s[k, ll])
                b = _clean(a_u[k, ll])
                s2[ll] = s1[ll]
                s1[ll] = s0[ll]
                s0[ll] = a
                u2[ll] = u1[ll]
                u1[ll] = u0[ll]
                u0[ll] = b
            X[0, ll] = (s0[ll] - acc_mean[0]) * inv_s
            X[1, ll] = (s1[ll] - acc_mean[0]) * inv_s
            X[2, ll] = (s2[ll] - acc_mean[0]) * inv_s
            X[3, ll] = (u0[ll] - acc_mean[1]) * inv_u
            X[4, ll] = (u1[ll] - acc_mean[1]) * inv_u
            X[5, ll] = (u2[ll] - acc_mean[1]) * inv_u
            if n_fb > 0:
                X[6, ll] = (y1[ll] - out_mean) * inv_y
            if n_fb > 1:
                X[7, ll] = (y2[ll] - out_mean) * inv_y
            acc[ll] = b2
        _hidden_b(W1, b1, W2, X, zl, acc, V)
        for ll in range(V):
            if k < counts[ll]:
                y = acc[ll] * out_std + out_mean
                out[k, ll] = y
                y2[ll] = y1[ll]
                y1[ll] = y
            else:
                out[k, ll] = np.nan
    for ll in range(V):
        acc_h[ll, 0, 0] = s0[ll]
        acc_h[ll, 0, 1] = s1[ll]
        acc_h[ll, 1, 0] = u0[ll]
        acc_h[ll, 1, 1] = u1[ll]
        if n_fb > 0:
            y_h[ll, 0] = y1[ll]
        if n_fb > 1:
            y_h[ll, 1] = y2[ll]


def narx_run_batched(model: NarxModel, state: NarxBatchState, acc_sprung: np.ndarray, acc_unsprung: np.ndarray,
                     counts: np.ndarray | None = None,
                     gap: np.ndarray | None = None) -> tuple[NarxBatchState, np.ndarray]:
    """Closed-loop NARX of V vehicles over N rows: accelerations (N, V); ``counts`` (V,) rows
    used per lane (default N); ``gap`` (N, V) resets a lane before a row with gap > 0.
    Returns (new state, y (N, V)); y is NaN at the padding rows (k >= counts[v])."""
    a = np.ascontiguousarray(acc_sprung, dtype=np.float64)
    u = np.ascontiguousarray(acc_unsprung, dtype=np.float64)
    if a.ndim != 2 or a.shape != u.shape:
        raise NarxError(f"NARX batched: acc_sprung and acc_unsprung must be (N, V) of equal shape, "
                        f"got {a.shape} and {u.shape}")
    N, V = a.shape
    if state.acc.shape != (V, 2, N_ACC_DELAYS - 1) or state.y.shape != (V, model.n_feedback):
        raise NarxError(f"NARX batched: state acc {state.acc.shape}, y {state.y.shape} do not fit {V} vehicles "
                        f"and the model (expected ({V}, 2, {N_ACC_DELAYS - 1}), ({V}, {model.n_feedback}))")
    c = np.full(V, N, np.int64) if counts is None else np.ascontiguousarray(counts, dtype=np.int64)
    if c.shape != (V,) or (V and (c.min() < 0 or c.max() > N)):
        raise NarxError(f"NARX batched: counts must be ({V},) in 0..{N}, got {c!r}")
    g = np.zeros((N, V)) if gap is None else np.ascontiguousarray(gap, dtype=np.float64)
    if g.shape != (N, V):
        raise NarxError(f"NARX batched: gap must be ({N}, {V}), got {g.shape}")
    acc = np.array(state.acc, dtype=np.float64, order="C")
    yh = np.array(state.y, dtype=np.float64, order="C")
    out = np.empty((N, V))
    if N and V:
        _run_b(model.W1, model.b1, model.W2, model.b2, model.acc_mean, model.acc_std, model.out_mean, model.out_std,
               acc, yh, a, u, g, c, out)
    return NarxBatchState(acc, yh, np.asarray(state.n, np.int64) + c), out
