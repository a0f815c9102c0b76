"""Small deterministic stages for tests, examples and the conformance suite.

``testing.counter`` emits ``x = 0, 1, 2, ...`` at ``rate_hz``; ``testing.gain`` scales,
``testing.running_sum`` and ``testing.iir`` carry state (the hot-swap tests use them),
``testing.merge`` joins two inputs, ``testing.collect`` records what reaches it and
``testing.fail`` raises on a chosen value.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import ANY, Stage
from roadstream.stages.memory_sink import MemorySink

__all__ = ["CounterSource", "Gain", "RunningSum", "Iir", "Merge", "Collect", "FailAfter", "COLLECTED"]

COLLECTED: dict[str, list[Batch]] = {}
"""Batches received by ``testing.collect`` stages whose ``store`` param is set, by store name."""


def _ramp(n: int = 300, rate_hz: float = 100.0) -> Batch:
    t = (np.arange(n, dtype=np.int64) * int(round(1e9 / rate_hz))).astype(np.int64)
    return Batch(t, {"x": np.sin(np.arange(n) * 0.1) + np.arange(n) * 0.01})


@dataclass(frozen=True)
class CounterParams:
    n: int = field(default=1000, metadata={"doc": "samples to emit; 0 = endless", "min": 0})
    rate_hz: float = field(default=100.0, metadata={"unit": "Hz", "doc": "sample rate", "min": 1e-3})
    batch: int = field(default=0, metadata={"doc": "samples per batch; 0 = from the graph's batch settings",
                                            "min": 0})
    column: str = field(default="x", metadata={"doc": "name of the emitted column"})
    port_type: str = field(default=ANY, metadata={"doc": "type of the output port (for wiring tests)"})


class CounterSource(Stage):
    """Emits ``x = i`` at sample time ``i / rate_hz`` (int ns), ``n`` samples in all.

    >>> src = CounterSource({"n": 3, "batch": 2})
    >>> [b["out"]["x"].tolist() for b in (src.poll(), src.poll())], src.poll()
    ([[0.0, 1.0], [2.0]], None)
    """

    Params = CounterParams
    inputs: Mapping[str, str] = {}
    outputs = {"out": ANY}

    @classmethod
    def ports(cls, params: Any = None) -> tuple[dict[str, str], dict[str, str]]:
        return {}, {"out": params.port_type if params is not None else ANY}

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"n": 250, "batch": 16}

    def _init(self, state: int | None) -> None:
        self.next_index = 0 if state is None else int(state)

    def _poll(self) -> Batch | None:
        p = self.params
        if p.n and self.next_index >= p.n:
            return None
        size = p.batch or self.context.batch_samples(p.rate_hz)
        stop = self.next_index + size if not p.n else min(p.n, self.next_index + size)
        i = np.arange(self.next_index, stop, dtype=np.int64)
        self.next_index = stop
        period_ns = 1e9 / p.rate_hz
        return Batch(np.round(i * period_ns).astype(np.int64), {p.column: i.astype(np.float64)})

    def _snapshot(self) -> int:
        return self.next_index


@dataclass(frozen=True)
class GainParams:
    gain: float = field(default=2.0, metadata={"unit": "1", "doc": "factor applied to every column"})


class Gain(Stage):
    """Multiplies every column by ``gain`` (stateless).

    >>> Gain({"gain": 3}).process({"in": Batch(np.arange(2), {"x": np.ones(2)})})["out"]["x"].tolist()
    [3.0, 3.0]
    """

    Params = GainParams

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"in": _ramp()}

    def _process_batch(self, batch: Batch) -> Batch:
        return Batch(batch.t_ns, {k: v * self.params.gain for k, v in batch.data.items()}, batch.meta)


@dataclass(frozen=True)
class SumParams:
    column: str = field(default="x", metadata={"doc": "column to sum"})
    label: str = field(default="", metadata={"doc": "free text, no effect on the output"})


class RunningSum(Stage):
    """Cumulative sum of one column, carried across batches (output column ``sum``).

    >>> s = RunningSum()
    >>> s.process({"in": Batch(np.arange(3), {"x": np.ones(3)})})["out"]["sum"].tolist()
    [1.0, 2.0, 3.0]
    """

    Params = SumParams

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"in": _ramp()}

    def _init(self, state: float | None) -> None:
        self.total = 0.0 if state is None else float(state)

    def _process_batch(self, batch: Batch) -> Batch:
        x = batch[self.params.column]
        # a sequential sum keeps chunked == whole to the bit (np.cumsum pairs differently per length)
        out = np.empty(len(x))
        total = self.total
        for k, v in enumerate(x):
            total += v
            out[k] = total
        self.total = float(total)
        return Batch(batch.t_ns, {"sum": out}, batch.meta)

    def _snapshot(self) -> float:
        return self.total


@dataclass(frozen=True)
class IirParams:
    alpha: float = field(default=0.1, metadata={"unit": "1", "doc": "smoothing factor", "min": 0.0, "max": 1.0})
    column: str = field(default="x", metadata={"doc": "column to filter"})
    label: str = field(default="", metadata={"doc": "free text, no effect on the output"})


class Iir(Stage):
    """First-order low-pass ``y[k] = y[k-1] + alpha (x[k] - y[k-1])``, state ``y`` carried over.

    >>> f = Iir({"alpha": 0.5})
    >>> f.process({"in": Batch(np.arange(3), {"x": np.ones(3)})})["out"]["y"].tolist()
    [0.5, 0.75, 0.875]
    """

    Params = IirParams

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"in": _ramp()}

    def _init(self, state: float | None) -> None:
        self.y = 0.0 if state is None else float(state)

    def _process_batch(self, batch: Batch) -> Batch:
        x = batch[self.params.column]
        a = self.params.alpha
        out = np.empty(len(x))
        y = self.y
        for k, v in enumerate(x):
            y = y + a * (v - y)
            out[k] = y
        self.y = float(y)
        return Batch(batch.t_ns, {"y": out}, batch.meta)

    def _snapshot(self) -> float:
        return self.y


@dataclass(frozen=True)
class MergeState:
    a: Batch
    b: Batch


class Merge(Stage):
    """Joins inputs ``a`` and ``b`` sample by sample (in arrival order): ``x = a.x + b.x``.

    Samples wait in a buffer until the other side has arrived; the buffer is the state.

    >>> m = Merge()
    >>> m.process({"a": Batch(np.arange(2), {"x": np.ones(2)})})
    {}
    >>> m.process({"b": Batch(np.arange(3), {"x": np.ones(3)})})["out"]["x"].tolist()
    [2.0, 2.0]
    """

    inputs = {"a": ANY, "b": ANY}
    outputs = {"out": ANY}

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"a": _ramp(), "b": _ramp(250)}

    def _init(self, state: MergeState | None) -> None:
        empty = Batch.empty(["x"])
        self.pending = {"a": state.a if state else empty, "b": state.b if state else empty}

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        for port, batch in inputs.items():
            self.pending[port] = Batch.concat([self.pending[port], batch.select(["x"])])
        n = min(len(self.pending["a"]), len(self.pending["b"]))
        if n == 0:
            return {}
        a, b = self.pending["a"], self.pending["b"]
        out = Batch(a.t_ns[:n], {"x": a["x"][:n] + b["x"][:n]})
        self.pending = {"a": a.slice(n, len(a)), "b": b.slice(n, len(b))}
        return {"out": out}

    def _snapshot(self) -> MergeState:
        # slices are views: copy so later processing cannot reach into the snapshot
        a, b = self.pending["a"], self.pending["b"]
        return MergeState(Batch(a.t_ns.copy(), {"x": a["x"].copy()}), Batch(b.t_ns.copy(), {"x": b["x"].copy()}))


@dataclass(frozen=True)
class CollectParams:
    accepts: str = field(default=ANY, metadata={"doc": "type of the input port (for wiring tests)"})
    max_rows: int = field(default=0, metadata={"doc": "refuse (raise) beyond this many rows; 0 = no limit", "min": 0})
    store: str = field(default="", metadata={"doc": "also append batches to testing.COLLECTED[store]"})


class Collect(MemorySink):
    """The memory sink, which can also publish what it receives in ``COLLECTED[store]`` (for tests in
    another thread or process than the graph's).

    >>> c = Collect()
    >>> c.process({"in": Batch(np.arange(2), {"x": np.ones(2)})})
    {}
    >>> len(c.result())
    2
    """

    Params = CollectParams

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"in": _ramp()}

    def _init(self, state: None) -> None:
        super()._init(state)
        if self.params.store:
            COLLECTED.setdefault(self.params.store, [])

    def _process_batch(self, batch: Batch) -> None:
        super()._process_batch(batch)
        if self.params.store:
            COLLECTED[self.params.store].append(batch)


@dataclass(frozen=True)
class FailParams:
    fail_on: float = field(default=-1.0, metadata={"doc": "raise on a batch whose column x contains this value"})


class FailAfter(Stage):
    """Passes batches through, but raises ``RuntimeError`` on a batch containing ``x == fail_on``.

    >>> FailAfter({"fail_on": 1.0}).process({"in": Batch(np.arange(2), {"x": np.arange(2.0)})})
    Traceback (most recent call last):
    ...
    roadstream.core.errors.StageError: stage 'FailAfter': process failed: RuntimeError: boom at x=1.0
    """

    Params = FailParams

    @classmethod
    def example_input(cls) -> dict[str, Batch]:
        return {"in": _ramp()}

    def _process_batch(self, batch: Batch) -> Batch:
        if np.any(batch["x"] == self.params.fail_on):
            raise RuntimeError(f"boom at x={self.params.fail_on}")
        return batch
