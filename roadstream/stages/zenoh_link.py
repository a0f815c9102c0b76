"""Zenoh link edges: one graph split across processes or machines, batches carried losslessly.

The vehicle half ends in ``zenoh_link_out``; the cloud half starts with ``zenoh_link_in``
with the same link ``name``. Every step of the sender travels as one binary frame
(:mod:`roadstream.io.zenoh_codec`: int64 ``t_ns`` plus the typed columns, a sequence number
per frame) on ``roadstream/@v1/vehicle/<id>/link/<name>``, reliable and with blocking
congestion control, so the receiver gets the very batches, in order, and notices a loss.
"""

from __future__ import annotations

import queue
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from roadstream.core.batch import Batch
from roadstream.core.errors import StageError
from roadstream.core.stage import ANY, VARIADIC, Stage
from roadstream.io.contract import zenoh_key
from roadstream.io.zenoh_codec import FRAME_SCHEMA, Frame, FrameError, decode_frame, encode_frame

__all__ = ["ZenohLinkIn", "ZenohLinkOut", "link_key"]


def link_key(vehicle_id: str, name: str) -> str:
    """``roadstream/@v1/vehicle/<id>/link/<name>``."""
    return zenoh_key(vehicle_id, f"link/{name}")


def _undeclare(handle: Any) -> None:
    if handle is not None:
        try:
            handle.undeclare()
        except Exception:  # noqa: BLE001 - the session may already be closed
            pass


# ---- the sending end ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ZenohLinkOutParams:
    name: str = field(default="link", metadata={"doc": "link name: key roadstream/@v1/vehicle/<id>/link/<name>"})
    vehicle_id: str = field(default="", metadata={"doc": "vehicle id in the key; '' = the graph's"})
    wait_for_subscriber_s: float = field(default=10.0, metadata={
        "unit": "s", "doc": "on open, wait this long for the receiving half to subscribe (0 = do not wait)",
        "min": 0.0})
    require_subscriber: bool = field(default=True, metadata={
        "doc": "fail on open when no receiver subscribed within wait_for_subscriber_s (else publish anyway)"})
    linger_s: float = field(default=5.0, metadata={
        "unit": "s", "doc": "at end of stream, wait this long for the receiver to confirm the end frame "
                            "(it unsubscribes)", "min": 0.0})


class ZenohLinkOut(Stage):
    """Sink end of a Zenoh link: publishes every batch it receives, on any input ports, losslessly.

    Connect any ports (``estimate``, ``suspension``, ...): one frame per step holds every
    port's batch, numbered ``seq = 0, 1, 2, ...`` (the snapshot carries the number on, so a
    hot swap of this stage leaves no gap). At end of stream (``flush``) it sends an end
    frame, which stops the receiving half, and waits up to ``linger_s`` for the receiver
    to confirm it. Closing without end of stream sends nothing: the receiver ends by its
    ``idle_timeout_s``.

    >>> link_key("car1", "main")
    'roadstream/@v1/vehicle/car1/link/main'
    """

    Params = ZenohLinkOutParams
    inputs: ClassVar[Mapping[str, str]] = {VARIADIC: ANY}
    outputs: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.testing.fakes import example_streams

        streams = example_streams()
        return {p: streams[p] for p in ("estimate", "gps", "segments")}

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"wait_for_subscriber_s": 0.0, "linger_s": 0.0}

    def _init(self, state: tuple[int, str] | int | None) -> None:
        # I/O timeouts only, never stream time: the one wall-clock read, injectable for tests
        self.monotonic: Callable[[], float] = time.monotonic
        # the stream id (epoch) goes on every frame, so a receiver tells this stream's end frame and
        # sequence numbers from another sender's (fleet-ingest ignores and counts frames of another
        # stream); it survives a hot swap with the sequence number (the snapshot)
        if isinstance(state, tuple):
            self.seq, self.stream = int(state[0]), str(state[1])
        else:
            self.seq, self.stream = (0 if state is None else int(state)), secrets.token_hex(8)
        self.frames_sent = 0
        self._pub: Any = None
        self._eos_sent = False
        self.key = link_key(self.params.vehicle_id or self.context.vehicle_id, self.params.name)

    def _snapshot(self) -> tuple[int, str]:
        return (self.seq, self.stream)

    def _open(self) -> None:
        import zenoh

        self._pub = self.context.zenoh_session().declare_publisher(
            self.key, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(FRAME_SCHEMA),
            congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        wait = self.params.wait_for_subscriber_s
        if wait > 0 and not self._wait_matching(True, wait):
            msg = (f"stage {self.stage_id!r}: no receiver subscribed to {self.key} within {wait:g} s "
                   f"(start the receiving half first, or raise wait_for_subscriber_s)")
            if self.params.require_subscriber:
                _undeclare(self._pub)
                self._pub = None
                raise StageError(msg, self.stage_id)
            self.log.warning("%s; publishing anyway", msg)

    def _wait_matching(self, want: bool, timeout_s: float) -> bool:
        deadline = self.monotonic() + timeout_s
        while self._pub.matching_status.matching != want:
            if self.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        batches = {p: b for p, b in inputs.items() if len(b)}
        if batches:
            self._pub.put(encode_frame(self.seq, batches, stream=self.stream))
            self.seq += 1
            self.frames_sent += 1
        return {}

    def _flush(self) -> dict[str, Batch]:
        if not self._eos_sent and self._pub is not None:
            self._pub.put(encode_frame(self.seq, {}, eos=True, reason="end_of_stream", stream=self.stream))
            self._eos_sent = True
            if self.params.linger_s > 0 and not self._wait_matching(False, self.params.linger_s):
                self.log.warning("stage %r: the receiver of %s did not confirm the end frame within %g s",
                                 self.stage_id, self.key, self.params.linger_s)
        return {}

    def _close(self) -> None:
        _undeclare(self._pub)
        self._pub = None


# ---- the receiving end -------------------------------------------------------------------------
@dataclass(frozen=True)
class ZenohLinkInParams:
    ports: dict[str, str] = field(default_factory=dict, metadata={
        "doc": "output ports and their types, as the sender's inputs: {estimate: road_estimate, ...}"})
    name: str = field(default="link", metadata={"doc": "link name: key roadstream/@v1/vehicle/<id>/link/<name>"})
    vehicle_id: str = field(default="", metadata={"doc": "vehicle id in the key; '' = the graph's"})
    queue_size: int = field(default=64, metadata={"doc": "frames held until the graph takes them (then Zenoh "
                                                  "is back-pressured; nothing is dropped)", "min": 1})
    idle_timeout_s: float = field(default=0.0, metadata={
        "unit": "s", "doc": "end the stream after this long without a frame (0 = never: only the end frame "
                            "ends it)", "min": 0.0})
    on_gap: str = field(default="warn", metadata={
        "doc": "a missing frame (sequence gap): warn (count and log) or fail (stop the graph)",
        "choices": ("warn", "fail")})

    def __post_init__(self) -> None:
        if not self.ports:
            raise ValueError("param 'ports' is empty: name the ports the sender sends, e.g. {estimate: road_estimate}")
        for port, kind in self.ports.items():
            if not isinstance(port, str) or not isinstance(kind, str):
                raise ValueError(f"param 'ports': {port!r}: {kind!r} must map a port name to a port type string")


@dataclass(frozen=True)
class ZenohLinkInState:
    next_seq: int
    counters: tuple[tuple[str, int], ...]


class ZenohLinkIn(Stage):
    """Source end of a Zenoh link: emits the batches a ``zenoh_link_out`` sent, in order.

    Output ports are the ``ports`` param (as the sender's input ports, with their types).
    Each poll emits one frame: the batches of one sender step, bit-identical. Frames are
    numbered; a gap is counted (``stats["lost"]``) and logged, or stops the graph with
    ``on_gap: fail``; a repeated frame is dropped. The stream ends at the sender's end
    frame (or after ``idle_timeout_s`` without a frame).
    """

    Params = ZenohLinkInParams
    inputs: ClassVar[Mapping[str, str]] = {}
    outputs: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"ports": {"estimate": "road_estimate", "gps": "gps"}, "queue_size": 1000}

    @classmethod
    def conformance_feed(cls, stage: Stage) -> None:
        """Put what a sender would: the example streams in steps of 1, 3, 7, ... rows, one frame each
        (seq 0, 1, ...), then the end frame, on the stage's session."""
        from roadstream.testing.conformance import split
        from roadstream.testing.fakes import example_streams

        assert isinstance(stage, ZenohLinkIn)
        streams = example_streams(1.0)
        steps = split({p: streams[p] for p in stage.out_ports})
        session = stage.context.zenoh_session()
        for seq, batches in enumerate(steps):
            session.put(stage.key, encode_frame(seq, batches, stream="conformance"))
        session.put(stage.key, encode_frame(len(steps), {}, eos=True, reason="end_of_stream", stream="conformance"))

    @classmethod
    def ports(cls, params: Any = None) -> tuple[dict[str, str], dict[str, str]]:
        return {}, dict(params.ports) if params is not None else {}

    def _init(self, state: ZenohLinkInState | None) -> None:
        # I/O timeouts only, never stream time: the one wall-clock read, injectable for tests
        self.monotonic: Callable[[], float] = time.monotonic
        self.next_seq = 0 if state is None else state.next_seq
        self.stats = {"frames": 0, "lost": 0, "duplicates": 0, "malformed": 0}
        if state is not None:
            self.stats.update(dict(state.counters))
        self._queue: queue.Queue[Frame] = queue.Queue(self.params.queue_size)
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._sub: Any = None
        self._ended = False
        self._last_data = 0.0
        self.end_reason = ""
        self.key = link_key(self.params.vehicle_id or self.context.vehicle_id, self.params.name)

    def _snapshot(self) -> ZenohLinkInState:
        with self._lock:
            return ZenohLinkInState(self.next_seq, tuple(sorted(self.stats.items())))

    def _open(self) -> None:
        self._last_data = self.monotonic()
        self._sub = self.context.zenoh_session().declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            frame = decode_frame(sample.payload.to_bytes())
        except FrameError as exc:
            with self._lock:
                self.stats["malformed"] += 1
            self.log.error("stage %r: dropped a malformed frame on %s: %s", self.stage_id, self.key, exc)
            return
        except Exception as exc:  # noqa: BLE001 - never raise into Zenoh's thread
            self.log.error("stage %r: failed on a frame from %s: %s", self.stage_id, self.key, exc)
            return
        while not self._closing.is_set():  # block Zenoh (back-pressure), but notice a close
            try:
                self._queue.put(frame, timeout=0.1)
                return
            except queue.Full:
                continue

    def _poll(self) -> dict[str, Batch] | None:
        while not self._ended:
            try:
                frame = self._queue.get_nowait()
            except queue.Empty:
                return self._idle()
            self._last_data = self.monotonic()
            if frame.seq < self.next_seq:
                with self._lock:
                    self.stats["duplicates"] += 1
                continue
            if frame.seq > self.next_seq:
                self._gap(frame.seq)
            self.next_seq = frame.seq + 1
            if frame.eos:
                self.next_seq = frame.seq  # the end frame does not count as a batch
                self._end(frame.reason or "end_of_stream")
                return None
            with self._lock:
                self.stats["frames"] += 1
            unknown = sorted(set(frame.batches) - set(self.out_ports))
            if unknown:
                raise StageError(f"stage {self.stage_id!r}: frame {frame.seq} on {self.key} carries ports {unknown} "
                                 f"that param 'ports' does not declare; declared: {sorted(self.out_ports)}",
                                 self.stage_id)
            return {p: b for p, b in frame.batches.items() if len(b)}
        return None

    def _gap(self, seq: int) -> None:
        missing = seq - self.next_seq
        with self._lock:
            self.stats["lost"] += missing
        msg = (f"stage {self.stage_id!r}: {missing} frame(s) lost on {self.key}: expected frame {self.next_seq}, "
               f"got {seq}" + (" (the receiver subscribed late?)" if self.next_seq == 0 else ""))
        if self.params.on_gap == "fail":
            raise StageError(msg, self.stage_id)
        self.log.warning("%s", msg)

    def _idle(self) -> dict[str, Batch] | None:
        timeout = self.params.idle_timeout_s
        if timeout > 0 and self.monotonic() - self._last_data > timeout:
            self._end(f"no frame for {timeout:g} s")
            self.log.warning("stage %r: no frame on %s for %g s: end of stream", self.stage_id, self.key, timeout)
            return None
        return {}

    def _end(self, reason: str) -> None:
        self._ended = True
        self.end_reason = reason
        # unsubscribing tells the sender (waiting in its linger) that the end frame arrived
        self._closing.set()
        _undeclare(self._sub)
        self._sub = None

    def _close(self) -> None:
        self._closing.set()
        _undeclare(self._sub)
        self._sub = None
