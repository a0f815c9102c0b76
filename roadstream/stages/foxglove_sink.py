"""Foxglove live sink: the graph's streams served over the Foxglove WebSocket protocol (``foxglove-sdk``).

The same topics, bytes, schema names and encodings as the MCAP sink (:mod:`roadstream.io.channels`),
plus ``/map/segments``: the drive's segments as one ``foxglove.GeoJSON`` FeatureCollection coloured by
IRI (:mod:`roadstream.fleet.geojson`, as the GeoJSON sink draws them). Open ``ws://HOST:PORT`` in
Foxglove and load ``docs/foxglove/roadstream-layout.json`` (docs/foxglove.md).

Why a queue and a thread: the graph runs in one thread and must never wait for a viewer. ``process``
only appends the batch to a bounded queue (``queue_batches``; when it is full the oldest batch is
dropped and counted); a worker thread encodes and hands the messages to the SDK, which keeps a bounded
backlog per client (``client_backlog``; it drops a slow client's oldest messages, and disconnects a
client whose control queue fills). With no subscriber on a port's topics nothing is encoded at all.

Why every channel is advertised at open, before the server starts: with foxglove-sdk 0.30.3 a channel
created while a client is connected can be advertised before the server can subscribe to it, and the
client's immediate subscribe is refused ("attempted to subscribe to unknown channel"; often, for a client
that subscribes as soon as a channel is advertised). Channels that exist before the server starts are not.

:func:`with_foxglove` adds this sink to a graph spec (``roadstream run GRAPH --foxglove HOST:PORT``).
"""

from __future__ import annotations

import ipaddress
import json
import socket
import threading
import time
import weakref
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, cast

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.errors import ConfigError, GraphError
from roadstream.core.graph import GraphSpec, StageSpec
from roadstream.core.stage import Stage, StageCounters
from roadstream.io import channels
from roadstream.io.channels import CHANNEL_SCHEMAS, MAP_TOPIC, channel_spec, messages, topics_in

__all__ = ["FoxgloveCounters", "FoxgloveSink", "FoxgloveSinkParams", "parse_address", "with_foxglove"]

PLUGIN = "foxglove"
BIND_RETRY_S = 1.0
"""How long ``open`` retries a port still held by a server this process just stopped (a restart)."""


def _check_host(host: str, allow_public: bool) -> None:
    if host.lower() in ("localhost", "localhost."):
        return
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"host {host!r} is not an IP address (give 127.0.0.1, ::1 or localhost; an "
                         f"interface's address needs allow_public: true)") from None
    if not ip.is_loopback and not allow_public:
        raise ValueError(f"host {host!r} is not a loopback address: the live view serves 127.0.0.1 / ::1 "
                         f"only, unless allow_public: true (it has no authentication; docs/foxglove.md)")


@dataclass(frozen=True)
class FoxgloveSinkParams:
    host: str = field(default="127.0.0.1", metadata={
        "doc": "address to listen on: a loopback address (127.0.0.1, ::1, localhost) unless allow_public"})
    port: int = field(default=8765, metadata={"doc": "TCP port (0: any free port, read back from the stage's "
                                                     "``port``)", "min": 0, "max": 65535})
    allow_public: bool = field(default=False, metadata={
        "doc": "allow a non-loopback host: the WebSocket has no authentication, anyone who reaches it sees "
               "the stream"})
    topics: tuple[str, ...] = field(default=(), metadata={
        "doc": "the channels to advertise (default: every topic of roadstream.io.channels.CHANNEL_SCHEMAS; "
               "one whose stream is not connected stays silent)"})
    queue_batches: int = field(default=64, metadata={
        "doc": "batches waiting for the worker thread; when full the oldest is dropped and counted "
               "(queue_dropped_batches / queue_dropped_samples in the stage's status)", "min": 1,
        "max": 100_000})
    client_backlog: int = field(default=1024, metadata={
        "doc": "messages the SDK buffers per client; a slow client loses its oldest", "min": 16,
        "max": 1_000_000})
    map_segments: int = field(default=2000, metadata={
        "doc": "most recent segments drawn on /map/segments (0: no map topic)", "min": 0, "max": 100_000})
    close_timeout_s: float = field(default=2.0, metadata={
        "unit": "s", "doc": "on close, how long the worker may go on sending what is queued", "min": 0.0,
        "max": 60.0})

    def __post_init__(self) -> None:
        _check_host(self.host, self.allow_public)
        unknown = [t for t in self.topics if t not in CHANNEL_SCHEMAS]
        if unknown:
            raise ValueError(f"topics: unknown topic(s) {unknown}; known: {sorted(CHANNEL_SCHEMAS)}")


@dataclass
class FoxgloveCounters(StageCounters):
    """The base counters plus the live sink's own (the runtime's status and its Zenoh status show them)."""

    queue_dropped_batches: int = 0
    queue_dropped_samples: int = 0
    published: int = 0
    subscriptions: int = 0
    gps_omitted: int = 0
    publish_errors: int = 0


@dataclass(frozen=True)
class _Item:
    """One unit of work for the worker: a port's batch, or the map to (re)publish."""

    port: str
    batch: Batch | None = None
    map_t: int = 0
    features: tuple[dict[str, Any], ...] = ()


class _Listener:
    """The SDK's server callbacks (on its threads): count subscriptions; send the map to a new subscriber."""

    def __init__(self, sink: FoxgloveSink) -> None:
        self._sink = weakref.ref(sink)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        sink = self._sink()
        if sink is not None:
            sink._bump("subscriptions")
            if channel.topic == MAP_TOPIC:
                sink._request_map()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        sink = self._sink()
        if sink is not None:
            sink._bump("subscriptions", -1)


def _stop_server(server: Any) -> None:
    try:
        server.stop()
    except Exception:  # noqa: BLE001 - already stopped, or the SDK shut down at exit
        pass


def _wait_released(host: str, port: int, timeout_s: float) -> bool:
    """Wait until ``host:port`` can be bound again (the SDK's ``stop`` returns before its listener has
    closed), so that a closed sink has really stopped listening. False on timeout."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    deadline = time.monotonic() + timeout_s
    while True:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
                return True
            except OSError:
                if time.monotonic() >= deadline:
                    return False
        time.sleep(0.005)


class FoxgloveSink(Stage):
    """Serves every connected stream live over the Foxglove WebSocket protocol (``ws://host:port``).

    Input ports (connect any, as for the MCAP sink): ``estimate`` (-> /estimate/road, /estimate/narx,
    /estimate/pasckf ...), ``segments`` (-> /segments and /map/segments), ``suspension``, ``speed``, ``gps``,
    ``truth``. The channels of ``topics`` (default: all of them) are advertised from the start (message
    encoding ``json``, schema encoding ``jsonschema``, the package's JSON Schemas); one whose stream is not
    connected, or whose columns the estimate lacks, stays silent. Each message's timestamp is its sample
    time (the MCAP ``log_time``). A client that subscribes to /map/segments is sent the map drawn so far.

    Never blocks the graph: ``process`` queues the batch (bounded, oldest dropped and counted) and a worker
    thread encodes and publishes; nothing is encoded while no client subscribes to a port's topics. The
    status counts ``queue_dropped_batches``, ``queue_dropped_samples``, ``published`` messages, open
    ``subscriptions``, ``gps_omitted`` fixes and ``publish_errors``. ``close`` lets the worker send what is
    queued for at most ``close_timeout_s``, then unadvertises the channels and stops the server.

    The host must be a loopback address unless ``allow_public: true`` (the protocol has no authentication).
    The state is the map's segments, so a restarted sink redraws the drive so far.
    """

    Params = FoxgloveSinkParams
    inputs: ClassVar[Mapping[str, str]] = {
        "estimate": "road_estimate", "segments": "segments", "suspension": "suspension", "speed": "speed",
        "gps": "gps", "truth": "truth"}
    outputs: ClassVar[Mapping[str, str]] = {}

    # ---- lifecycle ---------------------------------------------------------------------
    def _init(self, state: Any) -> None:
        # the base class made plain StageCounters; these add the sink's own (a restart or a swap carries
        # the old stage's counters over, so every update goes through _bump)
        self.counters = FoxgloveCounters()
        self.features: deque[dict[str, Any]] = deque(maxlen=self.params.map_segments or None)
        if state is not None and self.params.map_segments:
            self.features.extend(json.loads(f) for f in state)
        self._cond = threading.Condition()
        self._queue: deque[_Item] = deque()
        self._stopping = False
        self._deadline = 0.0
        self._server: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self.advertised: list[str] = []  # the topics whose channels the server advertises
        self.delivered: dict[str, None] = {}  # the topics the streams gave so far, in order
        self._thread: threading.Thread | None = None
        self._finalizer: Any = None
        self._latest_map: _Item | None = None
        self._map_payload: tuple[tuple[dict[str, Any], ...], bytes] | None = None
        self._map_requested = False  # a subscriber's republish is queued: further requests coalesce
        self._warned_drop = False

    def _open(self) -> None:
        import foxglove

        self._context = foxglove.Context()
        for topic in self.params.topics or CHANNEL_SCHEMAS:  # before the server: see the module's docstring
            spec = channel_spec(topic)
            self._channels[topic] = foxglove.Channel(
                topic, message_encoding=spec.message_encoding, context=self._context,
                schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                       data=spec.schema_data))
        self.advertised = list(self._channels)
        deadline = time.monotonic() + BIND_RETRY_S
        while True:
            try:
                self._server = foxglove.start_server(
                    name=f"roadstream {self.context.vehicle_id}", host=self.params.host,
                    port=self.params.port, context=self._context, server_listener=cast(Any, _Listener(self)),
                    message_backlog_size=self.params.client_backlog)
                break
            except RuntimeError as exc:  # the SDK's FoxgloveError: bind failures and bad addresses
                if "in use" not in str(exc) or time.monotonic() >= deadline:
                    where = f"{self.params.host}:{self.params.port}"
                    raise RuntimeError(f"cannot serve Foxglove on {where}: {exc}") from None
                time.sleep(0.02)  # a restarted sink: the old server releases the port asynchronously
        # a sink dropped without close() (a test, an aborted build) must not leave its server listening
        self._finalizer = weakref.finalize(self, _stop_server, self._server)
        self._thread = threading.Thread(target=self._run, name=f"foxglove-{self.stage_id}", daemon=True)
        self._thread.start()
        self.log.info("stage %r: Foxglove live view on %s", self.stage_id, self.url)

    def _close(self) -> None:
        with self._cond:
            self._stopping = True
            self._deadline = time.monotonic() + self.params.close_timeout_s
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(self.params.close_timeout_s + 1.0)
        with self._cond:  # what the worker had no time for
            for item in self._queue:
                self._count_drop(item)
            self._queue.clear()
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:  # noqa: BLE001 - the SDK may already be shut down
                pass
        self._channels.clear()
        if self._finalizer is not None:
            port = self.port
            self._finalizer()  # stops the server, once
            if port and not _wait_released(self.params.host, port, BIND_RETRY_S):
                self.log.warning("stage %r: the Foxglove server on port %d was still listening %.1f s after "
                                 "stop", self.stage_id, port, BIND_RETRY_S)

    @property
    def port(self) -> int | None:
        """The port the server listens on (the chosen one when ``port: 0``); None before open."""
        return None if self._server is None else int(self._server.port)

    @property
    def url(self) -> str | None:
        """``ws://host:port`` for Foxglove's "Open connection" dialog; None before open."""
        return None if self._server is None else f"ws://{self._url_host()}:{self.port}"

    def _url_host(self) -> str:
        h = self.params.host
        return f"[{h}]" if ":" in h else h

    # ---- data path (graph thread) ------------------------------------------------------
    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        for port, batch in inputs.items():
            if not len(batch):
                continue
            self._put(_Item(port, batch))
            if port == "segments" and self.params.map_segments and self._wanted(MAP_TOPIC):
                self._add_segments(batch)
        return {}

    def _add_segments(self, batch: Batch) -> None:
        """Map features for the new segments (few: one per 100 m), and the map to publish."""
        from roadstream.fleet.geojson import segment_feature
        from roadstream.io.contract import encode

        t_last = None
        for _topic, t, data in encode("segments", batch):
            msg = json.loads(data)
            if msg["start"]["latitude"] is None or msg["end"]["latitude"] is None:
                continue  # no GPS: nothing to draw
            self.features.append(segment_feature(msg, t, self.context.vehicle_id))
            t_last = t
        if t_last is not None:
            self._put(_Item(MAP_TOPIC, map_t=t_last, features=tuple(self.features)))

    def _put(self, item: _Item) -> None:
        with self._cond:
            if len(self._queue) >= self.params.queue_batches:
                self._count_drop(self._queue.popleft())
            self._queue.append(item)
            self._cond.notify()

    def _count_drop(self, item: _Item) -> None:
        if item.port == "map-request":
            self._map_requested = False  # dropped unserved: the next subscriber may ask again
        self._bump("queue_dropped_batches")
        if item.batch is not None:
            self._bump("queue_dropped_samples", len(item.batch))
        if not self._warned_drop:
            self._warned_drop = True
            self.log.warning("stage %r: the Foxglove worker falls behind; dropping the oldest queued batches "
                             "(counted in queue_dropped_batches)", self.stage_id)

    def _snapshot(self) -> tuple[str, ...]:
        return tuple(json.dumps(f) for f in self.features)

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"port": 0}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        n = 300
        t = np.arange(n, dtype=np.int64) * 10_000_000
        x = np.arange(n) * 0.1
        road = 0.01 * np.sin(2 * np.pi * x / 7.0)
        est = Batch(t, {"elevation": road * 0.98, "sigma": np.full(n, 1e-3), "source": np.full(n, 2.0),
                        "road_class": np.full(n, 2.0), "distance": x, "pasckf_elevation": road})
        k = np.arange(n // 10)
        gps = Batch(t[::10], {"latitude": 48.0 + 1e-6 * k, "longitude": np.full(k.size, 11.0),
                              "altitude": np.zeros(k.size)})
        return {"estimate": est, "gps": gps,
                "truth": Batch(t, {"elevation": road, "distance": x, "gq_n0": np.full(n, 4e-6),
                                   "class_index": np.full(n, 2.0)})}

    # ---- worker thread -----------------------------------------------------------------
    def _bump(self, name: str, n: int = 1) -> None:
        c = self.counters
        setattr(c, name, getattr(c, name, 0) + n)

    def _request_map(self) -> None:
        """A client subscribed to the map: send it what is drawn so far (one queued request at a time, so
        that a client subscribing in a loop costs one cached send per turn of the worker)."""
        latest = self._latest_map
        if latest is not None and not self._map_requested:
            self._map_requested = True
            self._put(replace(latest, port="map-request"))

    def _wanted(self, topic: str) -> bool:
        return not self.params.topics or topic in self.params.topics

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue or (self._stopping and time.monotonic() > self._deadline):
                    return
                item = self._queue.popleft()
            try:
                self._publish(item)
            except Exception as exc:  # noqa: BLE001 - a bad batch or a closed SDK never kills the worker
                self._bump("publish_errors")
                if getattr(self.counters, "publish_errors", 0) == 1:
                    self.log.error("stage %r: publishing to Foxglove failed: %s: %s", self.stage_id,
                                   type(exc).__name__, exc)

    def _publish_map(self, item: _Item) -> None:
        """The map, encoded once per version (a subscriber's republish sends the same bytes again)."""
        self._latest_map = item
        self.delivered[MAP_TOPIC] = None
        ch = self._channels.get(MAP_TOPIC)
        if ch is None or not ch.has_sinks():
            return
        if self._map_payload is None or self._map_payload[0] is not item.features:
            from roadstream.fleet.geojson import feature_collection, foxglove_geojson

            self._map_payload = (item.features, foxglove_geojson(feature_collection(item.features)))
        ch.log(self._map_payload[1], log_time=item.map_t)
        self._bump("published")

    def _publish(self, item: _Item) -> None:
        if item.batch is None:
            if item.port == "map-request":
                self._map_requested = False
                if self._latest_map is not None:  # the newest map, which may be newer than the request
                    self._publish_map(self._latest_map)
                return
            self._publish_map(item)
            return
        port, batch = item.port, item.batch
        chans = {topic: self._channels.get(topic) for topic in topics_in(port, batch)}
        self.delivered.update(dict.fromkeys(chans))
        if not any(ch is not None and ch.has_sinks() for ch in chans.values()):
            return  # advertised, nobody listening: encode nothing
        if port == "gps":
            batch, omitted = channels.valid_fixes(batch)
            self._bump("gps_omitted", omitted)
        for topic, t, data in messages(port, batch):
            ch = chans[topic] if topic in chans else self._channels.get(topic)
            if topic not in self.delivered:
                self.delivered[topic] = None
            if ch is not None and ch.has_sinks():
                ch.log(data, log_time=t)
                self._bump("published")


# ---- wiring: ``roadstream run GRAPH --foxglove HOST:PORT`` ------------------------------------------
def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``127.0.0.1:8765``, ``[::1]:8765``, ``localhost:8765``) -> ``(host, port)``.

    >>> parse_address("127.0.0.1:8765"), parse_address("[::1]:0")
    (('127.0.0.1', 8765), ('::1', 0))
    >>> parse_address("8765")
    Traceback (most recent call last):
    ...
    roadstream.core.errors.ConfigError: --foxglove '8765': expected HOST:PORT, e.g. 127.0.0.1:8765 ...
    """
    text = str(text).strip()
    host, sep, port_s = text.rpartition(":")
    if text.startswith("["):
        host = host[1:-1] if host.endswith("]") else ""
    if not sep or not host or not port_s or len(text) > 300:
        raise ConfigError(f"--foxglove {text[:80]!r}: expected HOST:PORT, e.g. 127.0.0.1:8765 or [::1]:8765")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"--foxglove {text!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"--foxglove {text!r}: port {port} is outside 0-65535")
    return host, port


def with_foxglove(spec: GraphSpec, address: str, *, stage_id: str = "foxglove",
                  allow_public: bool = False) -> GraphSpec:
    """``spec`` with a ``foxglove`` sink on ``address`` fed the same streams as the graph's MCAP sink(s),
    advertising the topics those streams can give (``topics``: :data:`~roadstream.io.channels.PORT_TOPICS`
    of the wired ports).

    Its edges drop their oldest batch when full (``drop_oldest``, counted in the runtime's ``drops``), so
    the live view never back-pressures the graph even if the sink itself fell behind. Raises
    :class:`~roadstream.core.errors.ConfigError` for a bad address or a non-loopback host without
    ``allow_public``, and :class:`~roadstream.core.errors.GraphError` when the graph has no ``mcap_sink``
    stage or already has a stage ``stage_id``.
    """
    host, port = parse_address(address)
    try:
        _check_host(host, allow_public)
    except ValueError as exc:
        raise ConfigError(f"--foxglove {address!r}: {exc}") from None
    ids = {s.id for s in spec.stages}
    if stage_id in ids:
        raise GraphError(f"{spec.name}: --foxglove: the graph already has a stage {stage_id!r}")
    sinks = [s for s in spec.stages if s.plugin == "mcap_sink"]
    if not sinks:
        raise GraphError(f"{spec.name}: --foxglove serves the streams of the graph's mcap_sink stage, and "
                         f"the graph has none (stages: {sorted(ids)})")
    inputs: dict[str, Any] = {}
    for sink in sinks:
        for inp in sink.inputs:
            inputs.setdefault(inp.port, replace(inp, policy="drop_oldest"))  # the first MCAP sink's wins
    topics = [t for kind, ts in channels.PORT_TOPICS.items() if kind in inputs for t in ts]
    params: dict[str, Any] = {"host": host, "port": port, "topics": topics}
    if allow_public:
        params["allow_public"] = True
    added = StageSpec(id=stage_id, plugin=PLUGIN, params=params, inputs=tuple(inputs.values()))
    return replace(spec, stages=(*spec.stages, added))
