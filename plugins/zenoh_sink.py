"""Zenoh sink: estimates, segments and raw streams published under roadstream/@v1/vehicle/<id>/..."""

from __future__ import annotations

import json
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.contract import TOPIC_SCHEMAS, encode, zenoh_key


@dataclass(frozen=True)
class ZenohSinkParams:
    recent_segments: int = field(default=50, metadata={"doc": "segments kept for the state queryable", "min": 0})
    liveliness: bool = field(default=True, metadata={"doc": "declare the vehicle's liveliness token"})
    topics: tuple[str, ...] = field(default=(), metadata={"doc": "publish only these topics (default: all)"})


class ZenohSink(Stage):
    """Publishes every connected stream on Zenoh, one JSON message per sample or segment.

    Keys ``roadstream/@v1/vehicle/<id>/<topic>`` (``estimate/road``, ``estimate/pasckf``,
    ``segments``, ...), encoding ``application/json;<schema name>`` (the JSON Schemas are
    published in the package). While open it holds a liveliness token
    ``roadstream/@v1/vehicle/<id>/alive`` and a queryable ``roadstream/@v1/vehicle/<id>/state``
    that answers a late joiner with the latest estimate and the recent segments.
    Uses the graph's shared Zenoh session (the graph's ``zenoh`` section).
    """

    Params = ZenohSinkParams
    inputs = {"estimate": "road_estimate", "segments": "segments", "suspension": "suspension", "speed": "speed",
              "gps": "gps", "truth": "truth"}
    outputs: Mapping[str, str] = {}
    conformance_skip = "opens a Zenoh session; covered by tests/io/test_zenoh.py"

    def _init(self, state: Any) -> None:
        self.latest: dict[str, Any] = {}
        self.recent: deque = deque(maxlen=max(1, self.params.recent_segments))
        if state is not None:
            self.latest = dict(state[0])
            self.recent.extend(state[1])
        self.published = 0
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._token: Any = None
        self._queryable: Any = None

    def _snapshot(self) -> tuple[dict[str, Any], tuple]:
        with self._lock:
            return dict(self.latest), tuple(self.recent)

    def _open(self) -> None:
        session = self.context.zenoh_session()
        vid = self.context.vehicle_id
        if self.params.liveliness:
            self._token = session.liveliness().declare_token(zenoh_key(vid, "alive"))
        self._queryable = session.declare_queryable(zenoh_key(vid, "state"), self._on_query)

    def _publisher(self, topic: str) -> Any:
        pub = self._pubs.get(topic)
        if pub is None:
            import zenoh

            enc = zenoh.Encoding.APPLICATION_JSON.with_schema(TOPIC_SCHEMAS[topic])
            pub = self.context.zenoh_session().declare_publisher(zenoh_key(self.context.vehicle_id, topic),
                                                                 encoding=enc)
            self._pubs[topic] = pub
        return pub

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        only = set(self.params.topics)
        for port, batch in inputs.items():
            last: dict[str, tuple[int, bytes]] = {}
            for topic, t, data in encode(port, batch):
                if only and topic not in only:
                    continue
                self._publisher(topic).put(data)
                self.published += 1
                last[topic] = (t, data)
                if topic == "/segments":
                    with self._lock:
                        self.recent.append((t, data.decode()))
            with self._lock:
                for topic, (t, data) in last.items():
                    self.latest[topic] = (t, data.decode())
        return {}

    def _on_query(self, query: Any) -> None:
        with self._lock:
            body = {"vehicle_id": self.context.vehicle_id,
                    "latest": {k: {"log_time": t, "message": json.loads(m)} for k, (t, m) in self.latest.items()},
                    "recent_segments": [{"log_time": t, "message": json.loads(m)} for t, m in self.recent]}
        import zenoh

        query.reply(zenoh_key(self.context.vehicle_id, "state"), json.dumps(body),
                    encoding=zenoh.Encoding.APPLICATION_JSON.with_schema("roadstream.VehicleState"))

    def _close(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass
        for h in (self._queryable, self._token):
            if h is not None:
                try:
                    h.undeclare()
                except Exception:  # noqa: BLE001
                    pass
