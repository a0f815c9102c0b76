"""SQLite persistence of the fused map: a restart loses nothing and serves the same map.

Tables (schema version 3; version-1 and -2 files are migrated in place when opened):

* ``meta(name, value)``: ``schema_version``, ``fusion`` (the FusionParams as JSON; a store
  opened with other fusion params refuses to load, since its sums were made with these),
  ``generation`` (+1 at every write transaction) and ``calibration_gen`` (+1 at every
  recalibration);
* ``cells``: one row per map segment: key, geometry, heading, length and the fusion sums of
  :class:`~roadstream.fleet.aggregator.MapCell` (the fused values derive from them exactly, so
  the reloaded map is bit-identical), the number of outlier vehicles left out, ``gen``;
* ``contrib``: one row per (map segment, vehicle): that vehicle's sums
  (:class:`~roadstream.fleet.aggregator.VehicleContrib`), what the next pass is fused with;
* ``passes``: one row per fused pass, primary key ``(vehicle, digest)`` (the digest of
  its message, so a pass ingested twice is fused once, also across restarts), with its
  time, start distance, key, and its IRI, iri_sigma, class, confidence and Gd(n0) as the
  vehicle reported them (raw), then the weight and calibration factor it was fused with:
  the audit trail, and what a recalibration re-fuses;
* ``calibration``: one row per calibrated vehicle (:mod:`roadstream.fleet.calibration`):
  factor, sigma, passes, method, spread, when;
* ``reference``: segments of known IRI (a survey) that anchor the calibration.

One writer per store: a writing ``MapStore`` holds an exclusive lock on ``<db>.lock`` (flock;
released by the OS if the process dies) and a second one, in this process or another, gets a
:class:`ConfigError` naming the holder's pid (``lock_timeout_s`` waits for it, e.g. a restart
while the old process finishes). ``MapStore(path, readonly=True)`` reads beside the writer
(``refresh()`` catches up). Even so, every write is one ``BEGIN IMMEDIATE`` transaction that
first catches up with whatever another connection committed (``generation``), then does its
read-modify-write: two writers that bypass the lock lose no update.

Every :meth:`MapStore.ingest` call is one transaction (WAL journal, ``synchronous=NORMAL``:
a crashed process loses nothing committed; a power cut may lose the last transaction). The
map in memory changes with the database only: a bad pass is rejected on its own (counted,
the rest of the batch goes in), and if the transaction fails (disk full, I/O error) the map in
memory is reloaded from the database, so what the store serves and what a restart serves are
the same, and a redelivery of the failed batch is fused then, not taken for a duplicate. A
pass whose ``ingest`` returned ``fused`` is committed (acknowledged): a restart keeps it, and
a redelivery of it is a duplicate.

Many aggregators writing into one map need the PostgreSQL store (:mod:`roadstream.fleet.store_pg`, same
API, docs/fleet_pg.md): :func:`open_store` returns a :class:`MapStore` for a file path and a
``PgMapStore`` for a ``postgresql://`` URL.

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
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from roadstream.core.errors import ConfigError

from .aggregator import (
    CLASS_LETTERS,
    Aggregator,
    FusionParams,
    IngestResult,
    MapCell,
    PassLimits,
    RawPass,
    VehicleContrib,
)
from .calibration import VehicleCalibration, fit_calibration
from .rows import (
    CELL_COLS,
    CONTRIB_COLS,
    PASS_COLS,
    SQL_CALIBRATION,
    calibration_from_row,
    calibration_row,
    cell_from_row,
    cell_values,
    nan_of,
    null_of,
)

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no writer lock (the transactions still lose nothing)
    fcntl = None  # type: ignore[assignment]

__all__ = ["SCHEMA_VERSION", "MapStore", "mask_url", "open_store"]

SCHEMA_VERSION = 3

# the row codec both stores share (roadstream.fleet.rows): the tables' columns, segments and calibrations
_CELL_COLS, _PASS_COLS, _CONTRIB_COLS = CELL_COLS, PASS_COLS, CONTRIB_COLS

_DDL = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cells (
    key TEXT PRIMARY KEY, start_lat REAL, start_lon REAL, end_lat REAL, end_lon REAL, heading REAL,
    length_m REAL, passes INTEGER, sw REAL, swx REAL, swxx REAL, votes TEXT, sc REAL, sclg REAL,
    first_ns INTEGER, last_ns INTEGER, vehicles TEXT, mid_lat REAL, mid_lon REAL, trimmed INTEGER DEFAULT 0,
    gen INTEGER DEFAULT 0);
CREATE INDEX IF NOT EXISTS cells_mid ON cells (mid_lat, mid_lon);
CREATE TABLE IF NOT EXISTS passes (
    vehicle TEXT, digest TEXT, t_ns INTEGER, start_distance REAL, key TEXT, iri REAL, weight REAL,
    road_class TEXT, confidence REAL, iri_sigma REAL, gq_n0 REAL, factor REAL DEFAULT 1.0,
    gen INTEGER DEFAULT 0, PRIMARY KEY (vehicle, digest));
CREATE INDEX IF NOT EXISTS passes_key ON passes (key);
CREATE TABLE IF NOT EXISTS contrib (
    key TEXT, vehicle TEXT, win INTEGER, n INTEGER, m INTEGER, passes INTEGER, cur TEXT, hist TEXT,
    first_ns INTEGER, last_ns INTEGER, gen INTEGER DEFAULT 0, PRIMARY KEY (key, vehicle));
CREATE TABLE IF NOT EXISTS calibration (
    vehicle TEXT PRIMARY KEY, factor REAL, sigma REAL, passes INTEGER, method TEXT, spread REAL,
    updated_ns INTEGER);
CREATE TABLE IF NOT EXISTS reference (key TEXT PRIMARY KEY, iri REAL, source TEXT);
"""

_DDL_GEN = """
CREATE INDEX IF NOT EXISTS cells_gen ON cells (gen);
CREATE INDEX IF NOT EXISTS passes_gen ON passes (gen);
CREATE INDEX IF NOT EXISTS contrib_gen ON contrib (gen);
"""


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


class MapStore:
    """The fused map in memory (``aggregator``) backed by an SQLite file; thread-safe.

    ``MapStore(path)`` creates or reopens the file and reloads every map segment and the
    ids of the passes already fused. Close it (or use ``with``); ``close()`` is safe twice.
    ``limits`` (:class:`PassLimits`) bound what a pass may hold; ``clock`` (int ns) is the
    arrival clock of the new-segment rate windows.
    """

    def __init__(self, path: str | Path, params: FusionParams | None = None, *, readonly: bool = False,
                 limits: PassLimits | None = None, clock: Callable[[], int] = time.time_ns,
                 lock_timeout_s: float = 0.0) -> None:
        self.path = Path(path)
        self.readonly = bool(readonly)
        self.clock = clock
        self._lock = threading.RLock()
        self._closed = True
        self._lockfile: Any = None
        if self.readonly:
            if not self.path.exists():
                raise ConfigError(f"map store {str(self.path)!r}: no such file (read-only)")
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._acquire(lock_timeout_s)
        try:
            self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None,
                                       timeout=10.0)
            self._closed = False
            params = self._open_schema(params)
            self.aggregator = Aggregator(params, limits)
            self._gen = self._cal_gen = -1
            with self._lock:
                self._db.execute("BEGIN")
                try:
                    self._load()
                finally:
                    self._db.execute("COMMIT")
        except BaseException:
            self.close()
            raise

    # ---- the writer lock and the schema ---------------------------------------------------
    def _acquire(self, timeout_s: float) -> None:
        if fcntl is None:
            return
        lp = _lock_path(self.path)
        f = open(lp, "a+")  # noqa: SIM115 - held open while the store is
        t_end = time.monotonic() + max(0.0, timeout_s)
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() >= t_end:
                    f.seek(0)
                    holder = f.read().strip()[:40] or "?"
                    f.close()
                    raise ConfigError(
                        f"map store {str(self.path)!r} is open for writing by another aggregator or "
                        f"fleet-calibrate (pid {holder}, lock {str(lp)!r}); one writer per store: stop it "
                        "first, or open the store read-only") from None
                time.sleep(0.05)
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._lockfile = f

    def _columns(self, table: str) -> set[str]:
        return {r[1] for r in self._db.execute(f"PRAGMA table_info({table})")}

    def _open_schema(self, params: FusionParams | None) -> FusionParams:
        db = self._db
        if self.readonly:
            db.execute("PRAGMA query_only=ON")
            stored = dict(db.execute("SELECT name, value FROM meta").fetchall()) if "name" in self._columns(
                "meta") else {}
            if int(stored.get("schema_version", 0)) != SCHEMA_VERSION:
                raise ConfigError(f"map store {str(self.path)!r}: schema version "
                                  f"{stored.get('schema_version')}; read-only needs {SCHEMA_VERSION} "
                                  "(open it for writing once to migrate)")
            return self._params(stored, params)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
        db.executescript(_DDL)
        db.execute("BEGIN IMMEDIATE")
        try:
            stored = dict(db.execute("SELECT name, value FROM meta").fetchall())
            if stored:
                version = int(stored.get("schema_version", 0))
                if version not in (1, 2, SCHEMA_VERSION):
                    raise ConfigError(f"map store {str(self.path)!r}: schema version "
                                      f"{stored.get('schema_version')}, this roadstream reads "
                                      f"{SCHEMA_VERSION}")
                params = self._params(stored, params)
                if version == 1:
                    self._migrate_from_1()
                if version < 3:
                    self._migrate_to_3(params)
            else:
                params = params or FusionParams()
                db.executemany("INSERT INTO meta VALUES (?, ?)",
                               [("schema_version", str(SCHEMA_VERSION)),
                                ("fusion", json.dumps(params.to_dict(), sort_keys=True)),
                                ("generation", "0"), ("calibration_gen", "0")])
            db.execute("COMMIT")
        except BaseException:
            try:
                db.execute("ROLLBACK")
            except sqlite3.Error:
                pass
            raise
        db.executescript(_DDL_GEN)
        return params

    def _params(self, stored: Mapping[str, str], params: FusionParams | None) -> FusionParams:
        saved = FusionParams(**{k: v for k, v in json.loads(stored["fusion"]).items()
                                if k in FusionParams.__dataclass_fields__})
        if params is not None and params != saved:
            raise ConfigError(f"map store {str(self.path)!r} was built with fusion params {saved.to_dict()}, "
                              f"not {params.to_dict()}; use another file or the same params")
        return saved

    def _migrate_from_1(self) -> None:
        """Schema 1 -> 2: the raw iri_sigma (1/sqrt(weight): exact, the floor is idempotent), gq_n0,
        factor."""
        have = self._columns("passes")
        for col, typ in (("iri_sigma", "REAL"), ("gq_n0", "REAL"), ("factor", "REAL DEFAULT 1.0")):
            if col not in have:
                self._db.execute(f"ALTER TABLE passes ADD COLUMN {col} {typ}")
        rows = self._db.execute("SELECT vehicle, digest, weight FROM passes").fetchall()
        self._db.executemany("UPDATE passes SET iri_sigma = ?, factor = 1.0 WHERE vehicle = ? AND digest = ?",
                             [(1.0 / w ** 0.5 if w and w > 0 else None, v, d) for v, d, w in rows])

    def _migrate_to_3(self, params: FusionParams) -> None:
        """Schema 2 -> 3: the generation columns, the outlier count, and every vehicle's sums per map segment
        (from the raw passes; the segments' stored values stay until their next pass)."""
        db = self._db
        for table, cols in (("cells", (("trimmed", "INTEGER DEFAULT 0"), ("gen", "INTEGER DEFAULT 0"))),
                            ("passes", (("gen", "INTEGER DEFAULT 0"),))):
            have = self._columns(table)
            for col, typ in cols:
                if col not in have:
                    db.execute(f"ALTER TABLE {table} ADD COLUMN {col} {typ}")
        agg = Aggregator(params)
        agg.calibration = self._calibration()
        for row in db.execute(f"SELECT {', '.join(_CELL_COLS[:7])} FROM cells"):
            agg.add_cell(MapCell(*row))
        raw = [RawPass(*r) for r in db.execute(f"SELECT {', '.join(RawPass._fields)} FROM passes "
                                               "ORDER BY t_ns, vehicle, digest")]
        for p in raw:
            if p.key in agg.cells:
                agg._add(agg.cells[p.key], p)
        db.execute("DELETE FROM contrib")
        db.executemany(f"INSERT INTO contrib (key, vehicle, {', '.join(_CONTRIB_COLS)}, gen) "
                       f"VALUES ({', '.join('?' * (len(_CONTRIB_COLS) + 3))})",
                       [(k, v, *vc.to_row(), 0) for k, c in agg.cells.items()
                        for v, vc in c.contribs.items()])
        db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                       [("schema_version", str(SCHEMA_VERSION)),
                        ("fusion", json.dumps(params.to_dict(), sort_keys=True)),
                        ("generation", "0"), ("calibration_gen", "0")])

    # ---- loading and catching up ------------------------------------------------------------
    def _meta_gens(self) -> tuple[int, int]:
        m = dict(self._db.execute("SELECT name, value FROM meta "
                                  "WHERE name IN ('generation', 'calibration_gen')"))
        return int(m.get("generation", 0)), int(m.get("calibration_gen", 0))

    def _load(self) -> None:
        """The whole map from the database (inside a transaction)."""
        agg = self.aggregator
        agg.clear_map()
        self._gen, self._cal_gen = self._meta_gens()
        self._load_rows(None)
        agg.counts["fused"] = len(agg._seen)
        agg.counts["created"] = len(agg.cells)
        agg.calibration = self._calibration()

    def _load_rows(self, since: int | None) -> None:
        """Cells, vehicle sums and pass ids written after generation ``since`` (None: all)."""
        agg = self.aggregator
        where, args = ("", ()) if since is None else (" WHERE gen > ?", (since,))
        for row in self._db.execute(f"SELECT {', '.join(_CELL_COLS)} FROM cells{where} ORDER BY key", args):
            cell = cell_from_row(row)
            old = agg.cells.get(cell.key)
            if old is not None:
                cell.contribs = old.contribs
            agg.add_cell(cell)
        for key, vehicle, *rest in self._db.execute(
                f"SELECT key, vehicle, {', '.join(_CONTRIB_COLS)} FROM contrib{where}", args):
            owner = agg.cells.get(key)
            if owner is not None:
                owner.contribs[vehicle] = VehicleContrib.from_row(rest)
        n0 = len(agg._seen)
        for vehicle, digest in self._db.execute(f"SELECT vehicle, digest FROM passes{where}", args):
            agg.mark_seen(vehicle, digest)
        if since is not None:
            agg.counts["fused"] += len(agg._seen) - n0

    def _sync(self) -> None:
        """Catch up with what other connections committed (inside a transaction)."""
        gen, cal = self._meta_gens()
        if gen == self._gen:
            return
        if cal != self._cal_gen:
            self._load()
            return
        n0 = len(self.aggregator.cells)
        self._load_rows(self._gen)
        self.aggregator.counts["created"] += len(self.aggregator.cells) - n0
        self._gen = gen

    def refresh(self) -> None:
        """Catch up with what the writer committed (a read-only store's way to see new passes)."""
        with self._lock:
            self._db.execute("BEGIN")
            try:
                self._sync()
            finally:
                self._db.execute("COMMIT")

    def _write(self, fn: Callable[[int], Any]) -> Any:
        """Run ``fn(gen)`` (``gen``: the generation its rows get) in one BEGIN IMMEDIATE transaction, after
        catching up; on any failure the map in memory is reloaded from the database and the error raised."""
        if self.readonly:
            raise ConfigError(f"map store {str(self.path)!r} is open read-only")
        with self._lock:
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                self._sync()
                gen = self._gen + 1
                result, wrote, recal = fn(gen)
                if wrote:
                    db.execute("UPDATE meta SET value = ? WHERE name = 'generation'", (str(gen),))
                    if recal:
                        db.execute("INSERT OR REPLACE INTO meta VALUES ('calibration_gen', ?)",
                                   (str(self._cal_gen + 1),))
                db.execute("COMMIT")
            except BaseException:
                try:
                    db.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
                self._reload_after_failure()
                raise
            if wrote:
                self._gen = gen
                if recal:
                    self._cal_gen += 1
            return result

    def _reload_after_failure(self) -> None:
        try:
            self._db.execute("BEGIN")
            try:
                self._load()
            finally:
                self._db.execute("COMMIT")
        except sqlite3.Error:  # the database is unreadable now: serve nothing rather than what it lacks
            self.aggregator.clear_map()
            self._gen = self._cal_gen = -1

    @staticmethod
    def _cell_row(c: MapCell, gen: int) -> tuple[Any, ...]:
        return (*cell_values(c), gen)

    def _put_cells(self, cells: Iterable[MapCell], gen: int) -> None:
        self._db.executemany(f"INSERT OR REPLACE INTO cells ({', '.join(_CELL_COLS)}, mid_lat, mid_lon, gen) "
                             f"VALUES ({', '.join('?' * (len(_CELL_COLS) + 3))})",
                             [self._cell_row(c, gen) for c in cells])

    def _put_contribs(self, pairs: Iterable[tuple[str, str]], gen: int) -> None:
        cells = self.aggregator.cells
        self._db.executemany(f"INSERT OR REPLACE INTO contrib (key, vehicle, {', '.join(_CONTRIB_COLS)}, "
                             f"gen) VALUES ({', '.join('?' * (len(_CONTRIB_COLS) + 3))})",
                             [(k, v, *cells[k].contribs[v].to_row(), gen) for k, v in pairs])

    # ---- ingest ---------------------------------------------------------------------------
    def ingest(self, items: Iterable[tuple[str, int, Mapping[str, Any]]], now_ns: int | None = None
               ) -> list[IngestResult]:
        """Fuse ``(vehicle, log_time_ns, segment message)`` items and commit them in one transaction.

        A bad item is rejected on its own (its result says why) and the others go in. If the transaction
        fails, the error is raised and the map in memory is the database's (none of the batch is in).
        ``now_ns``: the arrival time (default ``clock()``) for the new-segment rate windows.
        """
        items = list(items)
        now = self.clock() if now_ns is None else now_ns

        def fn(gen: int) -> tuple[list[IngestResult], bool, bool]:
            agg = self.aggregator
            results = agg.ingest_many(items, now_ns=now)
            fused = [r for r in results
                     if r.status == "fused" and r.key is not None and r.pass_row is not None]
            if not fused:
                return results, False, False
            self._put_cells([agg.cells[k] for k in sorted({str(r.key) for r in fused})], gen)
            self._put_contribs(sorted({(r.key, r.pass_row[0]) for r in fused}), gen)  # type: ignore[index,misc]
            self._db.executemany(f"INSERT OR IGNORE INTO passes ({', '.join(_PASS_COLS)}, gen) "
                                 f"VALUES ({', '.join('?' * (len(_PASS_COLS) + 1))})",
                                 [(*r.pass_row, gen) for r in fused])  # type: ignore[misc]
            return results, True, False

        return self._write(fn)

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
        names = ("vehicle", "t_ns", "start_distance", "iri", "weight", "road_class", "confidence",
                 "iri_sigma", "gq_n0", "factor")
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(names)} FROM passes WHERE key = ? "
                                    "ORDER BY t_ns, vehicle", (key,)).fetchall()
        return [dict(zip(names, r, strict=True)) for r in rows]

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
        items = list(items)

        def fn(gen: int) -> tuple[int, bool, bool]:
            rows = []
            for key, iri, source in items:
                if key not in self.aggregator.cells:
                    raise ConfigError(f"map store: reference segment {key!r} is not a segment of this map")
                if not (isinstance(iri, (int, float)) and iri > 0 and iri < float("inf")):
                    raise ConfigError(f"map store: reference segment {key!r}: iri must be a positive number, "
                                      f"got {iri!r}")
                rows.append((key, float(iri), str(source)))
            if replace:
                self._db.execute("DELETE FROM reference")
            self._db.executemany("INSERT OR REPLACE INTO reference VALUES (?, ?, ?)", rows)
            return len(rows), False, False

        return self._write(fn)

    def _calibration(self) -> dict[str, VehicleCalibration]:
        rows = self._db.execute(SQL_CALIBRATION).fetchall()
        return {r[0]: calibration_from_row(r) for r in rows}

    def calibration(self) -> dict[str, VehicleCalibration]:
        """The stored per-vehicle factors (vehicles without one are absent: factor 1)."""
        with self._lock:
            return self._calibration()

    def calibrate(self, *, min_passes: int = 3, relative: bool = False) -> dict[str, VehicleCalibration]:
        """Fit every vehicle's factor from the passes and the reference, store it and re-fuse the map."""
        with self._lock:
            raw = self.raw_passes()
            cal = fit_calibration(((p.vehicle, p.key, p.iri) for p in raw), self.reference(),
                                  min_passes=min_passes, relative=relative)
            self.set_calibration(cal.values())
            return cal

    def set_calibration(self, cals: Iterable[VehicleCalibration], *, updated_ns: int = 0,
                        _raw: list[RawPass] | None = None) -> None:
        """Replace the per-vehicle factors and re-fuse every pass with them, in one transaction.

        A vehicle absent from ``cals`` (or with method ``none``) gets factor 1. (``_raw`` is ignored:
        the passes are read inside the transaction.)
        """
        cals = [c for c in cals if c.method != "none"]

        def fn(gen: int) -> tuple[None, bool, bool]:
            agg = self.aggregator
            raw = [RawPass(*r) for r in self._db.execute(f"SELECT {', '.join(RawPass._fields)} FROM passes "
                                                         "ORDER BY t_ns, vehicle, digest")]
            agg.calibration = {c.vehicle: c for c in cals}
            applied = agg.rebuild(raw)
            db = self._db
            db.execute("DELETE FROM calibration")
            db.executemany("INSERT INTO calibration VALUES (?, ?, ?, ?, ?, ?, ?)",
                           [calibration_row(c, updated_ns) for c in cals])
            db.executemany("UPDATE passes SET weight = ?, factor = ?, gen = ? "
                           "WHERE vehicle = ? AND digest = ?",
                           [(w, f, gen, p.vehicle, p.digest)
                            for p, (w, f) in zip(raw, applied, strict=True)])
            self._put_cells(agg.sorted_cells(), gen)
            db.execute("DELETE FROM contrib")
            self._put_contribs([(k, v) for k, c in agg.cells.items() for v in c.contribs], gen)
            return None, True, True

        self._write(fn)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {**self.aggregator.stats(), "path": str(self.path),
                    "classes": {k: sum(1 for c in self.aggregator.cells.values() if c.road_class == k)
                                for k in CLASS_LETTERS}}

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._db.close()
            if self._lockfile is not None:
                try:
                    if fcntl is not None:
                        fcntl.flock(self._lockfile.fileno(), fcntl.LOCK_UN)
                finally:
                    self._lockfile.close()
                    self._lockfile = None

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def mask_url(url: str) -> str:
    """The URL with its password (in the userinfo or a ``password=`` parameter) replaced by ``***``."""
    try:
        parts = urlsplit(url)
        netloc = parts.netloc
        if "@" in netloc:
            userinfo, host = netloc.rsplit("@", 1)
            if ":" in userinfo:
                netloc = f"{userinfo.split(':', 1)[0]}:***@{host}"
        query = urlencode([(k, "***" if k == "password" else v)
                           for k, v in parse_qsl(parts.query, keep_blank_values=True)])
        return urlunsplit((parts.scheme, netloc, parts.path, query, ""))
    except ValueError:
        return "<unreadable URL>"


def open_store(url_or_path: str | os.PathLike[str], params: FusionParams | None = None, **kw: Any) -> Any:
    """The map store at ``url_or_path``: a :class:`MapStore` (SQLite) for a file path, a
    :class:`~roadstream.fleet.store_pg.PgMapStore` for a ``postgresql://`` (or ``postgres://``) URL.

    ``kw`` goes to the store (``readonly``, ``limits``, ``clock``, ``lock_timeout_s``; for PostgreSQL also
    ``schema`` and the others of ``PgMapStore``). Another ``scheme://`` is a ConfigError, not a file name.
    Both stores have the same public API, so callers need not know which one they got.
    """
    text = os.fspath(url_or_path)
    scheme, sep, _ = text.partition("://")
    if sep and scheme.lower() in ("postgresql", "postgres"):
        try:
            from .store_pg import PgMapStore
        except ImportError as exc:  # psycopg is the optional extra 'postgres'
            raise ConfigError(f"map store {mask_url(text)!r}: the PostgreSQL store needs psycopg ({exc}); "
                              "pip install 'roadstream[postgres]'") from None
        return PgMapStore(text, params, **kw)
    if sep and scheme.isidentifier():
        raise ConfigError(f"map store {mask_url(text)!r}: unknown URL scheme {scheme!r}; give an SQLite "
                          "file path or a postgresql:// URL")
    return MapStore(text, params, **kw)


def _nan(v: Any) -> float:
    return nan_of(v)


def _null(v: float) -> float | None:
    return null_of(v)
