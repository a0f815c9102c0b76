"""SQLite persistence of the fused map: a restart loses nothing and serves the same map.

Tables (schema version 2; a version-1 file is migrated in place when opened):

* ``meta(name, value)``: ``schema_version``, ``fusion`` (the FusionParams as JSON; a store
  opened with other fusion params refuses to load, since its sums were made with these);
* ``cells``: one row per map segment: key, geometry, heading, length and the running
  fusion sums of :class:`~roadstream.fleet.aggregator.MapCell` (the fused values derive
  from them exactly, so the reloaded map is bit-identical);
* ``passes``: one row per fused pass, primary key ``(vehicle, digest)`` (the digest of
  its message, so a pass ingested twice is fused once, also across restarts), with its
  time, start distance, key, and its IRI, iri_sigma, class, confidence and Gd(n0) as the
  vehicle reported them (raw), then the weight and calibration factor it was fused with:
  the audit trail, and what a recalibration re-fuses;
* ``calibration``: one row per calibrated vehicle (:mod:`roadstream.fleet.calibration`):
  factor, sigma, passes, method, spread, when;
* ``reference``: segments of known IRI (a survey) that anchor the calibration.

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
import math
import sqlite3
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from roadstream.core.errors import ConfigError

from .aggregator import CLASS_LETTERS, Aggregator, FusionParams, IngestResult, MapCell, RawPass
from .calibration import VehicleCalibration, fit_calibration

__all__ = ["SCHEMA_VERSION", "MapStore"]

SCHEMA_VERSION = 2

_CELL_COLS = ("key", "start_lat", "start_lon", "end_lat", "end_lon", "heading", "length_m", "passes", "sw", "swx",
              "swxx", "votes", "sc", "sclg", "first_ns", "last_ns", "vehicles")

# the order of RawPass's fields, then weight and factor (IngestResult.pass_row)
_PASS_COLS = ("vehicle", "digest", "t_ns", "start_distance", "key", "iri", "iri_sigma", "road_class", "confidence",
              "gq_n0", "weight", "factor")

_DDL = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cells (
    key TEXT PRIMARY KEY, start_lat REAL, start_lon REAL, end_lat REAL, end_lon REAL, heading REAL,
    length_m REAL, passes INTEGER, sw REAL, swx REAL, swxx REAL, votes TEXT, sc REAL, sclg REAL,
    first_ns INTEGER, last_ns INTEGER, vehicles TEXT, mid_lat REAL, mid_lon REAL);
CREATE INDEX IF NOT EXISTS cells_mid ON cells (mid_lat, mid_lon);
CREATE TABLE IF NOT EXISTS passes (
    vehicle TEXT, digest TEXT, t_ns INTEGER, start_distance REAL, key TEXT, iri REAL, weight REAL,
    road_class TEXT, confidence REAL, iri_sigma REAL, gq_n0 REAL, factor REAL DEFAULT 1.0,
    PRIMARY KEY (vehicle, digest));
CREATE INDEX IF NOT EXISTS passes_key ON passes (key);
CREATE TABLE IF NOT EXISTS calibration (
    vehicle TEXT PRIMARY KEY, factor REAL, sigma REAL, passes INTEGER, method TEXT, spread REAL, updated_ns INTEGER);
CREATE TABLE IF NOT EXISTS reference (key TEXT PRIMARY KEY, iri REAL, source TEXT);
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
            if int(stored.get("schema_version", 0)) == 1:
                self._migrate_from_1()
            elif int(stored.get("schema_version", 0)) != SCHEMA_VERSION:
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
        agg.calibration = self.calibration()

    def _migrate_from_1(self) -> None:
        """Schema 1 -> 2: the raw iri_sigma (1/sqrt(weight): exact, the floor is idempotent), gq_n0, factor."""
        self._db.execute("BEGIN")
        try:
            for col, typ in (("iri_sigma", "REAL"), ("gq_n0", "REAL"), ("factor", "REAL DEFAULT 1.0")):
                self._db.execute(f"ALTER TABLE passes ADD COLUMN {col} {typ}")
            rows = self._db.execute("SELECT vehicle, digest, weight FROM passes").fetchall()
            self._db.executemany("UPDATE passes SET iri_sigma = ?, factor = 1.0 WHERE vehicle = ? AND digest = ?",
                                 [(1.0 / w ** 0.5 if w and w > 0 else None, v, d) for v, d, w in rows])
            self._db.execute("UPDATE meta SET value = ? WHERE name = 'schema_version'", (str(SCHEMA_VERSION),))
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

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
                self._db.executemany(f"INSERT OR IGNORE INTO passes ({', '.join(_PASS_COLS)}) "
                                     f"VALUES ({', '.join('?' * len(_PASS_COLS))})", passes)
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
        """The fused passes of one map segment (the audit trail), oldest first.

        ``iri``, ``road_class`` and ``gq_n0`` are as the vehicle reported them (raw); ``factor`` is
        the calibration factor the pass was fused with (calibrated IRI = factor * iri).
        """
        names = ("vehicle", "t_ns", "start_distance", "iri", "weight", "road_class", "confidence", "iri_sigma",
                 "gq_n0", "factor")
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(names)} FROM passes WHERE key = ? ORDER BY t_ns, vehicle",
                                    (key,)).fetchall()
        return [dict(zip(names, r)) for r in rows]

    # ---- calibration ----------------------------------------------------------------------
    def raw_passes(self) -> list[RawPass]:
        """Every fused pass as reported, in a fixed order (time, vehicle, digest)."""
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(RawPass._fields)} FROM passes "
                                    "ORDER BY t_ns, vehicle, digest").fetchall()
        return [RawPass(*r) for r in rows]

    def reference(self) -> dict[str, float]:
        """Segments of known IRI: key -> IRI (m/km)."""
        with self._lock:
            return {k: v for k, v in self._db.execute("SELECT key, iri FROM reference")}

    def set_reference(self, items: Iterable[tuple[str, float, str]], replace: bool = True) -> int:
        """Store ``(key, iri, source)`` reference segments (all replaced unless ``replace=False``)."""
        rows = []
        for key, iri, source in items:
            if key not in self.aggregator.cells:
                raise ConfigError(f"map store: reference segment {key!r} is not a segment of this map")
            if not (isinstance(iri, (int, float)) and iri > 0 and iri < float("inf")):
                raise ConfigError(f"map store: reference segment {key!r}: iri must be a positive number, got {iri!r}")
            rows.append((key, float(iri), str(source)))
        with self._lock:
            self._db.execute("BEGIN")
            if replace:
                self._db.execute("DELETE FROM reference")
            self._db.executemany("INSERT OR REPLACE INTO reference VALUES (?, ?, ?)", rows)
            self._db.execute("COMMIT")
        return len(rows)

    def calibration(self) -> dict[str, VehicleCalibration]:
        """The stored per-vehicle factors (vehicles without one are absent: factor 1)."""
        with self._lock:
            rows = self._db.execute("SELECT vehicle, factor, sigma, passes, method, spread FROM calibration "
                                    "ORDER BY vehicle").fetchall()
        return {r[0]: VehicleCalibration(r[0], r[1], _nan(r[2]), r[3], r[4], _nan(r[5])) for r in rows}

    def calibrate(self, *, min_passes: int = 3, relative: bool = False) -> dict[str, VehicleCalibration]:
        """Fit every vehicle's factor from the passes and the reference, store it and re-fuse the map."""
        with self._lock:
            raw = self.raw_passes()
            cal = fit_calibration(((p.vehicle, p.key, p.iri) for p in raw), self.reference(),
                                  min_passes=min_passes, relative=relative)
            self.set_calibration(cal.values(), _raw=raw)
            return cal

    def set_calibration(self, cals: Iterable[VehicleCalibration], *, updated_ns: int = 0,
                        _raw: list[RawPass] | None = None) -> None:
        """Replace the per-vehicle factors and re-fuse every pass with them, in one transaction.

        A vehicle absent from ``cals`` (or with method ``none``) gets factor 1.
        """
        cals = [c for c in cals if c.method != "none"]
        with self._lock:
            raw = _raw if _raw is not None else self.raw_passes()
            agg = self.aggregator
            old_cal, old_cells = dict(agg.calibration), {k: _copy_cell(c) for k, c in agg.cells.items()}
            agg.calibration = {c.vehicle: c for c in cals}
            try:
                applied = agg.rebuild(raw)
                self._db.execute("BEGIN")
                try:
                    self._db.execute("DELETE FROM calibration")
                    self._db.executemany("INSERT INTO calibration VALUES (?, ?, ?, ?, ?, ?, ?)",
                                         [(c.vehicle, c.factor, _null(c.sigma), c.passes, c.method, _null(c.spread),
                                           int(updated_ns)) for c in cals])
                    self._db.executemany("UPDATE passes SET weight = ?, factor = ? WHERE vehicle = ? AND digest = ?",
                                         [(w, f, p.vehicle, p.digest) for p, (w, f) in zip(raw, applied)])
                    self._db.executemany(f"INSERT OR REPLACE INTO cells ({', '.join(_CELL_COLS)}, mid_lat, mid_lon) "
                                         f"VALUES ({', '.join('?' * (len(_CELL_COLS) + 2))})",
                                         [self._cell_row(c) for c in agg.sorted_cells()])
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
            except BaseException:
                agg.calibration, agg.cells = old_cal, old_cells
                raise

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


def _nan(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _null(v: float) -> float | None:
    return None if math.isnan(v) else v


def _copy_cell(c: MapCell) -> MapCell:
    import copy

    return copy.deepcopy(c)
