"""Zenoh source: raw sensor messages of the v1 input contract, received on Zenoh."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.contract import zenoh_key
from roadstream.io.zenoh_codec import RAW_KINDS, RawError, decode_raw, raw_columns

END_KEY = "end"
"""``roadstream/@v1/vehicle/<id>/raw/end``: a message here ends the stream (any payload)."""

_LOG_FIRST = 10  # malformed messages logged one by one; after that every _LOG_EVERY-th
_LOG_EVERY = 1000


@dataclass(frozen=True)
class ZenohSourceParams:
    vehicle_id: str = field(default="", metadata={"doc": "vehicle whose raw keys to subscribe to; '' = the "
                                                  "graph's vehicle id"})
    queue_size: int = field(default=10000, metadata={"doc": "received samples held until the graph takes them",
                                                     "min": 1})
    policy: str = field(default="block", metadata={
        "doc": "when the queue is full: block (back-pressure onto Zenoh, nothing lost) or drop_oldest (counted)",
        "choices": ("block", "drop_oldest")})
    idle_timeout_s: float = field(default=0.0, metadata={
        "unit": "s", "doc": "end the stream after this long without a message (0 = never; the stream also ends "
                            "on a message at raw/end)", "min": 0.0})
    max_batch: int = field(default=1000, metadata={"doc": "most samples taken from the queue per poll", "min": 1})


@dataclass(frozen=True)
class ZenohSourceState:
    """What a swapped-in source carries on: its counters (the subscription itself is re-declared)."""

    counters: tuple[tuple[str, int], ...]


class ZenohSource(Stage):
    """Subscribes to ``roadstream/@v1/vehicle/<id>/raw/{suspension,speed,gps}`` and emits the v1 input streams.

    Payloads are the JSON messages of the input contract (``roadstream.Suspension``,
    ``roadstream.Speed``, ``foxglove.LocationFix``); the sample time travels in the Zenoh
    attachment as ASCII decimal int ns (a GPS fix may carry it in ``timestamp`` instead).
    Ports ``suspension`` (acc_sprung, acc_unsprung, deflection: NaN when absent), ``speed``
    (speed) and ``gps`` (latitude, longitude, altitude) have the synthetic source's types,
    batches hold the samples in arrival order.

    Zenoh delivers on its own thread into a bounded queue (``queue_size``, ``policy``); each
    poll takes what has arrived. A malformed message (not JSON, a missing or non-finite
    field, no sample time) is counted in ``stats["malformed"]`` and logged with its key and
    the reason, and the stream goes on. The stream ends on a message at
    ``.../raw/end``, or after ``idle_timeout_s`` without data.

    >>> ZenohSource.ports(None)[1]
    {'suspension': 'suspension', 'speed': 'speed', 'gps': 'gps'}
    """

    Params = ZenohSourceParams
    inputs: ClassVar[Mapping[str, str]] = {}
    outputs: ClassVar[Mapping[str, str]] = {"suspension": "suspension", "speed": "speed", "gps": "gps"}
    conformance_live = True  # a subscription: what was put while the source was down is gone

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"max_batch": 16}

    @classmethod
    def conformance_feed(cls, stage: Stage) -> None:
        """Put a short drive's raw messages, in time order, then ``raw/end``, on the stage's session."""
        from roadstream.io.contract import encode
        from roadstream.io.zenoh_codec import encode_time
        from roadstream.testing.fakes import example_streams, time_ordered

        assert isinstance(stage, ZenohSource)
        streams = {k: b for k, b in example_streams(1.0).items() if k in RAW_KINDS}
        # one message per row and sample time (a GPS row without a fix has none)
        by_time = {port: {t: data for _topic, t, data in encode(port, b)} for port, b in streams.items()}
        session = stage.context.zenoh_session()
        for port, t, _row in time_ordered(streams):
            data = by_time[port].get(t)
            if data is not None:
                session.put(stage.prefix + port, data, attachment=encode_time(t))
        session.put(stage.prefix + END_KEY, b"{}")

    def _init(self, state: ZenohSourceState | None) -> None:
        # I/O timeouts only, never stream time: the one wall-clock read, injectable for tests
        self.monotonic: Callable[[], float] = time.monotonic
        self.stats: dict[str, int] = {"received": 0, "malformed": 0, "dropped": 0, "unknown_key": 0,
                                      "after_end": 0}
        if state is not None:
            self.stats.update(dict(state.counters))
        self._lock = threading.Lock()
        self._queue: queue.Queue[tuple[str, int, dict[str, float]]] = queue.Queue(self.params.queue_size)
        self._sub: Any = None
        self._closing = threading.Event()
        self._ended = False
        self._end_seen = False
        self._unknown_keys: set[str] = set()
        self._last_data = 0.0
        vid = self.params.vehicle_id or self.context.vehicle_id
        self.prefix = zenoh_key(vid, "raw") + "/"

    def _snapshot(self) -> ZenohSourceState:
        with self._lock:
            return ZenohSourceState(tuple(sorted(self.stats.items())))

    def _open(self) -> None:
        session = self.context.zenoh_session()
        self._last_data = self.monotonic()
        self._sub = session.declare_subscriber(self.prefix + "**", self._on_sample)

    def _count(self, what: str) -> int:
        with self._lock:
            self.stats[what] += 1
            return self.stats[what]

    def _on_sample(self, sample: Any) -> None:
        """Zenoh's thread: decode, count, enqueue. Never raises (a bad message must not stop Zenoh)."""
        try:
            self._receive(sample)
        except Exception as exc:  # noqa: BLE001 - last line of defence on a foreign thread
            self.log.error("stage %r: zenoh_source: failed on %s: %s", self.stage_id, sample.key_expr, exc)

    def _receive(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        kind = key.removeprefix(self.prefix)
        if kind == END_KEY:
            self._end_seen = True
            self._put((END_KEY, 0, {}))
            return
        if self._end_seen:
            self._count("after_end")
            return
        if kind not in RAW_KINDS:
            self._count("unknown_key")
            if key not in self._unknown_keys:
                self._unknown_keys.add(key)
                self.log.warning("stage %r: ignoring key %s: not one of raw/%s", self.stage_id, key,
                                 "|".join((*RAW_KINDS, END_KEY)))
            return
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        try:
            t, row = decode_raw(kind, sample.payload.to_bytes(), attachment)
        except RawError as exc:
            n = self._count("malformed")
            if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
                self.log.warning("stage %r: malformed message #%d on %s: %s", self.stage_id, n, key, exc)
            return
        self._put((kind, t, row))

    def _put(self, item: tuple[str, int, dict[str, float]]) -> None:
        if self.params.policy == "drop_oldest":
            while True:
                try:
                    self._queue.put_nowait(item)
                    break
                except queue.Full:
                    try:
                        self._queue.get_nowait()
                        self._count("dropped")
                    except queue.Empty:
                        pass
        else:
            # block Zenoh's thread (back-pressure) but wake up to notice a close
            while not self._closing.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
        if item[0] != END_KEY:
            self._count("received")

    def _poll(self) -> dict[str, Batch] | None:
        if self._ended:
            return None
        rows: dict[str, tuple[list[int], list[dict[str, float]]]] = {}
        n = 0
        while n < self.params.max_batch:
            try:
                kind, t, row = self._queue.get_nowait()
            except queue.Empty:
                break
            if kind == END_KEY:
                self._ended = True
                break
            ts, rs = rows.setdefault(kind, ([], []))
            ts.append(t)
            rs.append(row)
            n += 1
        now = self.monotonic()
        if n:
            self._last_data = now
        elif self._ended:
            return None
        elif self.params.idle_timeout_s > 0 and now - self._last_data > self.params.idle_timeout_s:
            self.log.info("stage %r: no message on %s** for %.1f s: end of stream", self.stage_id, self.prefix,
                          self.params.idle_timeout_s)
            self._ended = True
            return None
        out: dict[str, Batch] = {}
        for kind, (ts, rs) in rows.items():
            cols = {c: np.array([r[c] for r in rs], float) for c in raw_columns(kind)}
            out[kind] = Batch(np.array(ts, np.int64), cols)
        return out

    def _close(self) -> None:
        self._closing.set()
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass
        if any(self.stats[k] for k in ("malformed", "dropped", "unknown_key", "after_end")):
            self.log.log(logging.WARNING, "stage %r: zenoh_source on %s**: %s", self.stage_id, self.prefix,
                         ", ".join(f"{k} {v}" for k, v in self.stats.items()))
