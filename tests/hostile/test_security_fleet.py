"""Issue 13: `fleet` and `fleet-ingest` accepted anything from any peer. With mutual TLS and the
shipped ACL a vehicle publishes only under its own id and only the aggregator serves the map;
per-vehicle rate and size limits are counted; plaintext off loopback is refused."""

from __future__ import annotations

import importlib.util
import json
import time
from pathlib import Path

import pytest

from hostile import wait_until, write_acl
from roadstream.fleet.service import FleetService, IngestLimits, query_map
from roadstream.fleet.store import MapStore

zenoh = pytest.importorskip("zenoh")

from roadstream.core.graph import ZenohSettings  # noqa: E402
from roadstream.io.zenoh_session import fleet_acl, free_loopback_port, open_session  # noqa: E402

_spec = importlib.util.spec_from_file_location("security_fleet_helpers",
                                               Path(__file__).resolve().parents[1] / "fleet" / "fleet_helpers.py")
_helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_helpers)
segment = _helpers.segment

REPO = Path(__file__).resolve().parents[2]
SEG = "roadstream/@v1/vehicle/{}/segments"


def test_acl_on_the_aggregator_refuses_a_spoofed_vehicle_and_a_map_write(tmp_path, pki):
    """The README topology: vehicles connect to `roadstream fleet`, which holds the ACL."""
    acl = write_acl(tmp_path / "acl.json5", fleet_acl(["car1", "car2"]))
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    store = MapStore(tmp_path / "map.sqlite")
    srv = open_session(pki.settings("aggregator", listen=(ep,), acl=acl))
    svc = FleetService(store, srv).start()
    map_writes: list[str] = []
    sub = srv.declare_subscriber("roadstream/@v1/map/**", lambda s: map_writes.append(str(s.key_expr)))
    car1 = open_session(pki.settings("car1", connect=(ep,)))
    try:
        assert query_map(car1, "roadstream/@v1/map/stats")["cells"] == 0  # authenticated: may read the map
        car1.put(SEG.format("car2"), json.dumps(segment(48.0, 11.0, iri=9.0)))  # spoofed: car2's key
        car1.put("roadstream/@v1/map/cell/s000000000-000", json.dumps({"iri": 99}))  # forbidden: map write
        car1.put(SEG.format("car1"), json.dumps(segment(48.0, 11.0, iri=2.0)))  # its own: accepted
        assert svc.wait_for(1, timeout=10)
        time.sleep(0.5)  # anything else would have arrived by now
        stats = svc.stats()
        assert stats["fused"] == 1 and stats["handled"] == 1, stats
        assert [c.vehicles for c in store.cells()] == [{"car1"}]
        assert store.cells()[0].iri == pytest.approx(2.0)
        assert map_writes == []
    finally:
        car1.close()
        sub.undeclare()
        svc.stop()
        srv.close()
        store.close()


def test_without_the_acl_the_same_spoof_gets_through(tmp_path, pki):
    """TLS alone authenticates peers but does not bind them to a vehicle id: the ACL is what refuses."""
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    store = MapStore(tmp_path / "map.sqlite")
    srv = open_session(pki.settings("aggregator", listen=(ep,)))
    svc = FleetService(store, srv).start()
    car1 = open_session(pki.settings("car1", connect=(ep,)))
    try:
        query_map(car1, "roadstream/@v1/map/stats")
        car1.put(SEG.format("car2"), json.dumps(segment(48.0, 11.0, iri=9.0)))
        assert svc.wait_for(1, timeout=10) and svc.stats()["fused"] == 1
    finally:
        car1.close()
        svc.stop()
        srv.close()
        store.close()


def test_acl_on_a_router_only_the_aggregator_serves_the_map(tmp_path, pki):
    """A router hub with the ACL: car1 cannot answer map queries nor publish as car2; the aggregator can."""
    acl = write_acl(tmp_path / "acl.json5", fleet_acl(["car1", "car2"]))
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    router = open_session(pki.settings("viewer", listen=(ep,), acl=acl, mode="router"))
    store = MapStore(tmp_path / "map.sqlite")
    agg = open_session(pki.settings("aggregator", connect=(ep,), mode="client"))
    svc = FleetService(store, agg).start()
    car1 = open_session(pki.settings("car1", connect=(ep,), mode="client"))
    viewer = open_session(pki.settings("viewer", connect=(ep,), mode="client"))
    fake = car1.declare_queryable("roadstream/@v1/map/**",
                                  lambda q: q.reply("roadstream/@v1/map/stats", json.dumps({"cells": 666})))
    try:
        assert wait_until(lambda: _map_replies(viewer), 10)
        time.sleep(0.3)
        replies = _map_replies(viewer)
        assert replies and all(r.get("cells") != 666 for r in replies), replies
        car1.put(SEG.format("car2"), json.dumps(segment(48.0, 11.0, iri=9.0)))
        car1.put(SEG.format("car1"), json.dumps(segment(48.0, 11.0, iri=2.0)))
        assert svc.wait_for(1, timeout=10)
        time.sleep(0.5)
        assert svc.stats()["fused"] == 1 and store.cells()[0].iri == pytest.approx(2.0)
    finally:
        fake.undeclare()
        for s in (viewer, car1):
            s.close()
        svc.stop()
        agg.close()
        router.close()
        store.close()


def _map_replies(session) -> list[dict]:
    out = []
    for reply in session.get("roadstream/@v1/map/stats", timeout=2):
        if reply.ok is not None:
            out.append(json.loads(reply.ok.payload.to_bytes()))
    return out


def test_per_vehicle_rate_and_size_limits_are_counted_in_map_stats(tmp_path):
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    store = MapStore(tmp_path / "map.sqlite")
    srv = open_session(ZenohSettings(listen=(ep,)))
    limits = IngestLimits(max_payload_bytes=2000, rate_per_s=0.01, burst=3)
    svc = FleetService(store, srv, limits=limits).start()
    cli = open_session(ZenohSettings(connect=(ep,)))
    try:
        query_map(cli, "roadstream/@v1/map/stats")
        for i in range(8):  # a flood from one vehicle: 3 pass (the burst), 5 are refused
            cli.put(SEG.format("car1"), json.dumps(segment(48.0 + 0.01 * i, 11.0, iri=2.0)))
        cli.put(SEG.format("car2"), json.dumps(segment(48.5, 11.0, iri=3.0)))  # another vehicle: its own bucket
        cli.put(SEG.format("car3"), json.dumps({**segment(48.6, 11.0, iri=3.0), "pad": "x" * 5000}))
        cli.put(SEG.format("x" * 80), json.dumps(segment(48.7, 11.0, iri=3.0)))  # not a vehicle id
        assert svc.wait_for(11, timeout=10)
        stats = query_map(cli, "roadstream/@v1/map/stats")
        assert stats["refused_rate"] == 5 and stats["refused_size"] == 1 and stats["refused_key"] == 1, stats
        assert stats["fused"] == 4
    finally:
        cli.close()
        svc.stop()
        srv.close()
        store.close()


# ---- the command line ---------------------------------------------------------------------------
class Opened(Exception):
    pass


@pytest.fixture
def captured_open(monkeypatch):
    """zenoh.open records the config and raises: nothing listens, whatever the command asks."""
    seen: list = []

    def fake_open(conf):
        seen.append(conf)
        raise Opened("stop here")
    monkeypatch.setattr(zenoh, "open", fake_open)
    return seen


@pytest.mark.parametrize("command", [["fleet", "--db", "{db}"], ["fleet-ingest", "--duration", "0.1"]])
def test_plaintext_listen_off_loopback_is_refused(tmp_path, captured_open, command, capsys):
    from roadstream.cli import main

    argv = [a.format(db=tmp_path / "m.sqlite") for a in command] + ["--listen", "tcp/0.0.0.0:7999"]
    try:
        code = main(argv)
    except Opened:
        code = None
    assert captured_open == [] and code == 2, "a plaintext 0.0.0.0 listener was opened"
    assert "plaintext Zenoh off loopback" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["fleet", "--db", "{db}"], ["fleet-ingest", "--duration", "0.1"]])
def test_tls_and_acl_options_reach_the_session(tmp_path, pki, captured_open, command):
    from roadstream.cli import main

    acl = write_acl(tmp_path / "acl.json5", fleet_acl(["car1"]))
    argv = [a.format(db=tmp_path / "m.sqlite") for a in command] + [
        "--listen", f"tls/127.0.0.1:{free_loopback_port()}", "--tls-ca", str(pki.ca),
        "--tls-cert", str(pki.cert("aggregator")), "--tls-key", str(pki.key("aggregator")), "--acl", str(acl)]
    try:
        main(argv)  # fails to open (the fake), after building the config
    except Opened:
        pass
    (conf,) = captured_open
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(pki.ca)
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    control = json.loads(conf.get_json("access_control"))
    assert control["enabled"] is True and control["default_permission"] == "deny"


def test_the_shipped_acls_are_valid_and_match_their_generators():
    from roadstream.io.zenoh_session import vehicle_acl

    def section(text: str) -> dict:
        conf = zenoh.Config()
        conf.insert_json5("access_control", text)
        return json.loads(conf.get_json("access_control"))

    shipped = section((REPO / "config" / "security" / "acl.json5").read_text())
    assert shipped == section(json.dumps(fleet_acl(["car1", "car2"])))
    shipped = section((REPO / "config" / "security" / "acl_vehicle.json5").read_text())
    assert shipped == section(json.dumps(vehicle_acl("demo-car")))
    for name in ("zenoh_aggregator.json5", "zenoh_vehicle.json5"):
        conf = zenoh.Config.from_file(str(REPO / "config" / "security" / name))
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
