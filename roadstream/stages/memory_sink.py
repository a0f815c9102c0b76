"""A sink that keeps what reaches it in memory, for programs that run a graph and read the result.

``roadstream.fleet.batch_replay`` runs a replay graph with its file sinks replaced by one of these
and reads the segments back with :meth:`MemorySink.result`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import ANY, Stage

__all__ = ["MemorySink", "MemorySinkParams"]


@dataclass(frozen=True)
class MemorySinkParams:
    accepts: str = field(default=ANY, metadata={"doc": "type of the input port"})
    max_rows: int = field(default=0, metadata={"doc": "refuse (raise) beyond this many rows; 0 = no limit",
                                               "min": 0})


class MemorySink(Stage):
    """Sink that keeps every batch it receives (``.batches``, ``.result()``); ``flushed`` at end.

    >>> s = MemorySink()
    >>> s.process({"in": Batch(np.arange(2), {"x": np.ones(2)})})
    {}
    >>> len(s.result())
    2
    """

    Params = MemorySinkParams
    outputs: Mapping[str, str] = {}

    @classmethod
    def ports(cls, params: Any = None) -> tuple[dict[str, str], dict[str, str]]:
        return {"in": params.accepts if params is not None else ANY}, {}

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        t = np.arange(300, dtype=np.int64) * 10_000_000
        return {"in": Batch(t, {"x": np.sin(np.arange(300) * 0.1)})}

    def _init(self, state: None) -> None:
        self.batches: list[Batch] = []
        self.rows = 0
        self.flushed = False

    def _process_batch(self, batch: Batch) -> None:
        self.rows += len(batch)
        if self.params.max_rows and self.rows > self.params.max_rows:
            raise ValueError(f"memory_sink: more than max_rows={self.params.max_rows} rows")
        self.batches.append(batch)

    def _flush(self) -> dict[str, Batch]:
        self.flushed = True
        return {}

    def result(self) -> Batch:
        return Batch.concat(self.batches)
