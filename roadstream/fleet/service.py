"""The fleet aggregator service (``roadstream fleet``): Zenoh in, fused map out.

* subscribes to ``roadstream/@v1/vehicle/*/segments`` (the vehicle id is the key's 4th
  chunk); messages are queued by the Zenoh callback and fused by one worker thread in
  batches, each batch one SQLite transaction (:class:`~roadstream.fleet.store.MapStore`);
* serves the map on the queryable ``roadstream/@v1/map/**``:

  ========================================  ================================================
  selector                                  reply (JSON)
  ========================================  ================================================
  ``roadstream/@v1/map/cell/<key>``         one ``roadstream.MapCell``
  ``roadstream/@v1/map/cells[?bbox=W,S,E,N]``  ``{"cells": [MapCell, ...]}`` (all, or in the box)
  ``roadstream/@v1/map/geojson[?bbox=...]`` a GeoJSON FeatureCollection
  ``roadstream/@v1/map/stats``              counts: cells, fused, duplicate, rejected, ...
  ``roadstream/@v1/map/calibration``        ``{"vehicles": [{vehicle, factor, sigma, passes, method, spread}]}``
  ``roadstream/@v1/map/**``                 the GeoJSON reply, on key ``.../map/geojson``
  ========================================  ================================================

  ``bbox`` is in GeoJSON order: min longitude, min latitude, max longitude, max latitude;
* optionally rewrites a GeoJSON file every ``export_every_s`` seconds when the map changed
  (and always on ``stop()``);
* tells its listeners (:meth:`FleetService.add_listener`) which map segments each batch
  changed, after the batch is committed: the web map (:mod:`roadstream.fleet.web`) pushes them
  to the browsers (``roadstream fleet ... --http 127.0.0.1:8080``, docs/webmap.md).

What it accepts is limited per vehicle (:class:`IngestLimits`, docs/SECURITY.md): a segment
message larger than ``max_payload_bytes``, from a key whose vehicle id is not a plain id, or
beyond the vehicle's token bucket (``rate_per_s`` sustained, ``burst`` at once) is dropped in
the Zenoh callback and counted (``map/stats``: ``refused_size``, ``refused_key``,
``refused_rate``, ``refused_queue``). Who may publish under which vehicle id is the ACL's job
(mutual TLS, certificate common name = vehicle id: ``config/security/acl.json5``).

The service never reads a clock inside the fusion: a segment's time is the Zenoh sample's
timestamp when the publisher sets one, else the time it arrived (``clock``, injectable).

>>> from roadstream.fleet.service import parse_bbox
>>> parse_bbox("11.5,48.1,11.6,48.2")
(11.5, 48.1, 11.6, 48.2)
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roadstream.core.errors import ConfigError

from .geojson import cell_feature, feature_collection, write_geojson
from .store import MapStore, open_store

__all__ = ["MAP_PREFIX", "SEGMENTS_KEY", "FleetService", "IngestLimits", "map_geojson", "parse_bbox", "query_map"]

log = logging.getLogger("roadstream.fleet")

MAP_PREFIX = "roadstream/@v1/map"
SEGMENTS_KEY = "roadstream/@v1/vehicle/*/segments"
VEHICLE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


@dataclass(frozen=True)
class IngestLimits:
    """Per-vehicle limits on segment messages (a car makes about one per 100 m: < 1/s).

    ``rate_per_s <= 0`` turns the token bucket off; ``max_vehicles`` buckets are kept at most.
    """

    max_payload_bytes: int = 64 * 1024
    rate_per_s: float = 50.0
    burst: float = 500.0
    max_vehicles: int = 10_000
    max_queue: int = 100_000


def parse_bbox(text: str) -> tuple[float, float, float, float]:
    """``"W,S,E,N"`` (degrees) -> (min_lon, min_lat, max_lon, max_lat); ValueError names what is wrong."""
    parts = [p for p in text.replace(";", ",").split(",") if p.strip()]
    try:
        w, s, e, n = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"bbox {text!r}: expected 4 numbers 'min_lon,min_lat,max_lon,max_lat'") from None
    if not (w <= e and s <= n):
        raise ValueError(f"bbox {text!r}: min must not exceed max (order: min_lon,min_lat,max_lon,max_lat)")
    return w, s, e, n


def map_geojson(store: MapStore, bbox: tuple[float, float, float, float] | None = None) -> dict[str, Any]:
    """The fused map (or the part in ``bbox``) as a FeatureCollection, features sorted by key."""
    cells = store.in_bbox(*bbox) if bbox is not None else store.cells()
    return feature_collection([cell_feature(c.to_message()) for c in cells])


class FleetService:
    """Subscriber + queryable + periodic GeoJSON export around one :class:`MapStore`.

    ``FleetService(store, session).start()``; ``stop()`` drains the queue, writes the
    GeoJSON (if configured) and undeclares (safe twice). ``wait_for(n)`` blocks until
    ``n`` segment messages were handled (fused, duplicate or rejected): for tests and the demo.
    """

    def __init__(self, store: MapStore, session: Any, *, geojson_path: str | Path | None = None,
                 export_every_s: float = 0.0, batch_max: int = 500,
                 clock: Callable[[], int] = time.time_ns, limits: IngestLimits | None = None) -> None:
        from roadstream.io.zenoh_session import RateLimiter

        self.store = store
        self.limits = limits or IngestLimits()
        self._limiter = RateLimiter(self.limits.rate_per_s, self.limits.burst, self.limits.max_vehicles)
        self._refused = {"refused_size": 0, "refused_key": 0, "refused_rate": 0, "refused_queue": 0}
        self.session = session
        self.geojson_path = Path(geojson_path) if geojson_path else None
        self.export_every_s = export_every_s
        self.batch_max = batch_max
        self.clock = clock
        self._queue: queue.Queue[tuple[str, int, bytes] | None] = queue.Queue()
        self._handled = 0
        self._errors = 0
        self._cond = threading.Condition()
        self._sub: Any = None
        self._qbl: Any = None
        self._worker: threading.Thread | None = None
        self._dirty = False
        self._last_export = 0.0
        self._stopped = False
        self._listeners: list[Callable[[list[str]], None]] = []

    def add_listener(self, fn: Callable[[list[str]], None]) -> None:
        """Call ``fn(keys)`` (in the ingest thread) with the sorted keys of the segments each batch changed.

        Called after the batch's transaction committed, so ``store.cell(key)`` already serves the new values.
        A listener must be quick (it delays the next batch); one that raises is logged and kept.
        """
        self._listeners.append(fn)

    def _notify(self, keys: list[str]) -> None:
        for fn in list(self._listeners):
            try:
                fn(keys)
            except Exception:  # noqa: BLE001 - a broken listener must not stop the fusion
                log.exception("fleet: map listener %r failed", fn)

    # ---- lifecycle ----------------------------------------------------------------------
    def start(self) -> FleetService:
        self._worker = threading.Thread(target=self._work, name="fleet-ingest", daemon=True)
        self._worker.start()
        # the subscriber first: a peer that sees the queryable also has the subscriber's route
        self._sub = self.session.declare_subscriber(SEGMENTS_KEY, self._on_sample)
        self._qbl = self.session.declare_queryable(f"{MAP_PREFIX}/**", self._on_query)
        return self

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        for h in (self._qbl, self._sub):
            if h is not None:
                try:
                    h.undeclare()
                except Exception:  # noqa: BLE001 - the session may be closed already
                    pass
        self._queue.put(None)
        if self._worker is not None:
            self._worker.join(timeout=30)
        self.export()

    def __enter__(self) -> FleetService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def handled(self) -> int:
        return self._handled

    def wait_for(self, n: int, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while self._handled < n:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    # ---- ingest -------------------------------------------------------------------------
    def _refuse(self, what: str, vehicle: str) -> None:
        with self._cond:
            self._refused[what] += 1
            self._handled += 1
            self._cond.notify_all()
        if self._refused[what] in (1, 10, 100, 1000) or self._refused[what] % 10_000 == 0:
            log.warning("fleet: %s (vehicle %r): %d so far", what, vehicle[:64], self._refused[what])

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        parts = key.split("/")
        vehicle = parts[3] if len(parts) > 4 else "?"
        if not VEHICLE_ID.match(vehicle):
            self._refuse("refused_key", vehicle)
            return
        if len(sample.payload) > self.limits.max_payload_bytes:
            self._refuse("refused_size", vehicle)
            return
        if not self._limiter.allow(vehicle):
            self._refuse("refused_rate", vehicle)
            return
        if self._queue.qsize() >= self.limits.max_queue:
            self._refuse("refused_queue", vehicle)
            return
        t_ns = None
        ts = getattr(sample, "timestamp", None)
        if ts is not None:
            try:
                t_ns = int(ts.get_time().timestamp() * 1e9)
            except Exception:  # noqa: BLE001 - an odd timestamp falls back to arrival time
                t_ns = None
        self._queue.put((vehicle, t_ns if t_ns is not None else self.clock(), sample.payload.to_bytes()))

    def _work(self) -> None:
        done = False
        while not done:
            item = self._queue.get()
            batch = []
            while item is not None:
                batch.append(item)
                if len(batch) >= self.batch_max:
                    break
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            if item is None:
                done = True
            if batch:
                self._ingest(batch)
            self._maybe_export()

    def _ingest(self, batch: list[tuple[str, int, bytes]]) -> None:
        items = []
        bad = 0
        from .passes import SegmentError, decode_segment

        for vehicle, t_ns, payload in batch:
            try:  # bounded size and nesting: a hostile payload is one counted rejection, never a dead worker
                items.append((vehicle, t_ns, decode_segment(payload)))
            except SegmentError as exc:
                bad += 1
                log.warning("fleet: vehicle %r: unreadable segment message: %s", vehicle, exc)
        changed: list[str] = []
        try:
            results = self.store.ingest(items)
            changed = sorted({r.key for r in results if r.status == "fused" and r.key is not None})
            self._dirty = self._dirty or bool(changed)
        except Exception as exc:  # noqa: BLE001 - the service keeps serving; the batch is reported
            log.error("fleet: ingest of %d messages failed: %s", len(items), exc)
            bad += len(items)
        if changed:
            self._notify(changed)  # before wait_for() returns: whoever waits for a pass sees it pushed
        with self._cond:
            self._handled += len(batch)
            self._errors += bad
            self._cond.notify_all()

    def _maybe_export(self) -> None:
        if self.geojson_path is None or self.export_every_s <= 0 or not self._dirty:
            return
        now = time.monotonic()
        if now - self._last_export >= self.export_every_s:
            self.export()

    def export(self) -> Path | None:
        """Write the GeoJSON file now (when a path is configured)."""
        if self.geojson_path is None:
            return None
        self._last_export = time.monotonic()
        self._dirty = False
        return write_geojson(self.geojson_path, map_geojson(self.store))

    def stats(self) -> dict[str, Any]:
        with self._cond:
            refused = dict(self._refused)
        return {**self.store.stats(), "handled": self._handled, "unreadable": self._errors,
                "queued": self._queue.qsize(), **refused}

    # ---- queries ------------------------------------------------------------------------
    def answer(self, key: str, params: dict[str, str]) -> tuple[str, Any]:
        """(reply key, JSON body) for a selector: see the module docstring."""
        rest = key[len(MAP_PREFIX):].strip("/") if key.startswith(MAP_PREFIX) else ""
        bbox = parse_bbox(params["bbox"]) if params.get("bbox") else None
        if rest.startswith("cell/") and "*" not in rest:
            k = rest[len("cell/"):]
            cell = self.store.cell(k)
            if cell is None:
                raise KeyError(f"no map segment {k!r}")
            return f"{MAP_PREFIX}/cell/{k}", cell.to_message()
        if rest == "cells":
            cells = self.store.in_bbox(*bbox) if bbox else self.store.cells()
            return f"{MAP_PREFIX}/cells", {"cells": [c.to_message() for c in cells]}
        if rest == "stats":
            return f"{MAP_PREFIX}/stats", self.stats()
        if rest == "calibration":
            return f"{MAP_PREFIX}/calibration", {"vehicles": [c.to_dict() for c in self.store.calibration().values()]}
        if rest in ("geojson", "**", "*", ""):
            return f"{MAP_PREFIX}/geojson", map_geojson(self.store, bbox)
        raise KeyError(f"unknown map selector {key!r}; known: {MAP_PREFIX}/cell/<key>, {MAP_PREFIX}/cells, "
                       f"{MAP_PREFIX}/geojson, {MAP_PREFIX}/stats, {MAP_PREFIX}/calibration "
                       "(bbox=min_lon,min_lat,max_lon,max_lat)")

    def _on_query(self, query: Any) -> None:
        import zenoh

        key = str(query.key_expr)
        params = {}
        try:
            for name in ("bbox",):
                v = query.parameters.get(name)
                if v:
                    params[name] = str(v)
            reply_key, body = self.answer(key, params)
            query.reply(reply_key, json.dumps(body, allow_nan=False),
                        encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(_reply_schema(reply_key)))
        except (KeyError, ValueError) as exc:
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            query.reply_err(json.dumps({"error": str(msg)}))


def _reply_schema(reply_key: str) -> str:
    last = reply_key.rsplit("/", 1)[-1]
    if "/cell" in reply_key:
        return "roadstream.MapCell"
    return {"geojson": "application/geo+json", "calibration": "roadstream.Calibration"}.get(last, "roadstream.MapStats")


def query_map(session: Any, selector: str, timeout: float = 5.0) -> Any:
    """Ask the aggregator: the decoded JSON of the first reply; raises LookupError with the error reply."""
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        raise LookupError(json.loads(reply.err.payload.to_bytes()).get("error", "error reply"))
    raise TimeoutError(f"no reply to {selector!r} within {timeout} s (is `roadstream fleet` running?)")


def run_service(db: str | Path, *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (),
                mode: str = "peer", geojson: str | Path | None = None, export_every_s: float = 5.0,
                multicast: bool = False, stop: threading.Event | None = None,
                security: dict[str, Any] | None = None, limits: IngestLimits | None = None,
                web: dict[str, Any] | None = None) -> int:
    """``roadstream fleet``: run until SIGINT/SIGTERM (or ``stop`` is set). Returns an exit code.

    ``security``: ZenohSettings fields from ``zenoh_session.security_from_args`` (mTLS, ACL, config file);
    ``limits``: the per-vehicle :class:`IngestLimits`; ``web``: serve the web map too, with these
    :func:`roadstream.fleet.web.server.serve_map` keyword arguments (``http="127.0.0.1:8080"``, ...).
    """
    import signal

    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session, with_security

    if not listen and not connect and not multicast and not (security or {}).get("config_file"):
        raise ConfigError("roadstream fleet: give --listen or --connect endpoints (or --multicast, --zenoh-config)")
    settings = with_security(ZenohSettings(mode=mode, listen=tuple(listen), connect=tuple(connect),
                                           scouting_multicast=multicast), dict(security or {}))
    store = open_store(db)
    try:
        session = open_session(settings)
    except BaseException:
        store.close()
        raise
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    svc = FleetService(store, session, geojson_path=geojson, export_every_s=export_every_s, limits=limits)
    http_server = None
    try:
        if web is not None:
            from .web.server import serve_map

            http_server = serve_map(store, service=svc, **web)  # a bad address: refused before the start
        svc.start()
        s = store.stats()
        print(f"roadstream fleet: {s['cells']} map segments from {s['fused']} passes in {s.get('path', '?')}; serving "
              f"{MAP_PREFIX}/** (listen {list(listen)}, connect {list(connect)})", flush=True)
        if http_server is not None:
            print(f"roadstream fleet: web map on {http_server.url}", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        if http_server is not None:
            http_server.stop()
        svc.stop()
        session.close()
        store.close()
        for sig, prev in previous.items():
            signal.signal(sig, prev)
    s = svc.stats()
    print(f"roadstream fleet: stopped; {s['cells']} map segments, {s['fused']} passes fused, "
          f"{s['duplicate']} duplicates, {s['rejected']} rejected", flush=True)
    return 0
