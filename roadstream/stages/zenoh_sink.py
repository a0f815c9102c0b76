"""Zenoh sink: estimates, segments and raw streams published under roadstream/@v1/vehicle/<id>/..."""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.contract import TOPIC_SCHEMAS, encode, zenoh_key
from roadstream.io.zenoh_codec import encode_time

__all__ = ["STATE_SCHEMA", "ZenohSink"]

STATE_SCHEMA = "roadstream.VehicleState"
"""Schema name declared on the state queryable's reply."""


@dataclass(frozen=True)
class ZenohSinkParams:
    recent_segments: int = field(default=50, metadata={"doc": "segments kept for the state queryable", "min": 0})
    liveliness: bool = field(default=True, metadata={"doc": "declare the vehicle's liveliness token"})
    topics: tuple[str, ...] = field(default=(), metadata={"doc": "publish only these topics (default: all)"})
    congestion_control: str = field(default="block", metadata={
        "doc": "when the network queue is full: block (back-pressure, every message arrives) or drop",
        "choices": ("block", "drop")})
    wait_for_subscriber_s: float = field(default=0.0, metadata={
        "unit": "s", "doc": "when a topic is first published, wait this long for a subscriber to match it "
                            "(0 = do not wait: live pub/sub, late joiners use the state queryable)", "min": 0.0})


class _VehicleServices:
    """The liveliness token and the state queryable of one vehicle on one session, shared by its sinks.

    A graph may have several Zenoh sinks; the vehicle still has one token and one queryable,
    whose reply merges what every sink published.
    """

    _registry: ClassVar[dict[tuple[int, str], _VehicleServices]] = {}
    _registry_lock = threading.Lock()

    def __init__(self, session: Any, vehicle_id: str) -> None:
        self.session = session
        self.vehicle_id = vehicle_id
        self.sinks: list[ZenohSink] = []
        self.token: Any = None
        self.queryable: Any = None

    @classmethod
    def attach(cls, session: Any, vehicle_id: str, sink: ZenohSink) -> _VehicleServices:
        key = (id(session), vehicle_id)
        with cls._registry_lock:
            svc = cls._registry.get(key)
            if svc is None:
                svc = cls(session, vehicle_id)
                svc.queryable = session.declare_queryable(zenoh_key(vehicle_id, "state"), svc._on_query)
                cls._registry[key] = svc
            if sink.params.liveliness and svc.token is None:
                svc.token = session.liveliness().declare_token(zenoh_key(vehicle_id, "alive"))
            svc.sinks.append(sink)
            return svc

    def detach(self, sink: ZenohSink) -> None:
        with self._registry_lock:
            if sink in self.sinks:
                self.sinks.remove(sink)
            if self.sinks:
                return
            self._registry.pop((id(self.session), self.vehicle_id), None)
        for h in (self.queryable, self.token):
            if h is not None:
                try:
                    h.undeclare()
                except Exception:  # noqa: BLE001 - the session may already be closed
                    pass

    def state(self) -> dict[str, Any]:
        latest: dict[str, tuple[int, str]] = {}
        segments: list[tuple[int, str]] = []
        for sink in list(self.sinks):
            snap_latest, snap_recent = sink._snapshot()
            for topic, (t, m) in snap_latest.items():
                if topic not in latest or t >= latest[topic][0]:
                    latest[topic] = (t, m)
            segments.extend(snap_recent)
        segments.sort(key=lambda x: x[0])
        return {"vehicle_id": self.vehicle_id,
                "latest": {k: {"log_time": t, "message": json.loads(m)} for k, (t, m) in sorted(latest.items())},
                "recent_segments": [{"log_time": t, "message": json.loads(m)} for t, m in segments]}

    def _on_query(self, query: Any) -> None:
        import zenoh

        try:
            body = json.dumps(self.state(), separators=(",", ":"))
            query.reply(zenoh_key(self.vehicle_id, "state"), body,
                        encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(STATE_SCHEMA))
        except Exception as exc:  # noqa: BLE001 - never raise into Zenoh's thread
            try:
                query.reply_err(f"state query failed: {type(exc).__name__}: {exc}")
            except Exception:  # noqa: BLE001
                pass


class ZenohSink(Stage):
    """Publishes every connected stream on Zenoh, one JSON message per sample or segment.

    Keys ``roadstream/@v1/vehicle/<id>/<topic>`` (``estimate/road``, ``estimate/pasckf``,
    ``segments``, ``vehicle/suspension``, ...), payload the v1 JSON message, encoding
    ``application/json;<schema name>`` (the JSON Schemas are published in the package),
    attachment the sample time as ASCII decimal int ns (the ``log_time`` of the MCAP sink).
    While open the vehicle holds one liveliness token ``roadstream/@v1/vehicle/<id>/alive``
    and one queryable ``roadstream/@v1/vehicle/<id>/state`` (shared by the graph's Zenoh
    sinks), which answers a late joiner with ``{vehicle_id, latest: {topic: {log_time,
    message}}, recent_segments: [{log_time, message}, ...]}``. Uses the graph's shared
    session (its ``zenoh`` section). Publication is reliable; with ``congestion_control:
    block`` (the default) nothing is dropped, a slow network back-pressures the graph.
    """

    Params = ZenohSinkParams
    inputs: ClassVar[Mapping[str, str]] = {
        "estimate": "road_estimate", "segments": "segments", "suspension": "suspension", "speed": "speed",
        "gps": "gps", "truth": "truth"}
    outputs: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.testing.fakes import example_streams

        return example_streams()

    def _init(self, state: Any) -> None:
        # I/O timeouts only, never stream time: the one wall-clock read, injectable for tests
        self.monotonic: Callable[[], float] = time.monotonic
        self.latest: dict[str, tuple[int, str]] = {}
        self.recent: deque[tuple[int, str]] = deque(maxlen=self.params.recent_segments)
        if state is not None:
            self.latest = dict(state[0])
            self.recent.extend(state[1])
        self.published = 0
        self.published_by_topic: dict[str, int] = {}
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._services: _VehicleServices | None = None

    def _snapshot(self) -> tuple[dict[str, tuple[int, str]], tuple[tuple[int, str], ...]]:
        with self._lock:
            return dict(self.latest), tuple(self.recent)

    def _open(self) -> None:
        self._services = _VehicleServices.attach(self.context.zenoh_session(), self.context.vehicle_id, self)

    def _publisher(self, topic: str) -> Any:
        pub = self._pubs.get(topic)
        if pub is None:
            import zenoh

            cc = zenoh.CongestionControl.BLOCK if self.params.congestion_control == "block" \
                else zenoh.CongestionControl.DROP
            pub = self.context.zenoh_session().declare_publisher(
                zenoh_key(self.context.vehicle_id, topic),
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(TOPIC_SCHEMAS[topic]),
                congestion_control=cc, reliability=zenoh.Reliability.RELIABLE)
            self._pubs[topic] = pub
            wait = self.params.wait_for_subscriber_s
            if wait > 0:
                deadline = self.monotonic() + wait
                while not pub.matching_status.matching and self.monotonic() < deadline:
                    time.sleep(0.005)
        return pub

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        only = set(self.params.topics)
        for port, batch in inputs.items():
            last: dict[str, tuple[int, bytes]] = {}
            segments: list[tuple[int, str]] = []
            for topic, t, data in encode(port, batch):
                if only and topic not in only:
                    continue
                self._publisher(topic).put(data, attachment=encode_time(t))
                self.published += 1
                self.published_by_topic[topic] = self.published_by_topic.get(topic, 0) + 1
                last[topic] = (t, data)
                if topic == "/segments":
                    segments.append((t, data.decode()))
            with self._lock:
                self.recent.extend(segments)
                for topic, (t, data) in last.items():
                    self.latest[topic] = (t, data.decode())
        return {}

    def _close(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass
        self._pubs.clear()
        if self._services is not None:
            self._services.detach(self)
            self._services = None
