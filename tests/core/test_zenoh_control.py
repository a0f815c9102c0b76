"""Zenoh: hermetic loopback sessions, the control queryable (mTLS + ACL) and the status publisher."""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest
from core_helpers import chain, free_port, plan_of, write_graph

from roadstream.control.server import ControlServer, control_key
from roadstream.core.runtime import Runtime

zenoh = pytest.importorskip("zenoh")

from roadstream.io.zenoh_session import SharedSession, StatusPublisher, open_session, vehicle_acl, vehicle_key  # noqa: E402


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    from hostile import make_pki, openssl_available

    if not openssl_available():
        pytest.skip("the openssl CLI is needed to make test certificates")
    return make_pki(tmp_path_factory.mktemp("pki"), ["car1", "operator"])


def query(session, key: str, request: dict, timeout: float = 10.0) -> dict:
    for reply in session.get(key, payload=json.dumps(request), timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    raise AssertionError("no reply")


def test_control_queryable_swaps_params_and_status_is_published(pki, tmp_path):
    from hostile import write_acl

    ep = f"tls/127.0.0.1:{free_port()}"
    acl = write_acl(tmp_path / "acl.json5", vehicle_acl("car1", operators=["operator"]))
    shared = SharedSession(pki.settings("car1", listen=(ep,), acl=acl))
    g = chain(n=0, batch=10, middle={"id": "mid", "plugin": "testing.iir", "params": {"alpha": 0.1}})
    rt = Runtime(plan_of(g), zenoh_provider=shared, status_interval_s=0.05)
    server = ControlServer(rt, shared(), settings=shared.settings).start()
    pub = StatusPublisher(shared(), "car1", extra={"control": server.stats})
    rt.status_listeners.append(pub)
    cli = open_session(pki.settings("operator", connect=(ep,)))
    statuses: list[dict] = []
    sub = cli.declare_subscriber(vehicle_key("car1", "status"),
                                 lambda s: statuses.append(json.loads(s.payload.to_string())))
    thread = threading.Thread(target=rt.run, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)  # let the peers connect
        reply = query(cli, control_key("car1"), {"stage": "mid", "params": {"alpha": 0.4}})
        assert reply["ok"] and reply["resumed"] == ["mid"], reply
        assert reply["pause_ms"] <= 20
        bad = query(cli, control_key("car1"), {"stage": "mid", "params": {"alpha": 3}})
        assert not bad["ok"] and "above max" in bad["message"]
        t_end = time.monotonic() + 5
        while not (statuses and statuses[-1]["control"]["rejected"]) and time.monotonic() < t_end:
            time.sleep(0.02)
        assert statuses and statuses[-1]["vehicle"] == "car1" and "mid" in statuses[-1]["stages"]
        assert statuses[-1]["control"]["accepted"] >= 1 and statuses[-1]["control"]["rejected"] >= 1
    finally:
        rt.stop()
        thread.join(10)
        sub.undeclare()
        cli.close()
        server.stop()
        pub.close()
        shared.close()
        shared.close()
    assert rt.stage("mid").params.alpha == 0.4
    t = rt.stage("sink").result().t_ns
    assert np.array_equal(t, np.arange(len(t)) * 10_000_000)


def test_cmd_run_with_zenoh_section_opens_and_closes_the_session(tmp_path):
    from roadstream.cli.commands import cmd_run

    port = free_port()
    g = chain(n=200)
    g["zenoh"] = {"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"], "scouting_multicast": False,
                  "status_period_s": 0.01}
    err = io.StringIO()
    assert cmd_run(write_graph(tmp_path / "g.yaml", g), out=err, status=False) == 0, err.getvalue()


def test_bad_zenoh_settings_fail_with_one_line(tmp_path):
    from roadstream.cli.commands import cmd_run

    g = chain(n=10)
    g["zenoh"] = {"mode": "peer", "listen": ["nonsense-endpoint"]}
    err = io.StringIO()
    assert cmd_run(write_graph(tmp_path / "g.yaml", g), out=err, status=False) in (1, 2)
    assert err.getvalue().startswith("roadstream: error: ") and "Traceback" not in err.getvalue()
