"""The Foxglove live sink (roadstream/stages/foxglove_sink.py) and its channels (roadstream/io/channels.py).

A real WebSocket client (``websockets``) talks to the sink's server on a free loopback port: the
channels it advertises, their schemas, subscribing, and the decoded messages. Also: a graph with the
sink and no client runs as fast as without it; a client that stops reading stalls nothing; the
parameters refuse a public host and unknown topics; ``with_foxglove`` wires the MCAP sink's streams;
the layout in docs/foxglove/ references only topics and fields the graph publishes.
"""

from __future__ import annotations

import asyncio
import dataclasses
import doctest
import json
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from graph_helpers import REPO, write_live_graph

from roadstream.core.batch import Batch
from roadstream.core.errors import ConfigError, GraphError, ParamError
from roadstream.core.graph import compile_graph, load_graph
from roadstream.core.runtime import Runtime
from roadstream.core.stage import StageContext
from roadstream.io import channels
from roadstream.io.contract import encode
from roadstream.io.schemas import load_schema, schema_bytes, validator
from roadstream.kernels.segments import SEGMENT_COLUMNS
from roadstream.stages import foxglove_sink
from roadstream.stages.foxglove_sink import FoxgloveCounters, FoxgloveSink, parse_address, with_foxglove

pytest.importorskip("foxglove")
websockets_client = pytest.importorskip("websockets.asyncio.client")

LAYOUT = REPO / "docs" / "foxglove" / "roadstream-layout.json"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's name first, the legacy one after
TIMEOUT_S = 20.0


# ---- a minimal Foxglove WebSocket client ----------------------------------------------------------
class Client:
    """Connects, collects advertised channels, subscribes by topic, decodes message-data frames."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.ws: Any = None
        self.server_info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}
        self.subs: dict[int, str] = {}

    async def __aenter__(self) -> Client:
        self.ws = await websockets_client.connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS,
                                                  open_timeout=5, max_size=1 << 24)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.ws.close()

    def _on_text(self, text: str) -> None:
        msg = json.loads(text)
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    async def wait_channels(self, topics: set[str], deadline: float) -> None:
        while not topics <= set(self.channels):
            self._on_text(await asyncio.wait_for(self.ws.recv(), max(0.01, deadline - time.monotonic())))

    async def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def messages(self, n: int, deadline: float) -> list[tuple[str, int, dict[str, Any]]]:
        """The next ``n`` message-data frames: (topic, timestamp ns, decoded JSON payload)."""
        out: list[tuple[str, int, dict[str, Any]]] = []
        while len(out) < n:
            frame = await asyncio.wait_for(self.ws.recv(), max(0.01, deadline - time.monotonic()))
            if isinstance(frame, str):
                self._on_text(frame)
                continue
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
            sid, t = struct.unpack_from("<IQ", frame, 1)
            out.append((self.subs[sid], t, json.loads(frame[13:])))
        return out


def run_async(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S + 5))


def fx_stage(rt: Runtime, sid: str = "foxglove") -> FoxgloveSink | None:
    st = rt.stages.get(sid)
    assert st is None or isinstance(st, FoxgloveSink)
    return st


def fx_counters(sink: FoxgloveSink) -> FoxgloveCounters:
    assert isinstance(sink.counters, FoxgloveCounters)
    return sink.counters


def wait_for_port(rt: Runtime) -> int:
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        st = fx_stage(rt)
        if st is not None and st.port:
            return int(st.port)
        time.sleep(0.01)
    raise AssertionError("the foxglove sink did not open")


def refused(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
    except OSError:
        return True
    return False


def live_spec(tmp_path: Path, duration_s: float, clock: str) -> Any:
    g = write_live_graph(tmp_path, duration_s, tmp_path / "drive.mcap")
    text = yaml.safe_load(g.read_text())
    text["clock"] = clock
    g.write_text(yaml.safe_dump(text, sort_keys=False))
    return with_foxglove(load_graph(g), "127.0.0.1:0")


def open_sink(**params: Any) -> FoxgloveSink:
    sink = FoxgloveSink({"port": 0, **params}, context=StageContext(stage_id="fx", vehicle_id="car1"))
    sink.open()
    return sink


def segments_batch(iri: list[float]) -> Batch:
    n = len(iri)
    cols = {c: np.full(n, np.nan) for c in SEGMENT_COLUMNS}
    k = np.arange(n, dtype=float)
    cols.update(start_distance=100 * k, end_distance=100 * (k + 1), iri=np.array(iri),
                class_index=np.full(n, 1.0), gq_n0=np.full(n, 3e-6), speed_mean=np.full(n, 12.0),
                start_lat=48.0 + 1e-3 * k, start_lon=np.full(n, 11.0), end_lat=48.0 + 1e-3 * (k + 1),
                end_lon=np.full(n, 11.0), samples=np.full(n, 800.0), confidence=np.full(n, 0.9),
                flags=np.zeros(n), iri_sigma=np.full(n, 0.1))
    return Batch(np.arange(1, n + 1, dtype=np.int64) * 8_000_000_000, cols)


# ---- the fast graph without a client (shared by two tests) ------------------------------------------
@pytest.fixture(scope="module")
def fast_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("fx_fast")
    rt = Runtime(compile_graph(live_spec(tmp, 20.0, "fast")))
    t0 = time.perf_counter()
    summary = rt.run()
    wall = time.perf_counter() - t0
    st = fx_stage(rt)
    assert st is not None
    return {"summary": summary, "wall_s": wall, "advertised": list(st.advertised),
            "delivered": list(st.delivered), "port": st.port, "status": summary.stages}


def test_no_client_does_not_stall_the_stream(fast_run: dict[str, Any]) -> None:
    s = fast_run["summary"]
    assert s.ok and s.reason == "end_of_stream", s.format()
    fx, rec = s.stages["foxglove"], s.stages["record"]
    assert fx["samples_in"] == rec["samples_in"] > 5000  # every sample reached the live sink too
    assert fx["drops"] == 0 and fx["queue_depth"] == 0
    assert fx["published"] == 0  # nobody subscribed: nothing encoded or sent
    assert {"queue_dropped_batches", "queue_dropped_samples", "subscriptions", "publish_errors"} <= set(fx)
    assert fx["publish_errors"] == 0
    assert refused(fast_run["port"])  # closed with the graph


def test_layout_references_only_published_topics_and_fields(fast_run: dict[str, Any]) -> None:
    layout = json.loads(LAYOUT.read_text())
    configs = layout["configById"]

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(configs)  # every panel placed, none dangling
    kinds = {pid.split("!")[0] for pid in configs}
    assert {"Plot", "map"} <= kinds and kinds & {"StateTransitions", "Plot"}
    published = set(fast_run["delivered"])  # the topics the graph's streams gave, not just advertised
    assert published <= set(fast_run["advertised"])
    refs: list[tuple[str, str | None]] = []
    for pid, cfg in configs.items():
        for p in cfg.get("paths", []):
            topic, _, path = p["value"].partition(".")
            refs.append((topic, path))
        if pid.startswith("map!"):
            refs += [(cfg["followTopic"], None)] + [(t, None) for t in cfg.get("topicColors", {})]
    assert refs
    for topic, path in refs:
        assert topic in published, f"layout references {topic}, the graph publishes {sorted(published)}"
        if path:
            props = load_schema(channels.channel_spec(topic).schema_name)["properties"]
            assert path.split(".")[0] in props, f"{topic}.{path}: no such field in its schema"
    # the Map panel draws every LocationFix and GeoJSON topic: the vehicle and the IRI-coloured segments
    assert {"/vehicle/gps", channels.MAP_TOPIC} <= published
    assert {"/estimate/road", "/truth/road", "/estimate/pasckf", "/segments"} <= published


# ---- a client on a live graph ------------------------------------------------------------------------
def test_client_receives_estimate_road_from_a_live_graph(tmp_path: Path) -> None:
    rt = Runtime(compile_graph(live_spec(tmp_path, 8.0, "realtime")), warmup=False)
    thread = threading.Thread(target=rt.run, daemon=True)
    thread.start()
    try:
        port = wait_for_port(rt)

        async def session() -> tuple[Client, list[tuple[str, int, dict[str, Any]]]]:
            deadline = time.monotonic() + TIMEOUT_S
            async with Client(port) as c:
                assert c.ws.subprotocol == "foxglove.sdk.v1"
                await c.wait_channels({"/estimate/road", "/truth/road"}, deadline)
                await c.subscribe(["/estimate/road"])
                return c, await c.messages(30, deadline)

        client, got = run_async(session())
    finally:
        rt.stop()
        thread.join(TIMEOUT_S)
    assert not thread.is_alive()
    ch = client.channels["/estimate/road"]
    assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == ("json", "roadstream.RoadEstimate",
                                                                         "jsonschema")
    assert json.loads(ch["schema"]) == json.loads(schema_bytes("roadstream.RoadEstimate"))
    assert client.channels["/truth/road"]["schemaName"] == "roadstream.TruthRoad"
    check = validator("roadstream.RoadEstimate")
    assert {topic for topic, _t, _m in got} == {"/estimate/road"}
    for _topic, _t, msg in got:
        check.validate(msg)
        assert set(msg) == {"elevation", "sigma", "source", "road_class", "distance"}
    times = [t for _topic, t, _m in got]
    dist = [m["distance"] for _topic, _t, m in got]
    assert times == sorted(times) and len(set(times)) == len(times)  # sample times, one per message
    assert np.all(np.diff(times) % 10_000_000 == 0)  # the 100 Hz sample grid
    assert dist == sorted(dist) and dist[-1] > dist[0]
    fx = rt.status()["stages"]["foxglove"]
    assert fx["published"] >= 30 and fx["publish_errors"] == 0
    assert refused(port)


# ---- the sink on its own -------------------------------------------------------------------------------
def test_map_segments_coloured_by_iri_and_sent_to_a_late_subscriber() -> None:
    from roadstream.fleet.geojson import iri_color

    sink = open_sink()
    try:
        iri = [1.0, 5.0, 12.0]
        sink.process({"segments": segments_batch(iri)})  # published before anyone listens

        async def session() -> tuple[Client, list[tuple[str, int, dict[str, Any]]]]:
            deadline = time.monotonic() + TIMEOUT_S
            async with Client(sink.port or 0) as c:
                await c.wait_channels({"/segments", channels.MAP_TOPIC}, deadline)
                await c.subscribe([channels.MAP_TOPIC])
                return c, await c.messages(1, deadline)  # the map so far, sent on subscribe

        client, got = run_async(session())
    finally:
        sink.close()
    assert client.channels[channels.MAP_TOPIC]["schemaName"] == "foxglove.GeoJSON"
    (topic, t, msg), = got
    assert topic == channels.MAP_TOPIC and t == int(segments_batch(iri).t_ns[-1])
    fc = json.loads(msg["geojson"])
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 3
    assert [f["properties"]["style"]["color"] for f in fc["features"]] == [iri_color(v) for v in iri]
    assert len({iri_color(v) for v in iri}) == 3
    assert [f["geometry"]["coordinates"][0] for f in fc["features"]] == [[11.0, 48.0], [11.0, 48.001],
                                                                         [11.0, 48.002]]


def test_a_client_that_stops_reading_stalls_nothing() -> None:
    sink = open_sink(queue_batches=4, client_backlog=16, close_timeout_s=0.5)
    n = 2000
    t = np.arange(n, dtype=np.int64) * 10_000_000
    est = Batch(t, {"elevation": np.zeros(n), "sigma": np.ones(n), "source": np.full(n, 2.0),
                    "road_class": np.ones(n), "distance": np.arange(n) * 0.1})
    loop = asyncio.new_event_loop()
    try:
        sink.process({"estimate": est.slice(0, 1)})
        c = Client(sink.port or 0)
        loop.run_until_complete(c.__aenter__())
        deadline = time.monotonic() + TIMEOUT_S
        loop.run_until_complete(c.wait_channels({"/estimate/road"}, deadline))
        loop.run_until_complete(c.subscribe(["/estimate/road"]))
        while not fx_counters(sink).subscriptions and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fx_counters(sink).subscriptions == 1
        # the client now reads nothing while the graph pushes 200 batches of 2000 rows as fast as it can
        worst = 0.0
        for k in range(200):
            b = Batch(est.t_ns + k * n * 10_000_000, est.data)
            t0 = time.perf_counter()
            sink.process({"estimate": b})
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 0.05, f"process() waited {worst:.3f} s"
        t0 = time.perf_counter()
        sink.close()
        assert time.perf_counter() - t0 < 0.5 + 1.5
    finally:
        sink.close()
        loop.close()
    c_ = fx_counters(sink)
    assert c_.queue_dropped_batches > 0 and c_.queue_dropped_samples == c_.queue_dropped_batches * n
    assert c_.published > 0 and c_.publish_errors == 0
    assert sink.counters.as_dict()["queue_dropped_batches"] == c_.queue_dropped_batches  # in the status


def test_topics_param_limits_what_is_advertised() -> None:
    sink = open_sink(topics=["/estimate/road", "/segments"])
    try:
        async def session() -> Client:
            async with Client(sink.port or 0) as c:
                await c.wait_channels({"/estimate/road", "/segments"}, time.monotonic() + TIMEOUT_S)
                return c

        client = run_async(session())
        ex = FoxgloveSink.example_input()
        sink.process({"estimate": ex["estimate"], "truth": ex["truth"], "segments": segments_batch([1.0])})
        deadline = time.monotonic() + 5
        while len(sink.delivered) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        sink.close()
    assert sorted(client.channels) == sorted(sink.advertised) == ["/estimate/road", "/segments"]
    # what the streams gave, advertised or not (no /map/segments: left out of topics, so not drawn)
    assert list(sink.delivered) == ["/estimate/road", "/estimate/pasckf", "/truth/road", "/segments"]


def test_restart_on_the_same_port_rebinds() -> None:
    a = open_sink()
    port = a.port
    a.close()
    b = FoxgloveSink({"port": port}, context=StageContext(stage_id="fx2"))
    b.open()  # the stopped server releases the port asynchronously: open retries briefly
    try:
        assert b.port == port
    finally:
        b.close()
    assert port is not None and refused(port)


# ---- params and wiring ---------------------------------------------------------------------------------
@pytest.mark.parametrize("params, needle", [
    ({"host": "0.0.0.0"}, "not a loopback address"),
    ({"host": "192.0.2.1"}, "not a loopback address"),
    ({"host": "example.com", "allow_public": True}, "not an IP address"),
    ({"topics": ["/estimate/road", "/nope"]}, "'/nope'"),
    ({"port": 70000}, "port"),
])
def test_params_refuse_bad_values(params: dict[str, Any], needle: str) -> None:
    with pytest.raises(ParamError, match="stage 'fx'") as err:
        FoxgloveSink(params, context=StageContext(stage_id="fx"))
    assert needle in str(err.value)


def test_public_host_needs_allow_public() -> None:
    s = FoxgloveSink({"host": "0.0.0.0", "allow_public": True}, context=StageContext(stage_id="fx"))
    assert s.params.host == "0.0.0.0"  # accepted (not opened: no test binds a public address)
    for host in ("127.0.0.1", "127.8.9.1", "::1", "localhost"):
        assert FoxgloveSink({"host": host}).params.host == host


def test_with_foxglove_wires_the_mcap_sinks_streams(tmp_path: Path) -> None:
    spec = load_graph(write_live_graph(tmp_path, 5.0, tmp_path / "d.mcap"))
    out = with_foxglove(spec, "[::1]:9876")
    assert out.stages[:-1] == spec.stages  # the graph unchanged, one stage added
    fx, rec = out.stage("foxglove"), spec.stage("record")
    assert fx.plugin == "foxglove" and (fx.params["host"], fx.params["port"]) == ("::1", 9876)
    ports = ("estimate", "segments", "suspension", "speed", "gps", "truth")  # the record stage's, in order
    assert fx.params["topics"] == [t for port in ports for t in channels.PORT_TOPICS[port]]
    wiring = [(i.port, i.stage, i.src_port) for i in fx.inputs]
    assert wiring == [(i.port, i.stage, i.src_port) for i in rec.inputs] and len(wiring) == 6
    assert {i.policy for i in fx.inputs} == {"drop_oldest"}
    compile_graph(out)  # valid: the plugin resolves, the ports type-check
    with pytest.raises(ConfigError, match="not a loopback"):
        with_foxglove(spec, "10.1.2.3:8765")
    assert with_foxglove(spec, "0.0.0.0:8765", allow_public=True).stage("foxglove").params["allow_public"]
    with pytest.raises(GraphError, match="already has a stage 'foxglove'"):
        with_foxglove(out, "127.0.0.1:8765")
    no_mcap = dataclasses.replace(spec, stages=tuple(s for s in spec.stages if s.plugin != "mcap_sink"))
    with pytest.raises(GraphError, match="has none"):
        with_foxglove(no_mcap, "127.0.0.1:8765")


@pytest.mark.parametrize("text", ["8765", "127.0.0.1:", ":8765", "127.0.0.1:http", "127.0.0.1:99999",
                                  "[::1:8765", "x" * 400 + ":1"])
def test_parse_address_refuses_malformed(text: str) -> None:
    with pytest.raises(ConfigError, match="--foxglove"):
        parse_address(text)


# ---- the shared channel table --------------------------------------------------------------------------
def test_port_topics_cover_what_the_contract_encodes() -> None:
    n = 80
    t = np.arange(n, dtype=np.int64) * 10_000_000
    full_estimate = {c: np.ones(n) for c in (
        "elevation", "sigma", "source", "road_class", "distance", "narx_elevation", "narx_class",
        "pasckf_elevation", "pasckf_sigma", "eta", "converged", "gamma", "sckf_elevation", "sckf_sigma",
        "smoother_elevation", "smoother_sigma", "id_event")}
    batches = {"estimate": Batch(t, full_estimate), "segments": segments_batch([2.0, 3.0]),
               **{k: v for k, v in FoxgloveSink.example_input().items() if k != "estimate"},
               "suspension": Batch(t, {"acc_sprung": np.ones(n), "acc_unsprung": np.ones(n)}),
               "speed": Batch(t, {"speed": np.ones(n)})}
    assert set(batches) == set(channels.PORT_TOPICS) == set(FoxgloveSink.inputs)
    for port, batch in batches.items():
        topics = {topic for topic, _t, _m in encode(port, batch)}
        assert topics and topics <= set(channels.PORT_TOPICS[port]), port
        assert set(channels.topics_in(port, batch)) <= topics
        # the sink's path (column by column where it can) gives the contract's bytes, in order
        assert list(channels.messages(port, batch)) == list(encode(port, batch))
    for topic in channels.CHANNEL_SCHEMAS:
        spec = channels.channel_spec(topic)
        assert json.loads(spec.schema_data)["title"] == spec.schema_name
    with pytest.raises(ValueError, match="unknown topic '/nope'"):
        channels.channel_spec("/nope")


def test_module_doctests() -> None:
    for mod in (channels, foxglove_sink):
        assert doctest.testmod(mod, optionflags=doctest.ELLIPSIS).failed == 0
