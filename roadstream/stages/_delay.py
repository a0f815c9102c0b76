"""Row alignment for estimators that answer for an earlier sample.

An estimator whose output at input sample k is the estimate for sample k - D (the NARX
with its one-sample delay, a fixed-lag filter) holds back the last D input rows, so every
row it emits carries, side by side, the inputs and the estimates of the same instant. The
held rows are part of the stage's state; at end of stream they are emitted with NaN
estimates (no data ever came to estimate them).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from roadstream.core.batch import Batch

__all__ = ["delay_merge", "flush_held"]


def delay_merge(held: Batch | None, batch: Batch, new_cols: Mapping[str, np.ndarray],
                delay: int) -> tuple[Batch | None, Batch]:
    """(new held rows, output rows). ``new_cols[k]`` estimates input row k - delay.

    The estimates of the stream's first ``delay`` samples refer to before its start and are dropped.
    """
    n = len(batch)
    if delay == 0:
        return None, batch.with_columns(**{k: np.asarray(v, float) for k, v in new_cols.items()})
    if held is not None and len(held) == delay == n:  # the live steady state: emit the held rows, hold the new
        return batch, held.select(batch.columns).with_columns(**{k: np.asarray(v, float) for k, v in new_cols.items()})
    combined = batch if held is None or len(held) == 0 else Batch.concat([held.select(batch.columns), batch])
    h = len(combined) - n  # held rows in front
    # estimate k refers to combined row h + k - delay; keep those with a row index >= 0
    k0 = max(0, delay - h)
    rows = np.arange(h + k0 - delay, h + n - delay)
    out = combined.slice(int(rows[0]), int(rows[-1]) + 1) if rows.size else combined.slice(0, 0)
    out = out.with_columns(**{k: np.asarray(v, float)[k0:] for k, v in new_cols.items()})
    new_held = combined.slice(len(combined) - min(delay, len(combined)), len(combined))
    return new_held, out


def flush_held(held: Batch | None, names: tuple[str, ...]) -> Batch | None:
    if held is None or len(held) == 0:
        return None
    return held.with_columns(**{k: np.full(len(held), np.nan) for k in names})
