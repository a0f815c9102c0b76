"""Row alignment for estimator stages that answer for an earlier sample: the Batch shell of
:mod:`roadstream.kernels.align` (one lane).

An estimator whose output at input sample k is the estimate for sample k - D (the NARX with
its one-sample delay, a fixed-lag filter) holds back the last D input rows, so every row it
emits carries, side by side, the inputs and the estimates of the same instant. The held rows
(a Batch of at most D rows) are part of the stage's state; at end of stream they are emitted
with NaN estimates (no data ever came to estimate them). Fleet-ingest runs the same kernel over
its vehicle lanes.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.kernels.align import delay_column, delay_estimate

__all__ = ["delay_merge", "flush_held"]


def _through(held: np.ndarray | None, h: int, x: np.ndarray, delay: int) -> tuple[np.ndarray, np.ndarray]:
    """(emitted rows, new held rows) of one column, one lane."""
    store = np.zeros((1, delay, *x.shape[1:]), x.dtype)
    if h:
        store[0, delay - h:] = held
    cnt = np.array([x.shape[0]], np.int64)
    y, n_out, new, nh = delay_column(store, np.array([h], np.int64), x[:, None], cnt, delay)
    return y[:int(n_out[0]), 0], new[0, delay - int(nh[0]):]


SMALL_BATCH = 4  # rows: delay_merge joins the held rows and a batch this small by plain concatenation


def _joinable(held: Batch, batch: Batch, new: Mapping[str, np.ndarray], n: int) -> bool:
    """The held rows have the batch's columns and dtypes, and every estimate has a value per batch row."""
    hd, bd = held.data, batch.data
    return (len(hd) == len(bd) and all(c in hd and hd[c].dtype == a.dtype for c, a in bd.items())
            and all(v.shape == (n,) for v in new.values()))


def delay_merge(held: Batch | None, batch: Batch, new_cols: Mapping[str, np.ndarray],
                delay: int) -> tuple[Batch | None, Batch]:
    """(new held rows, output rows). ``new_cols[k]`` estimates input row k - delay.

    The estimates of the stream's first ``delay`` samples refer to before its start and are dropped.
    """
    new = {k: np.asarray(v, float) for k, v in new_cols.items()}
    if delay == 0:
        return None, batch.with_columns(**new)
    h = 0 if held is None else len(held)
    n = len(batch)
    if h == delay == n:  # the live steady state: emit the held rows, hold the new (what the kernel gives)
        return batch, held.select(batch.columns).with_columns(**new)  # type: ignore[union-attr]
    if held is not None and h == delay < n <= SMALL_BATCH and _joinable(held, batch, new, n):
        # a live tick of a few rows: the held rows and the batch's first n - delay joined directly (what the
        # per-column kernel below computes, without its ~3 us per column), the batch's last delay rows held
        k = n - delay
        cols = {c: np.concatenate([held[c], batch[c][:k]]) for c in batch.columns}
        cols.update(new)
        return batch.slice(k, n), Batch._trusted(np.concatenate([held.t_ns, batch.t_ns[:k]]), cols, batch.meta)
    t, t_held = _through(None if held is None else held.t_ns, h, batch.t_ns, delay)
    out, keep = {}, {}
    for name in batch.columns:
        out[name], keep[name] = _through(None if held is None else held[name], h, batch[name], delay)
    hn, cn = np.array([h], np.int64), np.array([n], np.int64)
    for name, v in new.items():
        out[name] = delay_estimate(v[:, None], hn, cn, delay)[:, 0]
    return Batch(t_held, keep, batch.meta), Batch(t, out, batch.meta)


def flush_held(held: Batch | None, names: tuple[str, ...]) -> Batch | None:
    """The held rows at end of stream, with NaN in the estimate columns ``names``."""
    if held is None or len(held) == 0:
        return None
    return held.with_columns(**{k: np.full(len(held), np.nan) for k in names})
