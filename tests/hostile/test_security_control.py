"""Issue 13: the control queryable. Off by default; on, it answers only peers with a certificate from
the run's CA whose common name the ACL lets query it; every request is size-, rate-, path- and
plugin-checked, and a reply never carries what a stage read from a file."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import pytest
import yaml

from hostile import evil_plugin, query_json, wait_until, write_acl
from roadstream.control.server import ControlPolicy, ControlServer, control_key
from roadstream.core.errors import ConfigError
from roadstream.core.graph import ZenohSettings, compile_graph, parse_graph
from roadstream.core.runtime import Runtime

REPO = Path(__file__).resolve().parents[2]


def endless(tmp_path: Path, record: Path | None = None) -> dict:
    """counter (endless) -> iir -> collect [, mcap_sink at ``record``]."""
    stages = [{"id": "src", "plugin": "testing.counter", "params": {"n": 0, "batch": 10}},
              {"id": "mid", "plugin": "testing.iir", "params": {"alpha": 0.1}, "inputs": {"in": "src.out"}},
              {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "mid.out"}}]
    if record is not None:
        stages.append({"id": "record", "plugin": "mcap_sink", "params": {"path": str(record)},
                       "inputs": {"estimate": "src.out"}})
    return {"version": 1, "clock": "realtime", "vehicle": {"id": "car1"}, "stages": stages}


class Running:
    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        self.thread = threading.Thread(target=rt.run, daemon=True)
        self.thread.start()
        assert wait_until(lambda: rt.running and rt.status()["stages"]["sink"].get("samples_in", 0) > 0, 10)

    def stop(self) -> None:
        self.rt.stop()
        self.thread.join(10)


@pytest.fixture
def running(tmp_path):
    runs: list[Running] = []

    def start(g: dict) -> Runtime:
        rt = Runtime(compile_graph(parse_graph(g, tmp_path)), warmup=False)
        runs.append(Running(rt))
        return rt
    yield start
    for r in runs:
        r.stop()


def server(rt: Runtime, **policy) -> ControlServer:
    return ControlServer(rt, session=None, policy=ControlPolicy(require_auth=False, **policy))


# ---- off by default, and never without mTLS + ACL ------------------------------------------------
def test_control_is_off_by_default_in_code_and_in_the_shipped_graphs():
    assert ZenohSettings().control is False
    spec = parse_graph({"version": 1, "zenoh": {"mode": "peer"}, "stages": [
        {"id": "src", "plugin": "testing.counter"}]})
    assert spec.zenoh is not None and spec.zenoh.control is False
    for path in sorted((REPO / "config").glob("*.yaml")):
        z = (yaml.safe_load(path.read_text()) or {}).get("zenoh")
        if isinstance(z, dict):
            assert z.get("control", False) is False, f"{path.name} turns the control queryable on"


def test_control_refuses_to_start_on_a_plaintext_session(tmp_path):
    from roadstream.io.zenoh_session import free_loopback_port, security_problems

    settings = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_loopback_port()}",))
    problems = security_problems(settings)
    assert any("tls" in p for p in problems) and any("access control" in p for p in problems)
    rt = Runtime(compile_graph(parse_graph(endless(tmp_path), tmp_path)), warmup=False)
    with pytest.raises(ConfigError, match="mutual TLS"):
        ControlServer(rt, session=object(), settings=settings).start()
    with pytest.raises(ConfigError, match="mutual TLS"):
        ControlServer(rt, session=object()).start()  # settings unknown: refused too


def test_run_with_control_on_a_plaintext_graph_exits_2_before_opening_anything(tmp_path):
    from roadstream.cli.commands import cmd_run
    from roadstream.io.zenoh_session import free_loopback_port

    out = tmp_path / "never.mcap"
    g = endless(tmp_path, record=out)
    g["zenoh"] = {"mode": "peer", "listen": [f"tcp/127.0.0.1:{free_loopback_port()}"], "control": True}
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(g))
    err = io.StringIO()
    assert cmd_run(path, out=err, status=False, duration=0.2) == 2
    assert "needs mutual TLS and access control" in err.getvalue() and not out.exists()


def test_only_the_operator_certificate_gets_an_answer(tmp_path, pki, rogue_pki):
    """Vehicle with mTLS + vehicle ACL: operator is served; a valid certificate with another CN (intruder),
    the operator's name on another CA's certificate, and a plaintext peer get nothing."""
    from roadstream.io.zenoh_session import SharedSession, free_loopback_port, open_session, vehicle_acl

    acl = write_acl(tmp_path / "acl.json5", vehicle_acl("car1", operators=["operator"]))
    port = free_loopback_port()
    ep = f"tls/127.0.0.1:{port}"
    shared = SharedSession(pki.settings("car1", listen=(ep,), acl=acl))
    rt = Runtime(compile_graph(parse_graph(endless(tmp_path), tmp_path)), zenoh_provider=shared, warmup=False)
    ctl = ControlServer(rt, shared(), settings=shared.settings).start()
    run = Running(rt)
    sessions = []
    try:
        op = open_session(pki.settings("operator", connect=(ep,)))
        intruder = open_session(pki.settings("intruder", connect=(ep,)))
        sessions += [op, intruder]
        key = control_key("car1")
        assert wait_until(lambda: query_json(op, key, {"status": True}, timeout=1) is not None, 10)
        reply = query_json(op, key, {"stage": "mid", "params": {"alpha": 0.3}})
        assert reply is not None and reply["ok"], reply
        assert list(intruder.info.peers_zid()), "the intruder's certificate is valid: it connects"
        assert query_json(intruder, key, {"stage": "mid", "params": {"alpha": 0.9}}, timeout=2) is None  # the ACL
        assert query_json(intruder, key, {"status": True}, timeout=1) is None
        try:
            rogue = open_session(rogue_pki.settings("operator", connect=(ep,)))
            sessions.append(rogue)
            assert not list(rogue.info.peers_zid())  # another CA: no link at all
            assert query_json(rogue, key, {"stage": "mid", "params": {"alpha": 0.9}}, timeout=2) is None
        except Exception:  # noqa: BLE001 - refusing the handshake outright is as good
            pass
        try:
            plain = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
            sessions.append(plain)
            assert not list(plain.info.peers_zid())  # TLS only: a plaintext peer gets no link
            assert query_json(plain, key, {"stage": "mid", "params": {"alpha": 0.9}}, timeout=2) is None
        except Exception:  # noqa: BLE001
            pass
    finally:
        run.stop()
        for s in sessions:
            s.close()
        ctl.stop()
        shared.close()
    assert rt.stage("mid").params.alpha == 0.3
    assert ctl.stats()["accepted"] >= 2


# ---- what an authorised request may still not do ---------------------------------------------
def test_another_certificate_cannot_declare_in_the_vehicles_session(tmp_path, pki):
    """Vehicle ACL declarations: a peer with a valid certificate but another name declares a queryable on the
    vehicle's control key and a subscriber to its output; the operator's query is answered by the vehicle
    alone, and the intruder's subscriber receives nothing the vehicle publishes."""
    from roadstream.io.zenoh_session import SharedSession, free_loopback_port, open_session, vehicle_acl

    section = vehicle_acl("car1", operators=["operator"])
    rules = {r["id"]: r for r in section["rules"]}
    everyone = next(p for p in section["policies"] if p["subjects"] == ["authenticated"])
    for rid in everyone["rules"]:  # any certificate of the CA: it may declare nothing in the vehicle's session
        assert "ingress" not in rules[rid]["flows"] or not any(m.startswith(("declare", "liveliness_token"))
                                                                 for m in rules[rid]["messages"]), rid
    acl = write_acl(tmp_path / "acl.json5", section)
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    shared = SharedSession(pki.settings("car1", listen=(ep,), acl=acl))
    rt = Runtime(compile_graph(parse_graph(endless(tmp_path), tmp_path)), zenoh_provider=shared, warmup=False)
    ctl = ControlServer(rt, shared(), settings=shared.settings).start()
    run = Running(rt)
    got: list[str] = []
    sessions = []
    try:
        op = open_session(pki.settings("operator", connect=(ep,)))
        intruder = open_session(pki.settings("intruder", connect=(ep,)))
        sessions += [op, intruder]
        key = control_key("car1")
        fake = intruder.declare_queryable(key, lambda q: q.reply(key, json.dumps({"ok": True, "fake": True})))
        sub = intruder.declare_subscriber("roadstream/@v1/vehicle/car1/**", lambda smp: got.append(str(smp.key_expr)))
        assert wait_until(lambda: query_json(op, key, {"status": True}, timeout=1) is not None, 10)
        time.sleep(0.5)
        replies = [json.loads(r.ok.payload.to_string()) for r in op.get(key, payload=json.dumps({"status": True}),
                                                                      timeout=2) if r.ok is not None]
        assert replies and not any(r.get("fake") for r in replies), replies
        shared().put("roadstream/@v1/vehicle/car1/segments", b"{}")
        time.sleep(0.5)
        assert got == []
        fake.undeclare()
        sub.undeclare()
    finally:
        run.stop()
        for s_ in sessions:
            s_.close()
        ctl.stop()
        shared.close()


def test_a_sink_cannot_be_pointed_at_another_file(tmp_path, running):
    victim = tmp_path / "victim.mcap"
    victim.write_bytes(b"precious")
    rt = running(endless(tmp_path, record=tmp_path / "run" / "out.mcap"))
    ctl = server(rt)
    r = ctl.handle({"stage": "record", "params": {"path": str(victim)}})
    assert not r["ok"] and "file paths cannot change over control" in r["message"]
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    ctl = server(rt, allowed_dirs=(allowed,))
    for bad in (str(victim), str(allowed / ".." / "victim.mcap")):
        r = ctl.handle({"stage": "record", "params": {"path": bad}})
        assert not r["ok"] and "outside the allowed directories" in r["message"], r
    (allowed / "link.mcap").symlink_to(victim)
    r = ctl.handle({"stage": "record", "params": {"path": str(allowed / "link.mcap")}})
    assert not r["ok"] and "outside the allowed" in r["message"]
    assert victim.read_bytes() == b"precious"
    r = ctl.handle({"stage": "record", "params": {"path": str(allowed / "new.mcap")}})
    assert r["ok"], r
    assert str(rt.stage("record").params.path) == str(allowed / "new.mcap")


def test_a_graph_naming_a_local_or_module_plugin_never_imports_it(tmp_path, running, marker, monkeypatch):
    evil_plugin(tmp_path / "evil.py", marker)
    (tmp_path / "hostile_ctl_mod.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    g = endless(tmp_path)
    rt = running(g)
    from roadstream.core.graph import load_graph

    # the run itself trusts local plugins: control still may not use them
    ctl = ControlServer(rt, None, spec_from_text=lambda text: load_graph(tmp_path / "g.yaml", text=text,
                                                                         allow_local_plugins=True),
                        policy=ControlPolicy(require_auth=False, allow_graph=True))
    for plugin in (f"{tmp_path / 'evil.py'}:Evil", "evil.py:Evil", "hostile_ctl_mod:Evil"):
        new = endless(tmp_path)
        new["stages"][1]["plugin"] = plugin
        r = ctl.handle({"graph": yaml.safe_dump(new)})
        assert not r["ok"] and "refused" in r["message"], r
        assert not marker.exists(), f"{plugin}: its code ran"
    assert type(rt.stage("mid")).__name__ == "Iir"


def test_whole_graph_replacement_is_off_unless_allowed(tmp_path, running):
    g = endless(tmp_path, record=tmp_path / "out.mcap")
    rt = running(g)
    gutted = {**g, "stages": g["stages"][:1] + [{"id": "sink", "plugin": "testing.collect",
                                                 "inputs": {"in": "src.out"}}]}
    r = server(rt).handle({"graph": yaml.safe_dump(gutted)})
    assert not r["ok"] and "whole-graph replacement over control is off" in r["message"]
    assert sorted(rt.stages) == ["mid", "record", "sink", "src"]
    r = server(rt, allow_graph=True).handle({"graph": yaml.safe_dump(gutted)})
    assert r["ok"] and sorted(r["removed"]) == ["mid", "record"], r


def test_error_replies_do_not_echo_file_content(tmp_path, running):
    secret = "hunter2-secret-first-line"
    allowed = tmp_path / "data"
    allowed.mkdir()
    (allowed / "secret.csv").write_text(f"{secret},1.0\n1,2\n")
    outside = tmp_path / "outside.csv"
    outside.write_text(f"{secret},1.0\n1,2\n")
    g = endless(tmp_path)
    rt = running(g)
    ctl = server(rt, allowed_dirs=(allowed,), allow_graph=True)
    for path in (allowed / "secret.csv", outside):
        new = {**g, "stages": g["stages"] + [
            {"id": "leak", "plugin": "csv_source", "params": {"path": str(path)}},
            {"id": "leak_sink", "plugin": "testing.collect", "inputs": {"in": "leak.suspension"}}]}
        r = ctl.handle({"graph": yaml.safe_dump(new)})
        assert not r["ok"], r
        assert secret not in json.dumps(r), r
    assert "leak" not in rt.stages


def test_billion_laughs_is_rejected_small_and_fast(tmp_path, running):
    lol = "version: 1\nstages: []\n" + "a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
        f"a{i}: &a{i} [*a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, "
        f"*a{i - 1}]\n" for i in range(1, 10))
    assert len(lol) < 3000
    rt = running(endless(tmp_path))
    ctl = server(rt, allow_graph=True)
    t0 = time.perf_counter()
    r = ctl.handle({"graph": lol})
    assert time.perf_counter() - t0 < 1.0
    assert not r["ok"] and ("aliases" in r["message"] or "anchors" in r["message"]), r
    assert len(json.dumps(r)) < 2000
    deep = "version: 1\nstages: " + "[" * 200 + "]" * 200 + "\n"
    r = ctl.handle({"graph": deep})
    assert not r["ok"] and "deeper" in r["message"], r


class FakeQuery:
    def __init__(self, payload: bytes) -> None:
        self.payload = type("P", (), {"to_bytes": lambda _s: payload})()
        self.replies: list[dict] = []
        self.done = threading.Event()

    def reply(self, key: str, text: str) -> None:
        self.replies.append(json.loads(text))
        self.done.set()

    def drop(self) -> None:
        pass


def test_request_and_reply_size_and_rate_limits_are_counted(tmp_path, running):
    rt = running(endless(tmp_path))
    ctl = ControlServer(rt, session=type("S", (), {"declare_queryable": lambda *a: None})(),
                        policy=ControlPolicy(require_auth=False, max_request_bytes=1000, max_reply_bytes=300,
                                             rate_per_s=0.5, burst=3))
    ctl.start()
    try:
        big = FakeQuery(json.dumps({"graph": "x" * 2000}).encode())
        ctl._on_query(big)
        assert big.replies[0]["ok"] is False and "larger than 1000 bytes" in big.replies[0]["message"]
        status = FakeQuery(b'{"status": true}')  # the status of 3 stages is more than 300 bytes
        ctl._on_query(status)
        assert status.done.wait(5) and "reply larger than 300 bytes" in status.replies[0]["message"]
        qs = [FakeQuery(b'{"stage": "mid", "params": {"alpha": 0.2}}') for _ in range(6)]
        for q in qs:
            ctl._on_query(q)
        assert all(q.done.wait(10) for q in qs)
        limited = [q for q in qs if "rate limited" in q.replies[0]["message"]]
        assert len(limited) >= 3
        stats = ctl.stats()
        assert stats["refused_size"] == 1 and stats["refused_rate"] == len(limited) and stats["accepted"] >= 1
        assert ctl.handle({"status": True})["control"]["refused_rate"] == len(limited)
    finally:
        ctl.stop()


def test_run_takes_tls_and_acl_options_and_serves_control_only_over_them(tmp_path, pki):
    """`roadstream run G --tls-ca --tls-cert --tls-key --acl` with zenoh.control: the operator is served."""
    from roadstream.cli import main
    from roadstream.io.zenoh_session import free_loopback_port, open_session, vehicle_acl

    acl = write_acl(tmp_path / "acl.json5", vehicle_acl("car1", operators=["operator"]))
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    g = endless(tmp_path)
    g["zenoh"] = {"mode": "peer", "listen": [ep], "control": True, "status_period_s": 0}
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(g))
    argv = ["run", str(path), "--duration", "6", "--tls-ca", str(pki.ca), "--tls-cert", str(pki.cert("car1")),
            "--tls-key", str(pki.key("car1")), "--acl", str(acl)]
    assert main(argv[:4]) == 2  # control on, no TLS/ACL options: refused before anything opens
    codes: list[int] = []
    thread = threading.Thread(target=lambda: codes.append(main(argv)), daemon=True)
    thread.start()
    op = open_session(pki.settings("operator", connect=(ep,)))
    try:
        key = control_key("car1")
        assert wait_until(lambda: query_json(op, key, {"status": True}, timeout=1) is not None, 15)
        reply = query_json(op, key, {"stage": "mid", "params": {"alpha": 0.5}})
        assert reply is not None and reply["ok"], reply
        reply = query_json(op, key, {"graph": yaml.safe_dump(g)})
        assert reply is not None and "whole-graph replacement over control is off" in reply["message"]
    finally:
        op.close()
        thread.join(30)  # 6 s of stream time, realtime
    assert codes == [0]
