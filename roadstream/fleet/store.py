"""SQLite persistence of the fused map: a restart loses nothing and serves the same map.

Tables (schema version 1):

* ``meta(name, value)``: ``schema_version``, ``fusion`` (the FusionParams as JSON; a store
  opened with other fusion params refuses to load, since its sums were made with these);
* ``cells``: one row per map segment: key, geometry, heading, length and the running
  fusion sums of :class:`~roadstream.fleet.aggregator.MapCell` (the fused values derive
  from them exactly, so the reloaded map is bit-identical);
* ``passes``: one row per fused pass, primary key ``(vehicle, digest)`` (the digest of
  its message, so a pass ingested twice is fused once, also across restarts), with its
  time, start distance, key, IRI, weight, class and confidence: the audit trail.

Every :meth:`MapStore.ingest` call is one transaction (WAL journal, ``synchronous=NORMAL``:
a crashed process loses nothing committed; a power cut may lose the last transaction).

>>> import tempfile, os
>>> path = os.path.join(tempfile.mkdtemp(), "map.sqlite")
>>> seg = {"start": {"latitude": 48.0, "longitude": 11.0}, "end": {"latitude": 48.0009, "longitude": 11.0},
...        "iri": 2.0, "iri_sigma": 0.1, "road_class": "B", "confidence": 0.8, "valid": True, "flags": []}
>>> with MapStore(path) as st:
...     _ = st.ingest([("car1", 1, seg), ("car2", 2, seg), ("car2", 2, seg)])
>>> with MapStore(path) as st:
...     [(c.passes, c.road_class) for c in st.aggregator.sorted_cells()], st.aggregator.counts["fused"]
([(2, 'B')], 2)
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from roadstream.core.errors import ConfigError

from .aggregator import CLASS_LETTERS, Aggregator, FusionParams, IngestResult, MapCell

__all__ = ["SCHEMA_VERSION", "MapStore"]

SCHEMA_VERSION = 1

_CELL_COLS = ("key", "start_lat", "start_lon", "end_lat", "end_lon", "heading", "length_m", "passes", "sw", "swx",
              "swxx", "votes", "sc", "sclg", "first_ns", "last_ns", "vehicles")

_DDL = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cells (
    key TEXT PRIMARY KEY, start_lat REAL, start_lon REAL, end_lat REAL, end_lon REAL, heading REAL,
    length_m REAL, passes INTEGER, sw REAL, swx REAL, swxx REAL, votes TEXT, sc REAL, sclg REAL,
    first_ns INTEGER, last_ns INTEGER, vehicles TEXT, mid_lat REAL, mid_lon REAL);
CREATE INDEX IF NOT EXISTS cells_mid ON cells (mid_lat, mid_lon);
CREATE TABLE IF NOT EXISTS passes (
    vehicle TEXT, digest TEXT, t_ns INTEGER, start_distance REAL, key TEXT, iri REAL, weight REAL,
    road_class TEXT, confidence REAL, PRIMARY KEY (vehicle, digest));
CREATE INDEX IF NOT EXISTS passes_key ON passes (key);
"""


class MapStore:
    """The fused map in memory (``aggregator``) backed by an SQLite file; thread-safe.

    ``MapStore(path)`` creates or reopens the file and reloads every map segment and the
    ids of the passes already fused. Close it (or use ``with``); ``close()`` is safe twice.
    """

    def __init__(self, path: str | Path, params: FusionParams | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_DDL)
        self._closed = False
        stored = dict(self._db.execute("SELECT name, value FROM meta").fetchall())
        if stored:
            if int(stored.get("schema_version", 0)) != SCHEMA_VERSION:
                raise ConfigError(f"map store {str(self.path)!r}: schema version {stored.get('schema_version')}, "
                                  f"this roadstream reads {SCHEMA_VERSION}")
            saved = FusionParams(**json.loads(stored["fusion"]))
            if params is not None and params != saved:
                raise ConfigError(f"map store {str(self.path)!r} was built with fusion params {saved.to_dict()}, "
                                  f"not {params.to_dict()}; use another file or the same params")
            params = saved
        else:
            params = params or FusionParams()
            with self._db:
                self._db.execute("BEGIN")
                self._db.executemany("INSERT INTO meta VALUES (?, ?)",
                                     [("schema_version", str(SCHEMA_VERSION)),
                                      ("fusion", json.dumps(params.to_dict(), sort_keys=True))])
        self.aggregator = Aggregator(params)
        self._load()

    def _load(self) -> None:
        agg = self.aggregator
        for row in self._db.execute(f"SELECT {', '.join(_CELL_COLS)} FROM cells ORDER BY key"):
            d = dict(zip(_CELL_COLS, row))
            d["votes"] = [float(v) for v in json.loads(d["votes"])]
            d["vehicles"] = set(json.loads(d["vehicles"]))
            agg.add_cell(MapCell(**d))
        n = 0
        for vehicle, digest in self._db.execute("SELECT vehicle, digest FROM passes"):
            agg.mark_seen(vehicle, digest)
            n += 1
        agg.counts["fused"] = n
        agg.counts["created"] = len(agg.cells)

    @staticmethod
    def _cell_row(c: MapCell) -> tuple[Any, ...]:
        return (c.key, c.start_lat, c.start_lon, c.end_lat, c.end_lon, c.heading, c.length_m, c.passes, c.sw, c.swx,
                c.swxx, json.dumps(c.votes), c.sc, c.sclg, c.first_ns, c.last_ns, json.dumps(sorted(c.vehicles)),
                c.mid_lat, c.mid_lon)

    def ingest(self, items: Iterable[tuple[str, int, Mapping[str, Any]]]) -> list[IngestResult]:
        """Fuse ``(vehicle, log_time_ns, segment message)`` items and commit them in one transaction."""
        with self._lock:
            results = self.aggregator.ingest_many(items)
            touched = {r.key for r in results if r.status == "fused" and r.key is not None}
            if not touched:
                return results
            rows = [self._cell_row(self.aggregator.cells[k]) for k in sorted(touched)]
            passes = [r.pass_row for r in results if r.pass_row is not None]
            self._db.execute("BEGIN")
            try:
                self._db.executemany(f"INSERT OR REPLACE INTO cells ({', '.join(_CELL_COLS)}, mid_lat, mid_lon) "
                                     f"VALUES ({', '.join('?' * (len(_CELL_COLS) + 2))})", rows)
                self._db.executemany("INSERT OR IGNORE INTO passes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", passes)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            return results

    def cells(self) -> list[MapCell]:
        with self._lock:
            return self.aggregator.sorted_cells()

    def cell(self, key: str) -> MapCell | None:
        with self._lock:
            return self.aggregator.cells.get(key)

    def in_bbox(self, min_lon: float, min_lat: float, max_lon: float, max_lat: float) -> list[MapCell]:
        with self._lock:
            return self.aggregator.in_bbox(min_lon, min_lat, max_lon, max_lat)

    def passes_of(self, key: str) -> list[dict[str, Any]]:
        """The fused passes of one map segment (the audit trail), oldest first."""
        with self._lock:
            rows = self._db.execute("SELECT vehicle, t_ns, start_distance, iri, weight, road_class, confidence "
                                    "FROM passes WHERE key = ? ORDER BY t_ns, vehicle", (key,)).fetchall()
        names = ("vehicle", "t_ns", "start_distance", "iri", "weight", "road_class", "confidence")
        return [dict(zip(names, r)) for r in rows]

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {**self.aggregator.stats(), "path": str(self.path),
                    "classes": {k: sum(1 for c in self.aggregator.cells.values() if c.road_class == k)
                                for k in CLASS_LETTERS}}

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._db.close()

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
