"""The identity stage."""

from __future__ import annotations

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import ANY, Stage


class Passthrough(Stage):
    """Forwards every batch unchanged (a placeholder while wiring a graph).

    >>> Passthrough().process({"in": Batch(np.arange(2), {"x": np.ones(2)})})["out"]["x"].tolist()
    [1.0, 1.0]
    """

    inputs = {"in": ANY}
    outputs = {"out": ANY}

    def _process_batch(self, batch: Batch) -> Batch:
        return batch

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"in": Batch(np.arange(100, dtype=np.int64) * 10_000_000, {"x": np.sin(np.arange(100.0))})}
