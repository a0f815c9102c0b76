"""``example.moving_rms``: the RMS of one column over the last ``window`` samples.

It shows what a third-party stage needs: a frozen Params dataclass whose fields carry docs and
bounds, ``example_input`` for the conformance suite, and a state (the last ``window - 1`` samples)
that ``_snapshot`` returns and ``_init`` resumes from, so chunked processing equals one pass and a
hot swap loses nothing. Its tests call ``roadstream.testing.check_stage(MovingRms)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import ANY, Stage


@dataclass(frozen=True)
class MovingRmsParams:
    column: str = field(default="x", metadata={"doc": "the column to take the RMS of"})
    window: int = field(default=50, metadata={"doc": "samples in the window", "min": 1, "max": 100_000})


class MovingRms(Stage):
    """RMS of ``column`` over the last ``window`` samples (fewer at the start), as column ``rms``."""

    Params = MovingRmsParams
    inputs = {"in": ANY}
    outputs = {"out": ANY}

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        n = 400
        return {"in": Batch(np.arange(n, dtype=np.int64) * 10_000_000, {"x": np.sin(np.arange(n) * 0.3)})}

    def _init(self, state: np.ndarray | None) -> None:
        self.tail = np.zeros(0) if state is None else np.asarray(state, dtype=float).copy()

    def _process_batch(self, batch: Batch) -> Batch:
        w = self.params.window
        x = np.concatenate([self.tail, np.asarray(batch[self.params.column], dtype=float)])
        k = len(self.tail)
        out = np.empty(len(batch))
        for i in range(len(batch)):
            end = k + i + 1
            start = max(0, end - w)
            seg = x[start:end]  # a fresh dot product per row: chunked == one pass to the bit
            out[i] = float(np.sqrt(np.dot(seg, seg) / len(seg)))
        self.tail = x[-(w - 1):].copy() if w > 1 else np.zeros(0)
        return Batch(batch.t_ns, {**batch.data, "rms": out}, batch.meta)

    def _snapshot(self) -> np.ndarray:
        return self.tail.copy()
