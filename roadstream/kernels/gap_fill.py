"""Short gaps in a sampled channel, filled by local Lagrange interpolation (issue 13, item 4).

Two kinds of gap, both filled from the ``side`` nearest samples on each side (up to 2 x side
points, the finite ones; at least one on each side):

* **null values** (NaN: a null in a JSON message, an SNA on CAN): a run of at most ``max_fill``
  NaN samples between finite ones is replaced, at the samples' own times, by the interpolating
  polynomial through the stencil (:func:`fill_nan_runs`);
* **missing rows** (a late sample dropped, a lost message): a grid point inside an interval of the
  sample times longer than 1.5 sample periods is evaluated on the polynomial through the samples
  around that interval (:func:`interp_across`).

Why not linear: the unsprung acceleration carries the wheel hop (10-15 Hz) at 100 Hz sampling. A
missing sample bridged linearly keeps cos(2 pi f T) of it (0.81 at 10 Hz, 0.59 at 15 Hz); the
6-point Lagrange stencil (``side`` 3) keeps 0.997 and 0.97 (4 points: 0.976 and 0.89). The
stencil is fixed by the samples' positions, not by their values, so the result for a run depends
only on the samples within ``side`` of it: a stream processed in chunks gives the same fills as one
pass, as long as each chunk's caller waits for ``side`` samples after a run (``unresolved``).

>>> t = np.arange(10) * 10_000_000
>>> v = np.sin(2 * np.pi * 10.0 * t / 1e9); v[4] = np.nan
>>> out, filled, first = fill_nan_runs(t, v, 5, 3, final=False)
>>> bool(filled[4]), abs(out[4] - np.sin(2 * np.pi * 0.4)) < 0.01, first
(True, True, None)
"""

from __future__ import annotations

import numpy as np

__all__ = ["lagrange", "fill_nan_runs", "interp_across"]


def lagrange(t_nodes: np.ndarray, y_nodes: np.ndarray, t_eval: np.ndarray) -> np.ndarray:
    """The interpolating polynomial through (t_nodes, y_nodes) at t_eval (int64 ns or float; a few nodes)."""
    t0 = float(t_nodes[0])
    x = (np.asarray(t_nodes, float) - t0) * 1e-9
    xe = (np.asarray(t_eval, float) - t0) * 1e-9
    out = np.zeros(xe.shape)
    for i in range(x.size):
        w = np.ones(xe.shape)
        for j in range(x.size):
            if j != i:
                w *= (xe - x[j]) / (x[i] - x[j])
        out += w * y_nodes[i]
    return out


def _stencil(
    t: np.ndarray, v: np.ndarray, lo: int, hi: int, side: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """The finite samples among the ``side`` before index lo and the ``side`` from index hi (None: a side
    has none)."""
    left = np.arange(max(0, lo - side), lo)
    right = np.arange(hi, min(t.size, hi + side))
    left, right = left[np.isfinite(v[left])], right[np.isfinite(v[right])]
    if left.size == 0 or right.size == 0:
        return None
    idx = np.concatenate([left, right])
    return t[idx], v[idx]


def fill_nan_runs(
    t: np.ndarray, v: np.ndarray, max_fill: int, side: int, final: bool
) -> tuple[np.ndarray, np.ndarray, int | None]:
    """(values with the short NaN runs filled, which samples were filled, the first unresolved index).

    A run is filled when it has at most ``max_fill`` samples, does not start at index 0 (its length
    and left side are unknown: the start of the stream or of what the caller kept) and has a finite
    sample on each side within ``side``. A run with fewer than ``side`` samples after it is
    *unresolved* unless ``final``: the next samples may change its stencil (or its length), so the
    caller must not use the values from its first sample on; its index is returned (else None).
    """
    v = np.asarray(v, float)
    bad = ~np.isfinite(v)
    filled = np.zeros(v.size, bool)
    if not bad.any() or max_fill <= 0:
        return v, filled, None
    out = v.copy()
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    unresolved: int | None = None
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        if s == 0 or e - s > max_fill:
            continue
        if not final and t.size - e < side:
            if unresolved is None:
                unresolved = s
            continue
        st = _stencil(t, v, s, e, side)
        if st is None:
            continue
        out[s:e] = lagrange(st[0], st[1], t[s:e])
        filled[s:e] = True
    return out, filled, unresolved


def interp_across(
    t: np.ndarray, v: np.ndarray, j: int, t_eval: np.ndarray, side: int, fallback: np.ndarray | None = None
) -> np.ndarray:
    """The channel at t_eval inside the interval (t[j], t[j+1]) of a missing row: the polynomial through
    the finite samples of ``v`` within ``side`` of it; when a side has none, linear between t[j] and
    t[j+1] on ``fallback`` (e.g. the values with their null runs filled; default ``v``)."""
    st = _stencil(t, v, j + 1, j + 1, side)
    if st is None:
        f = v if fallback is None else fallback
        return np.interp(t_eval, t[j : j + 2], f[j : j + 2])
    return lagrange(st[0], st[1], t_eval)
