"""The web map's HTTP server (roadstream/fleet/web): endpoints, errors, hostile clients, live SSE updates.

The map is filled through the real aggregator (MapStore.ingest, or Zenoh into a FleetService for the
live test); every request goes over loopback TCP to a server on a free port.
"""

from __future__ import annotations

import http.client
import json
import shutil
import socket
import threading
import time

import pytest
from fleet_helpers import free_port, segment

from roadstream.core.errors import ConfigError
from roadstream.fleet.geojson import IRI_COLORS, NO_DATA_COLOR, cell_feature, iri_color
from roadstream.fleet.service import map_geojson
from roadstream.fleet.store import MapStore
from roadstream.fleet.web import api
from roadstream.fleet.web.events import CLOSED, EventHub
from roadstream.fleet.web.server import STATIC_DIR, WebLimits, parse_http_address, serve_map

T0 = 1_700_000_000 * 10**9


def fill(store: MapStore) -> dict[str, str]:
    """Three passes near 48.0 N 11.0 E (car1, car2, car1 again) and one at 48.3 N; returns name -> key."""
    res = store.ingest(
        [
            ("car1", T0, segment(48.0, 11.0, iri=2.0)),
            ("car2", T0 + 10**9, segment(48.0, 11.0, iri=3.0, sigma=0.2)),
            ("car1", T0 + 2 * 86_400 * 10**9, segment(48.0, 11.0, iri=2.5)),
            ("car3", T0 + 5 * 10**9, segment(48.3, 11.3, iri=7.0)),
        ]
    )
    assert [r.status for r in res] == ["fused"] * 4
    return {"near": res[0].key, "far": res[3].key}  # type: ignore[dict-item]


def request(
    port: int,
    path: str,
    method: str = "GET",
    headers: dict[str, str] | None = None,
    body: bytes | None = None,
) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def raw(port: int, data: bytes, timeout: float = 5.0) -> bytes:
    """Send bytes as they are (no client-side normalisation); the whole reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(data)
        out = b""
        while True:
            try:
                chunk = s.recv(65536)
            except (ConnectionResetError, TimeoutError):
                break
            if not chunk:
                break
            out += chunk
        return out


def get_json(port: int, path: str) -> tuple[int, object]:
    status, _, body = request(port, path)
    return status, json.loads(body)


@pytest.fixture
def served(tmp_path):
    store = MapStore(tmp_path / "map.sqlite")
    keys = fill(store)
    web = serve_map(store, http="127.0.0.1:0")
    try:
        yield store, web, keys
    finally:
        web.stop()
        store.close()


def test_map_segment_stats_and_config_endpoints(served):
    store, web, keys = served
    status, hdr, body = request(web.port, "/map.geojson")
    assert status == 200 and hdr["content-type"] == "application/geo+json"
    fc = json.loads(body)
    assert fc == json.loads(json.dumps(map_geojson(store)))  # the same map as the file export and Zenoh
    assert sorted(f["properties"]["key"] for f in fc["features"]) == sorted(keys.values())

    status, boxed = get_json(web.port, "/map.geojson?bbox=11.2,48.2,11.4,48.4")
    assert status == 200 and [f["properties"]["iri"] for f in boxed["features"]] == [7.0]

    status, seg = get_json(web.port, f"/segment/{keys['near']}")
    cell = store.cell(keys["near"]).to_message()
    assert status == 200 and seg["key"] == keys["near"]
    assert seg["iri"] == pytest.approx(cell["iri"]) and seg["iri_sigma"] == pytest.approx(cell["iri_sigma"])
    assert (seg["road_class"], seg["passes"], seg["vehicles"]) == (cell["road_class"], 3, 2)
    assert seg["confidence"] == pytest.approx(cell["confidence"])
    assert seg["vehicle_ids"] == ["car1", "car2"] and seg["history_total"] == 3
    assert [(h["vehicle"], h["iri"]) for h in seg["history"]] == [("car1", 2.0), ("car2", 3.0), ("car1", 2.5)]
    assert (
        seg["history"][0]["time"] == "2023-11-14T22:13:20.000Z"
        and seg["last_pass"] == seg["history"][2]["time"]
    )
    assert seg["feature"]["properties"]["style"]["color"] == iri_color(cell["iri"])

    status, stats = get_json(web.port, "/stats")
    assert status == 200 and stats["cells"] == 2 and stats["fused"] == 4 and "path" not in stats
    assert stats["web"]["sse_clients"] == 0 and stats["web"]["requests"] >= 3

    status, cfg = get_json(web.port, "/config.json")
    assert status == 200 and cfg["tiles"] is None  # offline by default
    assert [b["color"] for b in cfg["bands"]] == [c for _, c in IRI_COLORS] + [NO_DATA_COLOR]
    # every band's label agrees with iri_color, the colours the features carry
    for b in cfg["bands"][:-1]:
        assert iri_color(b["lo"] + 0.01) == b["color"]

    status, hdr, body = request(web.port, "/map.geojson", method="HEAD")
    assert status == 200 and body == b"" and int(hdr["content-length"]) > 100


def test_page_and_static_files(served):
    _, web, _ = served
    status, hdr, body = request(web.port, "/")
    if (STATIC_DIR / "vendor" / "leaflet" / "leaflet.js").is_file():
        assert status == 200 and b"/static/app.js" in body and b"leaflet.js" in body
        assert (
            "script-src 'self'" in hdr["content-security-policy"]
            and "https:" not in hdr["content-security-policy"]
        )
        status, hdr, js = request(web.port, "/static/vendor/leaflet/leaflet.js")
        assert status == 200 and hdr["content-type"].startswith("text/javascript") and b"Leaflet" in js[:2000]
    else:
        assert status == 503 and b"tools/build_web.py" in body
    status, hdr, js = request(web.port, "/static/app.js")
    assert status == 200 and b"EventSource" in js and hdr["x-content-type-options"] == "nosniff"


def test_a_missing_vendor_build_is_explained_and_json_still_served(tmp_path):
    static = tmp_path / "static"
    shutil.copytree(STATIC_DIR, static, ignore=shutil.ignore_patterns("vendor"))
    with MapStore(tmp_path / "map.sqlite") as store:
        fill(store)
        with serve_map(store, http="127.0.0.1:0", static_dir=static) as web:
            status, hdr, body = request(web.port, "/")
            assert status == 503 and hdr["content-type"].startswith("text/html")
            assert b"python tools/build_web.py" in body and b"npm ci --ignore-scripts" in body
            assert get_json(web.port, "/stats")[1]["cells"] == 2
            assert len(get_json(web.port, "/map.geojson")[1]["features"]) == 2


@pytest.mark.parametrize(
    "path, status, words",
    [
        ("/map.geojson?bbox=1,2,3", 400, "expected 4 numbers"),
        ("/map.geojson?bbox=3,2,1,4", 400, "min must not exceed max"),
        ("/map.geojson?bbox=-200,0,10,10", 400, "longitudes must be in"),
        ("/map.geojson?bbox=a,b,c,d", 400, "expected 4 numbers"),
        ("/map.geojson?box=1,2,3,4", 400, "unknown query parameter 'box'"),
        ("/map.geojson?bbox=1,2,3,4&bbox=1,2,3,4", 400, "given twice"),
        ("/segment/s000000000-000", 404, "no map segment"),
        ("/segment/%3Cscript%3E", 400, "segment key"),
        ("/segment/", 400, "segment key"),
        ("/nothing/here", 404, "endpoints:"),
        ("/stats?x=1", 400, "unknown query parameter"),
    ],
)
def test_bad_requests_get_a_json_error(served, path, status, words):
    _, web, _ = served
    got, hdr, body = request(web.port, path)
    err = json.loads(body)
    assert got == status and hdr["content-type"] == "application/json"
    assert err["status"] == status and words in err["error"]


@pytest.mark.parametrize(
    "path",
    [
        "/static/../server.py",
        "/static/%2e%2e/server.py",
        "/static/..%2fserver.py",
        "/static/vendor/../../api.py",
        "/static/%2e%2e%2f%2e%2e%2fstore.py",
        "/static/..\\server.py",
        "/static/.hidden.js",
        "/static//etc/passwd",
        "/static/%2fetc%2fpasswd",
        "/static/outside.js",
        "/static/notes.py",
        "/static/app.js%00.png",
        "/static/vendor",
        "/../../etc/passwd",
    ],
)
def test_no_file_outside_the_static_folder(tmp_path, path):
    static = tmp_path / "site" / "static"
    shutil.copytree(STATIC_DIR, static, ignore=shutil.ignore_patterns("vendor"))
    (static / "vendor").mkdir()
    (static / ".hidden.js").write_text("secret")
    (static / "notes.py").write_text("secret")  # inside, but not a type the page uses
    (tmp_path / "site" / "server.py").write_text("secret")
    (tmp_path / "site" / "api.py").write_text("secret")
    (tmp_path / "secret.js").write_text("secret")
    (static / "outside.js").symlink_to(tmp_path / "secret.js")
    with (
        MapStore(tmp_path / "map.sqlite") as store,
        serve_map(store, http="127.0.0.1:0", static_dir=static) as web,
    ):
        reply = raw(web.port, f"GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n".encode())
        status = int(reply.split(b" ", 2)[1])
        assert status in (400, 404) and b"secret" not in reply
        assert request(web.port, "/static/app.js")[0] == 200  # the real files are served


def test_hostile_requests_are_refused(tmp_path):
    limits = WebLimits(
        max_request_bytes=2048, max_path=256, max_connections=4, max_sse_clients=1, timeout_s=1.0
    )
    with (
        MapStore(tmp_path / "map.sqlite") as store,
        serve_map(store, http="127.0.0.1:0", limits=limits) as web,
    ):
        port = web.port
        status, hdr, _ = request(port, "/stats", method="POST", body=b"x")
        assert status == 405 and hdr["allow"] == "GET, HEAD"
        for m in ("PUT", "DELETE", "OPTIONS", "TRACE"):
            assert request(port, "/stats", method=m)[0] == 405
        assert raw(port, b"BREW /stats HTTP/1.0\r\n\r\n").startswith(b"HTTP/1.0 405")
        assert request(port, "/stats", headers={"Content-Length": "5"}, body=b"hello")[0] == 413
        assert raw(
            port, b"GET /stats HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n"
        ).startswith(b"HTTP/1.0 413")
        assert raw(port, b"GET /" + b"a" * 300 + b" HTTP/1.0\r\n\r\n").startswith(b"HTTP/1.0 414")
        assert raw(port, b"GET /stats HTTP/1.0\r\n" + b"X-Pad: " + b"p" * 3000 + b"\r\n\r\n").startswith(
            b"HTTP/1.0 431"
        )
        many = b"".join(b"X-%d: y\r\n" % i for i in range(300))
        assert raw(port, b"GET /stats HTTP/1.0\r\n" + many + b"\r\n").startswith(b"HTTP/1.0 431")
        assert raw(port, b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03\r\n\r\n").startswith(
            b"HTTP/1.0 400"
        )  # TLS
        assert raw(port, b"GET /stats\r\n\r\n").startswith(b"HTTP/1.0 400")  # HTTP/0.9
        # DNS rebinding: a page elsewhere cannot reach the loopback server under its own name
        status, _, body = request(port, "/stats", headers={"Host": "evil.example:8080"})
        assert status == 403 and "DNS-rebinding" in json.loads(body)["error"]
        assert request(port, "/stats", headers={"Host": "localhost:1234"})[0] == 200
        assert request(port, "/stats", headers={"Host": "[::1]:1234"})[0] == 200

        # a client that sends its head slowly is cut off after timeout_s
        with socket.create_connection(("127.0.0.1", port), timeout=5) as slow:
            slow.sendall(b"GET /stats HTTP/1.0\r\nX-Slow: ")
            t0 = time.monotonic()
            for _ in range(40):  # a byte every 0.1 s: each recv would wait, the deadline does not
                try:
                    slow.sendall(b"y")
                except OSError:
                    break
                time.sleep(0.1)
            assert time.monotonic() - t0 < 3.9  # it was cut before the client finished dribbling
        assert get_json(port, "/stats")[1]["web"]["timed_out"] >= 1

        # connections beyond max_connections get 503 at once (idle ones are reaped after timeout_s)
        idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(4)]
        try:
            time.sleep(0.1)
            assert raw(port, b"GET /stats HTTP/1.0\r\n\r\n").startswith(b"HTTP/1.0 503")
        finally:
            for s in idle:
                s.close()
        time.sleep(0.3)
        assert request(port, "/stats")[0] == 200  # the slots are free again


def test_sse_clients_are_capped_and_a_slow_one_is_dropped():
    hub = EventHub(max_clients=2, backlog=3)
    a, b = hub.subscribe(), hub.subscribe()
    assert a is not None and b is not None and hub.subscribe() is None and hub.refused == 1
    for i in range(3):
        hub.publish("segments", json.dumps({"n": i}))
    assert [a.get(0.1)[2] for _ in range(3)] == ['{"n": 0}', '{"n": 1}', '{"n": 2}']
    hub.publish("segments", "{}")  # b has not read: its 4th event overflows its backlog
    assert b.get(0.1) == CLOSED and hub.dropped == 1 and hub.clients == 1
    assert a.get(0.1)[0] == 4 and a.get(0.05) is None
    with pytest.raises(ValueError, match="single lines"):
        hub.publish("segments", "{\n}")
    hub.close()
    assert a.get(0.1) == CLOSED and hub.subscribe() is None


def test_history_is_bounded():
    class Store:
        def cell(self, key):
            return type(
                "C",
                (),
                {
                    "to_message": lambda self: {
                        "key": key,
                        "iri": 2.0,
                        "first_update_ns": 1,
                        "last_update_ns": 9,
                        "passes": 5,
                        "start": {"latitude": 1, "longitude": 2},
                        "end": {"latitude": 1.001, "longitude": 2},
                    }
                },
            )()

        def passes_of(self, key):
            return [
                {"vehicle": f"v{i}", "t_ns": i, "iri": float("nan") if i == 2 else 1.0 + i, "factor": 1.1}
                for i in range(5)
            ]

    d = api.segment_details(Store(), "k-000", max_history=3)
    assert (
        d["history_total"] == 5
        and d["history_truncated"]
        and [h["vehicle"] for h in d["history"]] == ["v2", "v3", "v4"]
    )
    assert d["history"][0]["iri"] is None and d["history"][1]["iri_fused"] == pytest.approx(1.1 * 4.0)
    assert d["vehicle_ids"] == ["v0", "v1", "v2", "v3", "v4"]


def test_addresses_and_tiles_are_checked(tmp_path):
    assert parse_http_address("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http_address("localhost:0") == ("127.0.0.1", 0)
    assert parse_http_address("[::1]:9000") == ("::1", 9000)
    assert parse_http_address("127.1.2.3:80") == ("127.1.2.3", 80)
    assert parse_http_address("0.0.0.0:8080", public=True) == ("0.0.0.0", 8080)
    for bad, words in (
        ("0.0.0.0:8080", "not a loopback"),
        ("192.168.1.5:80", "not a loopback"),
        ("[::]:80", "not a loopback"),
        ("example.org:80", "not an IP address"),
        ("127.0.0.1", "expected HOST:PORT"),
        ("127.0.0.1:http", "not a number"),
        ("127.0.0.1:70000", "outside 0-65535"),
    ):
        with pytest.raises(ConfigError, match=words):
            parse_http_address(bad)
    assert api.check_tiles("https://{s}.tile.example.org/{z}/{x}/{y}.png")
    assert api.tile_origin("https://{s}.tile.example.org/{z}/{x}/{y}.png") == "https://*.tile.example.org"
    for bad, words in (
        ("ftp://x/{z}/{x}/{y}", "http:// or https://"),
        ("https://x/{z}/{x}.png", "lacks {y}"),
        ("https://x/{z}/{x}/{y}.png' onload='x", "quotes"),
        ("https://x/" + "a" * 600, "characters"),
    ):
        with pytest.raises(ValueError, match=words):
            api.check_tiles(bad)
    with MapStore(tmp_path / "map.sqlite") as store:
        with pytest.raises(ConfigError, match="max_sse_clients"):
            serve_map(store, http="127.0.0.1:0", limits=WebLimits(max_sse_clients=64, max_connections=64))
        busy = socket.socket()
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        try:
            with pytest.raises(ConfigError, match="cannot listen"):
                serve_map(store, http=f"127.0.0.1:{busy.getsockname()[1]}")
        finally:
            busy.close()
        with serve_map(
            store,
            http="127.0.0.1:0",
            tiles="https://{s}.tile.example.org/{z}/{x}/{y}.png",
            attribution="© example",
        ) as web:
            cfg = get_json(web.port, "/config.json")[1]
            assert cfg["tiles"].endswith("{z}/{x}/{y}.png") and cfg["attribution"] == "© example"
            if (STATIC_DIR / "vendor" / "leaflet" / "leaflet.js").is_file():
                csp = request(web.port, "/")[1]["content-security-policy"]
                assert "img-src 'self' data: https://*.tile.example.org;" in csp


class SSEReader:
    """Reads an /events stream in a thread; ``events`` collects (event name, parsed data)."""

    def __init__(self, port: int) -> None:
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=15)
        self.conn.request("GET", "/events")
        self.resp = self.conn.getresponse()
        assert self.resp.status == 200 and self.resp.getheader("Content-Type") == "text/event-stream"
        self.events: list[tuple[str, object]] = []
        self.cond = threading.Condition()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        name = None
        try:
            for line in self.resp.fp:
                text = line.decode().rstrip("\n")
                if text.startswith("event: "):
                    name = text[len("event: ") :]
                elif text.startswith("data: ") and name:
                    with self.cond:
                        self.events.append((name, json.loads(text[len("data: ") :])))
                        self.cond.notify_all()
        except (OSError, ValueError):
            pass

    def wait(self, pred, timeout: float = 10.0):
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                for e in self.events:
                    if pred(e):
                        return e
                if time.monotonic() > end:
                    return None
                self.cond.wait(0.1)

    def close(self) -> None:
        self.conn.close()


def test_sse_delivers_a_newly_fused_pass(tmp_path):
    zenoh = pytest.importorskip("zenoh")  # noqa: F841 - the service's transport
    from roadstream.core.graph import ZenohSettings
    from roadstream.fleet.service import FleetService
    from roadstream.io.zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    store = MapStore(tmp_path / "map.sqlite")
    keys = fill(store)
    srv = open_session(ZenohSettings(mode="peer", listen=(ep,)))
    svc = FleetService(store, srv)
    web = serve_map(store, http="127.0.0.1:0", service=svc, limits=WebLimits(max_sse_clients=1))
    svc.start()
    cli = open_session(ZenohSettings(mode="peer", connect=(ep,)))
    reader = SSEReader(web.port)
    try:
        hello = reader.wait(lambda e: e[0] == "hello")
        assert hello is not None and hello[1]["cells"] == 2
        assert request(web.port, "/events")[0] == 503  # max_sse_clients=1: the second is refused
        from roadstream.fleet.service import query_map

        query_map(cli, "roadstream/@v1/map/stats")  # the route handshake
        cli.put("roadstream/@v1/vehicle/car9/segments", json.dumps(segment(48.3, 11.3, iri=9.0)))
        assert svc.wait_for(1, timeout=10)
        ev = reader.wait(lambda e: e[0] == "segments")
        assert ev is not None
        (feat,) = ev[1]["features"]
        assert feat["properties"]["key"] == keys["far"] and feat["properties"]["passes"] == 2
        assert feat == json.loads(json.dumps(cell_feature(store.cell(keys["far"]).to_message())))
        assert feat["properties"]["iri"] == pytest.approx(8.0)  # (7 + 9) / 2: same sigma
        # the page's next /segment/<key> shows the new pass in the history
        seg = get_json(web.port, f"/segment/{keys['far']}")[1]
        assert [h["vehicle"] for h in seg["history"]][-1] == "car9"
        assert get_json(web.port, "/stats")[1]["web"]["sse_events"] == 1
    finally:
        reader.close()
        cli.close()
        web.stop()
        svc.stop()
        srv.close()
        store.close()
    assert not reader.thread.join(timeout=5) and not reader.thread.is_alive()


def test_stop_ends_live_streams(tmp_path):
    with MapStore(tmp_path / "map.sqlite") as store:
        web = serve_map(store, http="127.0.0.1:0")
        reader = SSEReader(web.port)
        assert reader.wait(lambda e: e[0] == "hello") is not None
        t0 = time.monotonic()
        web.stop()
        reader.thread.join(timeout=5)
        assert not reader.thread.is_alive() and time.monotonic() - t0 < 5
        web.stop()  # twice is fine
        reader.close()
        with pytest.raises(OSError):
            request(web.port, "/stats")


def test_the_cli_serves_the_web_map_beside_zenoh(tmp_path):
    pytest.importorskip("zenoh")
    import signal
    import subprocess
    import sys

    from roadstream.cli import main

    with MapStore(tmp_path / "map.sqlite") as store:
        fill(store)
    assert (
        main(
            [
                "fleet",
                "--db",
                str(tmp_path / "map.sqlite"),
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
                "--http",
                "0.0.0.0:8080",
            ]
        )
        == 2
    )  # refused before anything is opened
    assert (
        main(
            [
                "fleet",
                "--db",
                str(tmp_path / "map.sqlite"),
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
                "--http",
                "127.0.0.1:0",
                "--tiles",
                "ftp://x/{z}/{x}/{y}",
            ]
        )
        == 2
    )
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "roadstream",
            "fleet",
            "--db",
            str(tmp_path / "map.sqlite"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--http",
            f"127.0.0.1:{port}",
            "--http-max-sse",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        end = time.monotonic() + 30
        stats = None
        while time.monotonic() < end and proc.poll() is None:
            try:
                stats = get_json(port, "/stats")[1]
                break
            except OSError:
                time.sleep(0.2)
        assert stats is not None, proc.stdout.read() if proc.poll() is not None else "no reply"
        assert stats["cells"] == 2 and stats["web"]["sse_max_clients"] == 2
        assert len(get_json(port, "/map.geojson")[1]["features"]) == 2
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and f"web map on http://127.0.0.1:{port}/" in out
