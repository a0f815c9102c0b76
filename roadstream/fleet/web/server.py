"""The web map's HTTP server: the fused map in a browser, live (stdlib ``http.server``, one thread).

``roadstream fleet --db DB --listen ENDPOINT --http 127.0.0.1:8080`` serves, beside its Zenoh
work (docs/webmap.md):

==========================  ==============================================================
path                        reply
==========================  ==============================================================
``/``                       the map page (Leaflet, vendored: ``python tools/build_web.py``)
``/static/<file>``          the page's JS/CSS and the vendored Leaflet (nothing else)
``/config.json``            legend bands, optional base tiles, title (:func:`.api.page_config`)
``/map.geojson[?bbox=...]`` the map as a FeatureCollection (``bbox=W,S,E,N``, degrees)
``/segment/<key>``          one segment's values and pass history (:func:`.api.segment_details`)
``/events``                 Server-Sent Events: ``segments`` (a FeatureCollection of the
                            segments each fused batch changed), ``hello`` on connect
``/stats``                  the service's counts and the web server's own
==========================  ==============================================================

Every peer is taken as hostile (:class:`WebLimits`): only GET and HEAD (others: 405), no
request body (413), a request line of at most ``max_path`` bytes (414) and a request head
(line + headers) of at most ``max_request_bytes`` (431), which must arrive within
``timeout_s`` (a slow sender is cut off), at most ``max_connections`` connections at once (503
beyond), at most ``max_sse_clients`` live ``/events`` clients (503 beyond; a client too slow
for ``sse_backlog`` events is dropped), unknown query parameters refused (400), static files
only from the static folder (no ``..``, no hidden files, no symlink out of it; listed types
only). Bound to a loopback address the server also checks the ``Host`` header (a loopback name
only: a web page elsewhere cannot reach it by DNS rebinding); a non-loopback address is refused
unless ``public=True`` (``--http-public``). Errors are JSON ``{"error": ..., "status": ...}``.

The JSON bodies come from :mod:`.api` (store reads only); the live pushes from a
:class:`~roadstream.fleet.service.FleetService` listener through an :class:`.events.EventHub`.

>>> parse_http_address("127.0.0.1:8080")
('127.0.0.1', 8080)
>>> try:
...     parse_http_address("0.0.0.0:8080")
... except ConfigError as exc:
...     print(str(exc)[:55])
--http 0.0.0.0:8080: 0.0.0.0 is not a loopback address;
"""

from __future__ import annotations

import http.client
import ipaddress
import json
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, unquote, urlsplit

from roadstream.core.errors import ConfigError

from ..geojson import feature_collection
from ..service import map_geojson, parse_bbox
from . import api
from .events import CLOSED, EventHub, format_event

__all__ = [
    "STATIC_DIR",
    "MapHTTPServer",
    "WebLimits",
    "WebMap",
    "parse_http_address",
    "serve_map",
    "vendor_missing",
]

log = logging.getLogger("roadstream.fleet.web")

STATIC_DIR = Path(__file__).resolve().parent / "static"
VENDOR_FILES = ("vendor/leaflet/leaflet.js", "vendor/leaflet/leaflet.css")
BUILD_HINT = (
    "python tools/build_web.py   (runs `npm ci --ignore-scripts` in web/ and copies Leaflet's dist "
    "into roadstream/fleet/web/static/vendor/; needs node/npm and the npm registry once)"
)

STATIC_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".json": "application/json",
    ".ico": "image/x-icon",
    ".txt": "text/plain; charset=utf-8",
}
MAX_STATIC_BYTES = 4 * 1024 * 1024
ENDPOINTS = "/, /map.geojson[?bbox=W,S,E,N], /segment/<key>, /events, /stats, /config.json, /static/<file>"


@dataclass(frozen=True)
class WebLimits:
    """What one HTTP peer may do (see the module docstring); the CLI exposes ``max_sse_clients``."""

    max_request_bytes: int = 8 * 1024
    max_path: int = 2048
    max_connections: int = 64
    max_sse_clients: int = 16
    sse_backlog: int = 256
    sse_keepalive_s: float = 15.0
    timeout_s: float = 10.0

    def check(self) -> WebLimits:
        for name in ("max_request_bytes", "max_path", "max_connections", "sse_backlog"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"web map: {name} must be >= 1, got {getattr(self, name)!r}")
        if not 0 <= self.max_sse_clients < self.max_connections:
            raise ConfigError(
                f"web map: max_sse_clients must be in [0, max_connections - 1 = "
                f"{self.max_connections - 1}] (other requests need a connection too), "
                f"got {self.max_sse_clients!r}"
            )
        for name in ("sse_keepalive_s", "timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"web map: {name} must be a positive number of seconds, got {v!r}")
        return self


def parse_http_address(text: str, *, public: bool = False) -> tuple[str, int]:
    """``"127.0.0.1:8080"`` / ``"[::1]:8080"`` / ``"localhost:8080"`` -> (ip, port); port 0 picks a free one.

    Only IP literals (and ``localhost``): a host name could resolve anywhere. A non-loopback address
    raises ConfigError unless ``public``.
    """
    t = str(text).strip()
    if t.startswith("http://"):
        t = t[len("http://") :].rstrip("/")
    if t.startswith("["):
        host, _, rest = t[1:].partition("]")
        port_s = rest[1:] if rest.startswith(":") else ""
    else:
        host, _, port_s = t.rpartition(":")
    if not host or not port_s:
        raise ConfigError(f"--http {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080 or [::1]:8080")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"--http {text!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"--http {text!r}: port {port} is outside 0-65535")
    if host.lower() in ("localhost", "localhost."):
        host = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(
            f"--http {text!r}: {host!r} is not an IP address (give 127.0.0.1:PORT, or an "
            "interface's address with --http-public)"
        ) from None
    if not ip.is_loopback and not public:
        raise ConfigError(
            f"--http {text}: {host} is not a loopback address; the web map serves only "
            "127.0.0.1 / ::1 unless --http-public is given"
        )
    return str(ip), port


def vendor_missing(static_dir: Path = STATIC_DIR) -> list[str]:
    """The vendored files (Leaflet) the page needs that are not built yet."""
    return [f for f in VENDOR_FILES if not (static_dir / f).is_file()]


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted(_finite(v) for v in obj)
    return obj


def to_json(obj: Any) -> str:
    """Strict JSON (non-finite numbers -> null, so a browser's JSON.parse never fails)."""
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":"))
    except (ValueError, TypeError):
        return json.dumps(_finite(obj), allow_nan=False, separators=(",", ":"), default=str)


class _CappedReader:
    """The request's input, cut off after ``limit`` bytes: a larger request head is refused (431)."""

    def __init__(self, raw: Any, limit: int) -> None:
        self._raw = raw
        self._left = int(limit)

    def readline(self, size: int = -1) -> bytes:
        if self._left <= 0:
            raise http.client.LineTooLong("request head too large")
        n = self._left if size is None or size < 0 else min(size, self._left)
        line: bytes = self._raw.readline(n)
        self._left -= len(line)
        if self._left <= 0 and not line.endswith(b"\n"):
            raise http.client.LineTooLong("request head too large")
        return line

    def read(self, size: int = -1) -> bytes:
        n = self._left if size is None or size < 0 else min(size, self._left)
        data: bytes = self._raw.read(n)
        self._left -= len(data)
        return data

    def close(self) -> None:
        self._raw.close()


class MapHTTPServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with a connection cap, a request-head deadline, and the map's state."""

    daemon_threads = True
    block_on_close = False

    def __init__(
        self,
        address: tuple[str, int],
        store: api.MapReader,
        *,
        service: Any = None,
        limits: WebLimits | None = None,
        tiles: str | None = None,
        attribution: str = "",
        static_dir: Path | None = None,
        public: bool = False,
        title: str = "roadstream fleet map",
    ) -> None:
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        self.store = store
        self.service = service
        self.limits = (limits or WebLimits()).check()
        self.tiles = api.check_tiles(tiles)
        self.config = api.page_config(tiles=self.tiles, attribution=attribution, title=title)
        self.static_dir = (static_dir or STATIC_DIR).resolve()
        self.public = public
        self.hub = EventHub(self.limits.max_sse_clients, self.limits.sse_backlog)
        self.counts = {"requests": 0, "errors": 0, "refused_connections": 0, "timed_out": 0}
        self._count_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(self.limits.max_connections)
        self._pending: dict[int, tuple[socket.socket, float]] = {}
        self._stop = threading.Event()
        super().__init__(address, MapRequestHandler)
        self._reaper = threading.Thread(target=self._reap, name="webmap-reaper", daemon=True)
        self._reaper.start()

    def count(self, name: str, n: int = 1) -> None:
        with self._count_lock:
            self.counts[name] += n

    # ---- connection cap and request-head deadline -----------------------------------------------
    def process_request(self, request: Any, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            self.count("refused_connections")
            try:
                request.settimeout(1.0)
                request.sendall(
                    b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                    b"Retry-After: 5\r\nConnection: close\r\n\r\n"
                    b'{"error":"too many connections","status":503}'
                )
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def head_started(self, conn: socket.socket) -> None:
        with self._count_lock:
            self._pending[id(conn)] = (conn, time.monotonic() + self.limits.timeout_s)

    def head_done(self, conn: socket.socket) -> None:
        with self._count_lock:
            self._pending.pop(id(conn), None)

    def _reap(self) -> None:
        """Cut off connections whose request head is not complete by its deadline (slow senders)."""
        period = min(0.5, self.limits.timeout_s / 4)
        while not self._stop.wait(period):
            now = time.monotonic()
            with self._count_lock:
                late = [(k, c) for k, (c, t) in self._pending.items() if t < now]
                for k, _ in late:
                    del self._pending[k]
            for _, conn in late:
                self.count("timed_out")
                try:
                    conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def stop(self) -> None:
        self._stop.set()
        self.hub.close()


class MapRequestHandler(BaseHTTPRequestHandler):
    """One request (HTTP/1.0: one request per connection, so the head cap is per request)."""

    server: MapHTTPServer
    server_version = "roadstream-webmap"
    error_content_type = "application/json"

    # ---- reading the request ------------------------------------------------------------------
    def setup(self) -> None:
        self.timeout = self.server.limits.timeout_s  # type: ignore[misc]  # the stdlib's per-class knob
        super().setup()
        self.rfile = _CappedReader(self.rfile, self.server.limits.max_request_bytes)  # type: ignore[assignment]
        self.server.head_started(self.connection)

    def handle_one_request(self) -> None:
        """The stdlib's, with our request-line limit (414) and the head deadline."""
        limit = self.server.limits.max_path + 16  # "GET " + path + " HTTP/1.1\r\n"
        try:
            try:
                self.raw_requestline = self.rfile.readline(limit + 1)
            except http.client.LineTooLong:
                self.raw_requestline = b"x" * (limit + 1)
            if len(self.raw_requestline) > limit:
                self.requestline = self.request_version = self.command = ""
                self.send_error(
                    HTTPStatus.REQUEST_URI_TOO_LONG, f"request line over {self.server.limits.max_path} bytes"
                )
                return
            if not self.raw_requestline:
                self.close_connection = True
                return
            if not self.parse_request():
                return
            if self.request_version == "HTTP/0.9":
                self.send_error(HTTPStatus.BAD_REQUEST, "HTTP/0.9 requests are not served")
                return
            self.server.head_done(self.connection)
            method = getattr(self, "do_" + self.command, None)
            if method is None:
                self.send_error(
                    HTTPStatus.METHOD_NOT_ALLOWED,
                    f"method {self.command[:20]!r} not allowed; the web map takes GET and HEAD",
                )
                return
            method()
            self.wfile.flush()
        except (TimeoutError, ConnectionError, OSError) as exc:
            self.log_error("connection ended: %r", exc)
            self.close_connection = True
        finally:
            self.server.head_done(self.connection)

    # ---- writing the reply --------------------------------------------------------------------
    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """Errors as JSON ``{"error", "status"}`` (also the stdlib's own: bad request line, 431, ...)."""
        self.server.count("errors")
        if self.request_version == "HTTP/0.9":  # the stdlib's default before the request line parsed
            self.request_version = "HTTP/1.0"  # a status line and headers, always
        try:
            short = HTTPStatus(code).phrase
        except ValueError:
            short = "Error"
        text = message or short
        if explain and explain != text:
            text = f"{text}: {explain}"
        body = to_json({"error": text, "status": int(code)}).encode()
        self.close_connection = True
        try:
            self.send_response(code, short)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Connection", "close")
            if code == HTTPStatus.METHOD_NOT_ALLOWED:
                self.send_header("Allow", "GET, HEAD")
            if code == HTTPStatus.SERVICE_UNAVAILABLE:
                self.send_header("Retry-After", "5")
            self._common_headers()
            self.end_headers()
            if self.command != "HEAD" and code >= 200 and code not in (204, 304):
                self.wfile.write(body)
        except OSError:
            pass

    def version_string(self) -> str:
        return self.server_version  # no Python version for a peer to fingerprint

    def _common_headers(self) -> None:
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Cache-Control", "no-store")

    def _send(
        self,
        body: bytes,
        content_type: str,
        status: int = 200,
        head: bool = False,
        extra: dict[str, str] | None = None,
    ) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self._common_headers()
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _json(self, obj: Any, head: bool, content_type: str = "application/json") -> None:
        self._send(to_json(obj).encode(), content_type, head=head)

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def log_error(self, format: str, *args: Any) -> None:
        log.info("%s %s", self.address_string(), format % args)

    # ---- methods ------------------------------------------------------------------------------
    def do_GET(self) -> None:  # the stdlib's naming
        self._dispatch(head=False)

    def do_HEAD(self) -> None:
        self._dispatch(head=True)

    def _refuse_method(self) -> None:
        self.send_error(
            HTTPStatus.METHOD_NOT_ALLOWED,
            f"method {self.command!r} not allowed; the web map takes GET and HEAD",
        )

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _refuse_method

    def _host_ok(self) -> bool:
        if self.server.public:
            return True
        host = (self.headers.get("Host") or "").strip().lower()
        if not host:
            return True  # HTTP/1.0 without Host: no browser sends that
        if host.startswith("["):
            name = host[1:].split("]", 1)[0]
        elif host.count(":") == 1:
            name = host.split(":", 1)[0]
        else:
            name = host
        if name in ("localhost", "localhost."):
            return True
        try:
            return ipaddress.ip_address(name).is_loopback
        except ValueError:
            return False

    def _dispatch(self, head: bool) -> None:
        self.server.count("requests")
        if not self._host_ok():
            self.send_error(
                HTTPStatus.FORBIDDEN,
                f"Host {self.headers.get('Host', '')[:80]!r} is not a loopback "
                "name (DNS-rebinding guard); serve with --http-public for others",
            )
            return
        if (
            self.headers.get("Transfer-Encoding")
            or (self.headers.get("Content-Length") or "0").strip() != "0"
        ):
            self.send_error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "GET and HEAD requests take no body")
            return
        if not self.path.startswith("/"):
            self.send_error(HTTPStatus.BAD_REQUEST, "the request target must be a path starting with '/'")
            return
        parts = urlsplit(self.path)
        try:
            query = parse_qsl(parts.query, keep_blank_values=True, max_num_fields=8)
        except ValueError as exc:
            self.send_error(HTTPStatus.BAD_REQUEST, f"query string: {exc}")
            return
        try:
            self._route(parts.path, dict(query), len(query), head)
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            raise
        except Exception as exc:  # noqa: BLE001 - a bug is a 500 for this request, never a dead server
            log.exception("web map: %s %r failed", self.command, self.path[:200])
            self.send_error(HTTPStatus.INTERNAL_SERVER_ERROR, f"internal error ({type(exc).__name__})")

    def _only(self, query: dict[str, str], n: int, allowed: tuple[str, ...]) -> bool:
        bad = [k for k in query if k not in allowed]
        if bad or n != len(query):
            what = f"unknown query parameter {bad[0][:40]!r}" if bad else "a query parameter given twice"
            self.send_error(
                HTTPStatus.BAD_REQUEST, f"{what}; this path takes: {', '.join(allowed) or 'none'}"
            )
            return False
        return True

    def _route(self, path: str, query: dict[str, str], n: int, head: bool) -> None:
        if path.startswith("/static/"):
            if self._only(query, n, ("v",)):
                self._static(path[len("/static/") :], head)
            return
        if path.startswith("/segment/"):
            if self._only(query, n, ()):
                self._segment(unquote(path[len("/segment/") :]), head)
            return
        simple = {
            "/": self._index,
            "/index.html": self._index,
            "/config.json": self._config,
            "/stats": self._stats,
            "/events": self._events,
        }
        if path in simple:
            if self._only(query, n, ()):
                simple[path](head)
            return
        if path == "/map.geojson":
            if self._only(query, n, ("bbox",)):
                self._geojson(query.get("bbox"), head)
            return
        if path == "/favicon.ico":
            self._send(b"", "image/x-icon", status=204, head=True)
            return
        self.send_error(HTTPStatus.NOT_FOUND, f"no such path {path[:100]!r}; endpoints: {ENDPOINTS}")

    # ---- endpoints ------------------------------------------------------------------------------
    def _csp(self) -> str:
        origin = api.tile_origin(self.server.tiles)
        img = "'self' data:" + (f" {origin}" if origin else "")
        return (
            f"default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src {img}; "
            "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
        )

    def _index(self, head: bool) -> None:
        missing = vendor_missing(self.server.static_dir)
        if missing:
            page = _MISSING_PAGE.format(missing=", ".join(missing), hint=BUILD_HINT).encode()
            self._send(
                page,
                "text/html; charset=utf-8",
                status=503,
                head=head,
                extra={"Content-Security-Policy": "default-src 'none'"},
            )
            return
        body = (self.server.static_dir / "index.html").read_bytes()
        self._send(
            body, "text/html; charset=utf-8", head=head, extra={"Content-Security-Policy": self._csp()}
        )

    def _static(self, rel: str, head: bool) -> None:
        f = _static_file(self.server.static_dir, rel)
        if f is None:
            self.send_error(HTTPStatus.NOT_FOUND, f"no static file {rel[:100]!r}")
            return
        ctype = STATIC_TYPES[f.suffix.lower()]
        self._send(f.read_bytes(), ctype, head=head)

    def _config(self, head: bool) -> None:
        self._json(self.server.config, head)

    def _geojson(self, bbox_text: str | None, head: bool) -> None:
        bbox = None
        if bbox_text is not None:
            try:
                bbox = parse_bbox(bbox_text[:200])
            except ValueError as exc:
                self.send_error(HTTPStatus.BAD_REQUEST, str(exc))
                return
            if not (
                -180 <= bbox[0] <= 180
                and -180 <= bbox[2] <= 180
                and -90 <= bbox[1] <= 90
                and -90 <= bbox[3] <= 90
            ):
                self.send_error(
                    HTTPStatus.BAD_REQUEST,
                    f"bbox {bbox_text[:80]!r}: longitudes must be in [-180, 180] and latitudes in [-90, 90]",
                )
                return
        self._json(map_geojson(self.server.store, bbox), head, "application/geo+json")  # type: ignore[arg-type]

    def _segment(self, key: str, head: bool) -> None:
        if not api.KEY_RE.match(key):
            self.send_error(
                HTTPStatus.BAD_REQUEST,
                f"segment key {key[:80]!r}: expected letters, digits and '-_.:' (e.g. u281z7j5k-060)",
            )
            return
        details = api.segment_details(self.server.store, key)
        if details is None:
            self.send_error(HTTPStatus.NOT_FOUND, f"no map segment {key!r}")
            return
        self._json(details, head)

    def _stats(self, head: bool) -> None:
        svc = self.server.service
        s = dict(svc.stats() if svc is not None else self.server.store.stats())
        s.pop("path", None)  # where the store lives is none of a browser's business
        with self.server._count_lock:
            web = dict(self.server.counts)
        self._json({**s, "web": {**web, **self.server.hub.stats()}}, head)

    def _events(self, head: bool) -> None:
        sse_headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no", "Connection": "close"}
        if head:
            self._send(b"", "text/event-stream", head=True, extra=sse_headers)
            return
        sub = self.server.hub.subscribe()
        if sub is None:
            self.send_error(
                HTTPStatus.SERVICE_UNAVAILABLE,
                f"too many live clients (at most {self.server.hub.max_clients}); try again later",
            )
            return
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("X-Content-Type-Options", "nosniff")
            for k, v in sse_headers.items():
                self.send_header(k, v)
            self.end_headers()
            hello = {"last_id": self.server.hub.last_id, "cells": self.server.store.stats().get("cells")}
            self.wfile.write(
                b"retry: 3000\n\n" + format_event(self.server.hub.last_id, "hello", to_json(hello))
            )
            self.wfile.flush()
            while True:
                item = sub.get(self.server.limits.sse_keepalive_s)
                if item is None:
                    self.wfile.write(b": keepalive\n\n")
                elif item == CLOSED:
                    break
                else:
                    self.wfile.write(format_event(*item))
                self.wfile.flush()
        except OSError:  # the browser went away (or was too slow for the socket timeout)
            pass
        finally:
            self.server.hub.unsubscribe(sub)
            sub.close()


def _static_file(root: Path, rel: str) -> Path | None:
    """The file ``rel`` names inside ``root``, or None: no traversal, no hidden names, known types."""
    rel = unquote(rel)
    if not rel or len(rel) > 200 or "\\" in rel or "\x00" in rel or rel.startswith("/"):
        return None
    segments = rel.split("/")
    if any(not s or s.startswith(".") for s in segments):
        return None
    try:
        f = (root / rel).resolve()
    except (OSError, RuntimeError, ValueError):
        return None
    if not f.is_relative_to(root) or f.suffix.lower() not in STATIC_TYPES or not f.is_file():
        return None
    try:
        if f.stat().st_size > MAX_STATIC_BYTES:
            return None
    except OSError:
        return None
    return f


_MISSING_PAGE = """<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>roadstream web map: not built</title>
</head><body style="font-family: sans-serif; max-width: 46em; margin: 2em auto">
<h1>The web map's browser files are not built</h1>
<p>Missing: <code>{missing}</code> (Leaflet, vendored at build time; nothing is loaded from a CDN).</p>
<p>Build them once in the repository: <code>{hint}</code>, then reload this page.</p>
<p>The JSON endpoints work meanwhile: <a href="/map.geojson">/map.geojson</a>, <a href="/stats">/stats</a>,
<code>/segment/&lt;key&gt;</code>, <code>/events</code> (docs/webmap.md).</p>
</body></html>
"""


class WebMap:
    """A running web map server (its own thread): ``url``, ``port``, ``hub``; ``stop()`` ends it."""

    def __init__(self, server: MapHTTPServer) -> None:
        self.server = server
        self.hub = server.hub
        addr = server.server_address
        host = addr[0].decode() if isinstance(addr[0], bytes) else str(addr[0])
        self.port = int(addr[1])
        self.url = f"http://{'[' + host + ']' if ':' in host else host}:{self.port}/"
        self._thread = threading.Thread(
            target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="webmap-http", daemon=True
        )
        self._stopped = False
        self._thread.start()

    def push(self, keys: list[str]) -> None:
        """Send the segments ``keys`` (just changed) to the live clients; a FleetService listener."""
        if self._stopped or self.hub.clients == 0:
            return
        features = api.changed_features(self.server.store, keys)
        if features:
            self.hub.publish("segments", to_json(feature_collection(features)))

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.server.stop()
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> WebMap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_map(
    store: api.MapReader,
    *,
    http: str = "127.0.0.1:8080",
    public: bool = False,
    service: Any = None,
    tiles: str | None = None,
    attribution: str = "",
    limits: WebLimits | None = None,
    static_dir: Path | None = None,
    title: str = "roadstream fleet map",
) -> WebMap:
    """Start the web map for ``store`` at ``http`` (HOST:PORT); with ``service`` (a FleetService) it is live.

    Raises ConfigError for a bad or non-loopback address (without ``public``), bad limits or tiles,
    or an address in use.
    """
    host, port = parse_http_address(http, public=public)
    try:
        tiles = api.check_tiles(tiles)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        server = MapHTTPServer(
            (host, port),
            store,
            service=service,
            limits=limits,
            tiles=tiles,
            attribution=attribution,
            static_dir=static_dir,
            public=public,
            title=title,
        )
    except OSError as exc:
        raise ConfigError(f"--http {http}: cannot listen there: {exc.strerror or exc}") from None
    web = WebMap(server)
    if service is not None:
        service.add_listener(web.push)
    missing = vendor_missing(server.static_dir)
    if missing:
        log.warning(
            "web map: %s missing: the page cannot draw the map until you run %s (the JSON endpoints work)",
            ", ".join(missing),
            BUILD_HINT,
        )
    return web
