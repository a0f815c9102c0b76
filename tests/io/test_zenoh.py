"""Zenoh in and out: the codec, the raw-input source, and the sink seen from another process.

Every session is hermetic: explicit ``tcp/127.0.0.1:<free port>`` endpoints, multicast and
gossip scouting off (``roadstream.io.zenoh_session``).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from roadstream.core.batch import Batch
from roadstream.core.graph import ZenohSettings, compile_graph, parse_graph
from roadstream.core.runtime import Runtime
from roadstream.io.contract import TOPIC_SCHEMAS, encode, zenoh_key
from roadstream.io.zenoh_codec import (
    FrameError,
    RawError,
    decode_frame,
    decode_raw,
    encode_frame,
    encode_time,
    raw_columns,
)
from roadstream.io.zenoh_session import SharedSession, open_session
from roadstream.io.zenoh_session import free_loopback_port as free_port

zenoh = pytest.importorskip("zenoh")

REPO = Path(__file__).resolve().parents[2]




def wait_for(cond, timeout: float = 10.0, what: str = "condition") -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def zenoh_section(**kw) -> dict:
    return {"mode": "peer", "scouting_multicast": False, "status_period_s": 0, "control": False, **kw}


# ---- the codec ----------------------------------------------------------------------------------
def test_frame_round_trip_is_bit_identical_for_every_dtype_and_shape():
    t = np.array([0, 10_000_000, 10_000_000, 30_000_001], np.int64)
    b = Batch(t, {"f8": np.array([0.1, -0.0, np.nan, np.inf]), "f4": np.array([1, 2, 3, 4], ">f4"),
                  "i8": np.array([-(2 ** 62), 0, 1, 2 ** 62]), "u1": np.arange(4, dtype=np.uint8),
                  "b": np.array([True, False, True, False]), "m": np.arange(8.0).reshape(4, 2)},
              {"source": "test", "n": 4})
    frame = decode_frame(encode_frame(41, {"estimate": b, "empty": Batch.empty(["x"])}))
    assert frame.seq == 41 and not frame.eos and list(frame.batches) == ["estimate", "empty"]
    got = frame.batches["estimate"]
    assert got.equals(b) and got.meta == {"source": "test", "n": 4}
    for name in b.columns:
        assert got[name].dtype.kind == b[name].dtype.kind and got[name].tobytes() == \
            np.ascontiguousarray(b[name], b[name].dtype.newbyteorder("<")).tobytes()
    assert len(frame.batches["empty"]) == 0 and frame.batches["empty"].columns == ("x",)
    end = decode_frame(encode_frame(42, {}, eos=True, reason="end_of_stream"))
    assert (end.seq, end.eos, end.reason, dict(end.batches)) == (42, True, "end_of_stream", {})


@pytest.mark.parametrize("data, why", [
    (b"", "not a link frame"), (b"XXXX\0\0\0\0", "not a link frame"),
    (b"RSL1\xff\0\0\0{}", "overruns"), (b"RSL1\x02\0\0\0{]\0\0", "header is not valid"),
])
def test_malformed_frames_are_rejected_with_a_reason(data, why):
    with pytest.raises(FrameError, match=why):
        decode_frame(data)


def test_truncated_frame_is_rejected():
    good = encode_frame(0, {"out": Batch(np.arange(10), {"x": np.ones(10)})})
    with pytest.raises(FrameError, match="body ends"):
        decode_frame(good[:-16])


def test_decode_raw_messages_and_their_errors():
    t, row = decode_raw("suspension", b'{"acc_sprung": 0.5, "acc_unsprung": -1}', encode_time(10))
    assert t == 10 and row["acc_sprung"] == 0.5 and row["acc_unsprung"] == -1.0 and np.isnan(row["deflection"])
    t, row = decode_raw("suspension", b'{"acc_sprung": 0.5, "acc_unsprung": -1, "deflection": 0.01}', b"10")
    assert t == 10 and row == {"acc_sprung": 0.5, "acc_unsprung": -1.0, "deflection": 0.01}
    t, row = decode_raw("gps", json.dumps({"timestamp": {"sec": 2, "nsec": 5}, "latitude": 48.1,
                                           "longitude": 11.5}).encode(), None)
    assert t == 2_000_000_005 and row["latitude"] == 48.1 and np.isnan(row["altitude"])
    bad = [("speed", b"\x00\xffgarbage", b"1", "not JSON"), ("speed", b"[1]", b"1", "JSON list"),
           ("speed", b'{"speed": null}', b"1", "null"), ("speed", b'{"speed": NaN}', b"1", "not finite"),
           ("speed", b'{"speed": "fast"}', b"1", "not a number"), ("speed", b'{"v": 1}', b"1", "unknown fields"),
           ("speed", b'{"speed": 1}', None, "no sample time"), ("speed", b'{"speed": 1}', b"soon", "not a sample"),
           ("suspension", b'{"acc_sprung": 1}', b"1", "'acc_unsprung' is missing"),
           ("speed", b'{"speed": 1}', b"-5", "negative"), ("wheel", b"{}", b"1", "unknown raw stream")]
    for kind, payload, att, why in bad:
        with pytest.raises(RawError, match=why):
            decode_raw(kind, payload, att)


# ---- the source -----------------------------------------------------------------------------------
def raw_messages(duration_s: float = 2.0):
    """The synthetic drive as (key suffix, t_ns, JSON bytes) in time order, and its columns."""
    from roadstream.scenarios import get_scenario, simulate

    d = simulate(get_scenario("P2"), seed=5, duration_s=duration_s)
    streams = {"suspension": Batch(d.t_ns, dict(d.suspension)), "speed": Batch(d.speed_t_ns, {"speed": d.speed}),
               "gps": Batch(d.gps_t_ns, {k: d.gps[k] for k in ("latitude", "longitude", "altitude")})}
    msgs = []
    for kind, b in streams.items():
        for _topic, t, data in encode(kind, b):
            msgs.append((t, kind, data))
    msgs.sort(key=lambda m: m[0])
    return msgs, streams


def test_zenoh_source_receives_raw_streams_counts_malformed_and_ends_on_end_message(caplog):
    port = free_port()
    g = {"version": 1, "clock": "fast", "vehicle": {"id": "car7"},
         "zenoh": zenoh_section(listen=[f"tcp/127.0.0.1:{port}"]),
         "stages": [{"id": "src", "plugin": "zenoh_source", "params": {"idle_timeout_s": 20}}]
         + [{"id": f"c_{p}", "plugin": "testing.collect", "inputs": {"in": f"src.{p}"}}
            for p in ("suspension", "speed", "gps")]}
    plan = compile_graph(parse_graph(g, REPO))
    shared = SharedSession(plan.spec.zenoh)
    rt = Runtime(plan, zenoh_provider=shared)
    rt.open()
    msgs, streams = raw_messages()
    car = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        pubs = {k: car.declare_publisher(zenoh_key("car7", f"raw/{k}"),
                                         encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(
                                             TOPIC_SCHEMAS.get(f"/vehicle/{k}", "none")),
                                         congestion_control=zenoh.CongestionControl.BLOCK)
                for k in ("suspension", "speed", "gps", "end", "wheel")}
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), what="the source to subscribe")
        thread = threading.Thread(target=rt.run, daemon=True)
        with caplog.at_level(logging.WARNING, logger="roadstream.stage.src"):
            thread.start()
            bad = 0
            for i, (t, kind, data) in enumerate(msgs):
                pubs[kind].put(data, attachment=encode_time(t))
                if i % 97 == 0:  # garbage, a missing time, a NaN, an unknown key: counted, the stream goes on
                    pubs["speed"].put(b"\x00garbage", attachment=b"1")
                    pubs["suspension"].put(b'{"acc_sprung": 1.0, "acc_unsprung": 2.0}')
                    pubs["suspension"].put(b'{"acc_sprung": NaN, "acc_unsprung": 2.0}', attachment=b"5")
                    pubs["wheel"].put(b"{}", attachment=b"5")
                    bad += 3
            pubs["end"].put(b"{}")
            thread.join(20)
        assert not thread.is_alive(), "the source did not end on raw/end"
    finally:
        car.close()
        shared.close()
    src = rt.stage("src")
    assert src.stats["malformed"] == bad and src.stats["received"] == len(msgs) and src.stats["dropped"] == 0
    assert src.stats["unknown_key"] == bad // 3
    text = caplog.text
    assert "roadstream/@v1/vehicle/car7/raw/speed" in text and "not JSON" in text
    assert "no sample time" in text and "not finite" in text and "raw/wheel" in text
    for port_name, sent in streams.items():
        got = Batch.concat(rt.stage(f"c_{port_name}").batches)
        assert np.array_equal(got.t_ns, sent.t_ns), port_name
        assert got.columns == raw_columns(port_name)
        for c in sent.columns:
            assert np.array_equal(got[c], sent[c]), (port_name, c)  # JSON floats round-trip exactly
    assert rt.summary().reason == "end_of_stream"


def test_zenoh_source_idle_timeout_ends_the_stream():
    from roadstream.core.stage import StageContext
    from roadstream.stages.zenoh_source import ZenohSource

    port = free_port()
    shared = SharedSession(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    now = [100.0]
    src = ZenohSource({"idle_timeout_s": 2.0}, context=StageContext(stage_id="src", zenoh_provider=shared))
    src.monotonic = lambda: now[0]
    try:
        src.open()
        assert src.poll() == {}
        now[0] += 1.5
        assert src.poll() == {}
        now[0] += 1.0
        assert src.poll() is None and src.poll() is None
    finally:
        src.close()
        src.close()
        shared.close()


# ---- the sink, seen from another process ------------------------------------------------------------
CLIENT = textwrap.dedent('''
    """A consumer in its own process: subscribe to a vehicle and record every message, or query it."""
    import json, sys, threading, time
    import zenoh

    mode, port, vehicle, out = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    base = f"roadstream/@v1/vehicle/{vehicle}"
    with zenoh.open(conf) as session:
        if mode == "query":  # the late joiner: who is alive, and what is the picture now
            tokens = [str(r.ok.key_expr) for r in session.liveliness().get(f"{base}/alive", timeout=5) if r.ok]
            replies = [r.ok for r in session.get(f"{base}/state", timeout=5) if r.ok]
            with open(out, "w") as fh:
                json.dump({"tokens": tokens, "encoding": [str(r.encoding) for r in replies],
                           "state": [json.loads(r.payload.to_string()) for r in replies]}, fh)
            sys.exit(0)
        gone = threading.Event()
        rows = []
        def on_sample(s):
            rows.append({"key": str(s.key_expr), "encoding": str(s.encoding),
                         "t": s.attachment.to_string() if s.attachment is not None else None,
                         "payload": s.payload.to_string()})
        def on_alive(s):
            if s.kind == zenoh.SampleKind.DELETE:
                gone.set()
        sub = session.declare_subscriber(f"{base}/**", on_sample)
        alive = session.liveliness().declare_subscriber(f"{base}/alive", on_alive)
        print("READY", flush=True)
        gone.wait(60)  # the vehicle's token goes away when its graph ends
        time.sleep(0.5)
        with open(out, "w") as fh:
            json.dump(rows, fh)
''')


def mcap_by_topic(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, m.data))
    return out


def test_sink_reaches_a_subscriber_in_another_process_and_a_late_joiner_gets_the_state(tmp_path):
    port = free_port()
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    g = {"version": 1, "clock": "fast", "vehicle": {"id": "car9"},
         "zenoh": zenoh_section(listen=[f"tcp/127.0.0.1:{port}"]),
         "stages": [
             {"id": "sim", "plugin": "synthetic", "params": {"scenario": "P2", "seed": 2, "duration_s": 25.0}},
             {"id": "resample", "plugin": "resampler",
              "inputs": {"suspension": "sim.suspension", "speed": "sim.speed", "gps": "sim.gps"}},
             {"id": "seg", "plugin": "segments", "params": {"elevation_column": "deflection", "uncertainty_draws": 0},
              "inputs": {"in": "resample.out"}},
             # a stand-in estimate (the truth elevation) until the estimator stages land
             {"id": "est", "plugin": "passthrough", "inputs": {"in": "sim.truth"}},
             # keeps the graph running after the drive, so a late joiner can ask; raw/end stops it
             {"id": "keepalive", "plugin": "zenoh_source"},
             # two Zenoh sinks: the vehicle still has one token and one state queryable
             {"id": "zen_est", "plugin": "zenoh_sink", "params": {"wait_for_subscriber_s": 10.0, "recent_segments": 2},
              "inputs": {"estimate": "est.out", "segments": "seg.out"}},
             {"id": "zen_raw", "plugin": "zenoh_sink", "params": {"wait_for_subscriber_s": 10.0},
              "inputs": {"suspension": "sim.suspension", "speed": "sim.speed", "gps": "sim.gps"}},
             {"id": "rec", "plugin": "mcap_sink", "params": {"path": str(tmp_path / "graph.mcap")},
              "inputs": {"estimate": "est.out", "segments": "seg.out", "suspension": "sim.suspension",
                         "speed": "sim.speed", "gps": "sim.gps"}},
         ]}
    plan = compile_graph(parse_graph(g, REPO))
    shared = SharedSession(plan.spec.zenoh)
    rt = Runtime(plan, zenoh_provider=shared)
    rt.open()
    env = {**os.environ, "PYTHONPATH": ""}
    sub = subprocess.Popen([sys.executable, str(script), "sub", str(port), "car9", str(tmp_path / "sub.json")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    thread = threading.Thread(target=rt.run, daemon=True)
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "READY", \
            sub.stderr.read() if sub.stderr else ""
        thread.start()
        sim = rt.stage("sim")
        wait_for(lambda: sim.t_next > sim._t_end and not any(e.queue for e in rt.edges.values()), 30,
                 "the drive to be published")
        late = subprocess.run([sys.executable, str(script), "query", str(port), "car9", str(tmp_path / "late.json")],
                              capture_output=True, text=True, timeout=30, env=env)
        assert late.returncode == 0, late.stderr
        with zenoh.open(_client_conf(port)) as car:
            car.put(zenoh_key("car9", "raw/end"), b"{}")
            thread.join(30)
        assert not thread.is_alive()
        sub.wait(30)
        assert sub.returncode == 0, sub.stderr.read() if sub.stderr else ""
    finally:
        if sub.poll() is None:
            sub.kill()
        rt.stop()
        thread.join(5)
        shared.close()
    assert rt.summary().ok

    produced = mcap_by_topic(tmp_path / "graph.mcap")
    assert set(produced) == {"/estimate/road", "/segments", "/vehicle/suspension", "/vehicle/speed", "/vehicle/gps"}
    received: dict[str, list[tuple[int, bytes]]] = {}
    prefix = zenoh_key("car9", "")
    for row in json.loads((tmp_path / "sub.json").read_text()):
        topic = "/" + row["key"][len(prefix):]
        if topic not in TOPIC_SCHEMAS:
            continue  # status, state replies and other keys
        assert row["encoding"] == f"application/json;{TOPIC_SCHEMAS[topic]}", row
        received.setdefault(topic, []).append((int(row["t"]), row["payload"].encode()))
    assert set(received) == set(produced)
    for topic, msgs in produced.items():
        assert len(received[topic]) == len(msgs), topic
        assert received[topic] == msgs, topic  # same order, same sample times, same bytes
    assert len(produced["/segments"]) >= 2
    sinks = rt.stage("zen_est"), rt.stage("zen_raw")
    assert sum(s.published for s in sinks) == sum(len(m) for m in produced.values())

    late_joiner = json.loads((tmp_path / "late.json").read_text())
    assert late_joiner["tokens"] == [zenoh_key("car9", "alive")]  # one token for the graph's two sinks
    assert len(late_joiner["state"]) == 1 and late_joiner["encoding"] == ["application/json;roadstream.VehicleState"]
    state = late_joiner["state"][0]
    assert state["vehicle_id"] == "car9"
    for topic in ("/estimate/road", "/vehicle/suspension", "/vehicle/speed", "/vehicle/gps"):
        t, data = produced[topic][-1]  # the drive was over: the latest is the last message
        assert state["latest"][topic] == {"log_time": t, "message": json.loads(data)}, topic
    # the last (short) segment is cut only at end of stream, after the query
    segs = [{"log_time": t, "message": json.loads(d)} for t, d in produced["/segments"][:-1]]
    assert state["recent_segments"] == segs[-2:] and state["latest"]["/segments"] == segs[-1]


def _client_conf(port: int):
    from roadstream.io.zenoh_session import make_config

    return make_config(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
