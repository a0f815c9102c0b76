"""Row-delay alignment, lane-first: an estimator that answers for an earlier sample emits aligned rows.

An estimator whose output at input row k estimates row k - D (the NARX with its one-sample
delay, the PASCKF pairing sample k + 1 with the state at k, a fixed-lag filter) holds back the
last D input rows of every lane, so each row it emits carries, side by side, the inputs and the
estimates of the same instant:

    lane a, h held rows, c new rows:   emitted rows  n_out = max(h + c - D, 0)
    the emitted rows are the lane's stream rows  (h + c - D - n_out) ... (h + c - D - 1)  of
    [held, new] (the held ones first), estimate k of the new rows belongs to [held, new] row k
    (k >= D - h: the first D estimates of a stream refer to before its start and are dropped);
    held afterwards: the last min(D, h + c) rows of [held, new], right-aligned.

Shapes (lanes on the second axis of row tables, first of state): a column ``x`` is (N, A, ...),
``counts`` (A,) the rows each lane uses (the rest padding); a held store is (A, D, ...) with
lane a's ``n_held[a]`` rows right-aligned at its end. One vehicle is A = 1. Pure functions: the
state passed in is never modified, new state is returned. The stages (roadstream/stages/_delay.py)
and fleet-ingest (roadstream/fleet/ingest/estimator.py) both use them.

>>> held, nh = held_init(1, 1, (), float), np.zeros(1, np.int64)
>>> y, n_out, held, nh2 = delay_column(held, nh, np.array([[1.0], [2.0], [3.0]]), np.array([3]), 1)
>>> y[:, 0].tolist(), n_out.tolist(), held[0].tolist(), nh2.tolist()
([1.0, 2.0], [2], [3.0], [1])
>>> delay_estimate(np.array([[10.0], [20.0], [30.0]]), nh, np.array([3]), 1)[:, 0].tolist()
[20.0, 30.0]
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["held_init", "aligned_counts", "delay_column", "delay_estimate", "flush_column"]


def held_init(lanes: int, delay: int, rest: tuple[int, ...], dtype: Any) -> np.ndarray:
    """An empty held store (lanes, delay, *rest)."""
    return np.zeros((lanes, delay, *rest), dtype)


def aligned_counts(n_held: np.ndarray, counts: np.ndarray, delay: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows each lane emits, held rows afterwards) for ``counts`` new rows after ``n_held`` held ones."""
    h = np.asarray(n_held, np.int64)
    c = np.asarray(counts, np.int64)
    return np.maximum(h + c - delay, 0), np.minimum(delay, h + c)


def _gather_rows(a: np.ndarray, start: np.ndarray, n_rows: int) -> np.ndarray:
    """out[i, l] = a[start[l] + i, l] (row indices clipped to a's rows; padding rows repeat the last)."""
    if a.shape[0] == 0 or n_rows == 0:
        return np.zeros((n_rows, *a.shape[1:]), a.dtype)
    idx = np.minimum(start[None, :] + np.arange(n_rows)[:, None], a.shape[0] - 1)
    idx = idx.reshape(idx.shape + (1,) * (a.ndim - 2))
    return np.take_along_axis(a, idx, axis=0)


def delay_column(held: np.ndarray, n_held: np.ndarray, x: np.ndarray, counts: np.ndarray,
                 delay: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One input column through the hold: (emitted rows (M, A, ...), their counts, new held, new n_held).

    ``held`` (A, D, ...) and ``x`` (N, A, ...) must have the same dtype for a bit-exact pass-through
    (they are concatenated). M = the largest emitted count; rows past a lane's count are padding.
    """
    c = np.asarray(counts, np.int64)
    h = np.asarray(n_held, np.int64)
    n_out, n_new = aligned_counts(h, c, delay)
    if delay == 0:
        return x, c, held, h
    comb = np.concatenate([np.swapaxes(held, 0, 1), x], axis=0)  # (D + N, A, ...): held right-aligned, then x
    rows = int(n_out.max()) if n_out.size else 0
    out = _gather_rows(comb, delay - h, rows)
    new_held = np.swapaxes(_gather_rows(comb, c, delay), 0, 1).copy()
    return out, n_out, new_held, n_new


def delay_estimate(est: np.ndarray, n_held: np.ndarray, counts: np.ndarray, delay: int) -> np.ndarray:
    """The estimates (N, A, ...) of the new rows, aligned with :func:`delay_column`'s emitted rows."""
    if delay == 0:
        return est
    n_out, _ = aligned_counts(n_held, counts, delay)
    rows = int(n_out.max()) if n_out.size else 0
    return _gather_rows(est, np.maximum(0, delay - np.asarray(n_held, np.int64)), rows)


def flush_column(held: np.ndarray, n_held: np.ndarray) -> np.ndarray:
    """A lane's held rows at its end of stream, as a row table (max n_held, A, ...)."""
    h = np.asarray(n_held, np.int64)
    rows = int(h.max()) if h.size else 0
    return _gather_rows(np.swapaxes(held, 0, 1), held.shape[1] - h, rows)
