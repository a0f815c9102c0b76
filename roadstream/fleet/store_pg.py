"""PostgreSQL persistence of the fused map, for many aggregator processes writing into one database at once.

:class:`PgMapStore` has the public API of the SQLite :class:`~roadstream.fleet.store.MapStore`
(``ingest``, ``cells``, ``cell``, ``in_bbox``, ``passes_of``, ``raw_passes``, ``reference``,
``set_reference``, ``calibration``, ``calibrate``, ``set_calibration``, ``stats``, ``refresh``,
``close``, ``with``) and the same fusion (:class:`~roadstream.fleet.aggregator.Aggregator`, every pass
through the same ``Aggregator.check``), so the service and the exports work on either. Open it with
:func:`roadstream.fleet.store.open_store` and a ``postgresql://user@host:port/db`` URL; ``?schema=NAME``
(default ``roadstream``) picks the PostgreSQL schema that holds the tables, so one database can hold
several maps.

Unlike the SQLite store there is no single-writer lock: any number of processes may write at once, and
every acknowledged pass is fused exactly once, with the map they build together equal to the map one
writer builds from the same passes. How (docs/fleet_pg.md has the full argument):

* **The database is the truth, memory a cache.** An ``ingest`` batch is one READ COMMITTED transaction
  that (1) takes the map's advisory lock shared (a recalibration takes it exclusive), (2) takes advisory
  locks on the *lock units* of every valid pass of the batch, in one fixed order (sorted keys: no
  deadlock between writers), (3) re-reads from the database the map segments of those units, their
  per-vehicle sums, and which of the batch's (vehicle, digest) pass ids are already stored, (4) fuses the
  batch into a scratch :class:`Aggregator` holding just those segments, (5) writes the changed segments,
  vehicle sums and the new passes, (6) commits. The in-memory map is updated only after the commit.
* **Lock units.** The aggregator matches a pass against the segments of the 3 x 3 cells of its spatial
  hash (cells of ``match_radius_m``) around the pass's midpoint; a lock unit is a block of 4 x 4 hash
  cells (about 100 m). A pass locks the units of its 9 hash cells, and a segment lives in the unit of its
  anchor's hash cell, which is one of those 9 of the pass that created it. So two passes that could touch
  the same segment, or could create two segments within the match radius of each other, share a unit
  lock and are fused one after the other, each seeing the other's committed result: two writers never
  create the same segment twice and never overwrite each other's sums. A batch needing more than
  ``max_lock_units`` units takes the map's lock exclusive instead (bounded lock-table use).
* **Duplicates**: ``passes`` has the primary key (vehicle, digest); the ids stored are re-read under the
  lock, and a unique violation (which the locks make impossible) would roll back and retry.
* **Retries**: a deadlock, a serialization failure, a unique violation or a lost connection rolls the
  transaction back and retries it (``max_retries``, exponential backoff); anything else is raised, with
  the map in memory untouched (it holds only committed state).
* **Generations.** Every writing transaction takes ``meta.generation + 1`` as its last step (the meta
  row stays locked until the commit, so generations are committed in order) and stamps its rows with it;
  ``refresh()`` (also run after each ingest, and by the reads at most every ``max_staleness_s``) loads
  the rows of the generations it has not seen, in one REPEATABLE READ snapshot. A recalibration bumps
  ``calibration_gen``: the others reload the whole map.

PostGIS is not used: the bbox queries are answered from the in-memory map, as in the SQLite store, and
the database only ever looks segments up by their lock unit (an equality on a B-tree index), for which a
spatial index buys nothing and would add a server extension to install.

Text columns are ``COLLATE "C"`` (byte order, as SQLite's), so passes are re-fused in the same order as
in the SQLite store. A vehicle id PostgreSQL cannot store (a NUL character, an unpaired surrogate) is
rejected (code ``vehicle``) instead of failing the batch.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import random
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

import psycopg
from psycopg import errors as pg_errors
from psycopg import sql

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
    pass_digest,
)
from .calibration import VehicleCalibration, fit_calibration
from .pg_schema import (
    DDL,
    DEFAULT_SCHEMA,
    GRID_UNIT,
    PG_SCHEMA_VERSION,
    SQL_CELL_UPSERT,
    SQL_CONTRIB_UPSERT,
    SQL_LOCK_UNITS,
    SQL_NEXT_GEN,
    SQL_PASS_INSERT,
    parse_pg_url,
    storable,
)
from .rows import (
    CELL_COLS,
    CONTRIB_COLS,
    SQL_CALIBRATION,
    calibration_from_row,
    calibration_row,
    cell_from_row,
    cell_values,
)
from .store import mask_url

__all__ = ["DEFAULT_SCHEMA", "GRID_UNIT", "PG_SCHEMA_VERSION", "PgMapStore", "mask_url", "parse_pg_url"]

log = logging.getLogger("roadstream.fleet")

_T = TypeVar("_T")
_RETRYABLE = (pg_errors.SerializationFailure, pg_errors.DeadlockDetected, pg_errors.UniqueViolation)


class PgMapStore:
    """The fused map in memory (``aggregator``, a cache of what is committed) backed by PostgreSQL.

    ``PgMapStore(url)`` connects, creates the schema and its tables if missing (under an advisory lock,
    so writers starting together do not race) and loads the map. ``params`` must equal the stored fusion
    params (ConfigError otherwise). ``readonly=True`` never writes. ``lock_timeout_s`` is accepted for the
    SQLite store's signature and unused (no writer lock here); ``lock_wait_s`` bounds a wait for a lock in
    the database. ``max_retries`` bounds the retries of a transaction, ``max_lock_units`` the unit locks of
    one batch, ``max_staleness_s`` how old the map a read serves may be.
    """

    def __init__(self, url: str, params: FusionParams | None = None, *, readonly: bool = False,
                 limits: PassLimits | None = None, clock: Callable[[], int] = time.time_ns,
                 lock_timeout_s: float = 0.0, schema: str | None = None, connect_timeout_s: float = 10.0,
                 lock_wait_s: float = 60.0, max_retries: int = 8, max_lock_units: int = 512,
                 max_staleness_s: float = 1.0) -> None:
        del lock_timeout_s  # the SQLite writer lock's wait: there is no writer lock here
        self._conninfo, self.schema, self.path, self._secrets = parse_pg_url(url, schema)
        self.url = self.path
        self.readonly = bool(readonly)
        self.clock = clock
        self.connect_timeout_s = float(connect_timeout_s)
        self.lock_wait_s = float(lock_wait_s)
        self.max_retries = max(0, int(max_retries))
        self.max_lock_units = max(1, int(max_lock_units))
        self.max_staleness_s = float(max_staleness_s)
        self._lock = threading.RLock()
        self._closed = True
        self._gen = self._cal_gen = -1
        self._last_sync = 0.0
        self._retries = 0
        self._refresh_errors = 0
        self._global_key = self._lock_key("map")
        try:
            self._db = self._connect()
        except psycopg.Error as exc:
            raise ConfigError(f"map store {self.path!r}: cannot connect: {self._scrub(exc)}") from None
        self._closed = False
        try:
            params = self._open_schema(params)
            self.aggregator = Aggregator(params, limits)
            self._retrying(self._sync_txn)
        except psycopg.Error as exc:
            self.close()
            raise ConfigError(f"map store {self.path!r}: {type(exc).__name__}: {self._scrub(exc)}") from None
        except BaseException:
            self.close()
            raise

    # ---- connection, schema ----------------------------------------------------------------------
    def _scrub(self, exc: BaseException) -> str:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        for s in self._secrets:
            text = text.replace(s, "***")
        return text[:300]

    def _lock_key(self, *parts: object) -> int:
        """A stable signed 64-bit advisory lock key (the same in every process)."""
        h = hashlib.blake2b(repr(("roadstream.fleet", self.schema, *parts)).encode(), digest_size=8).digest()
        return int.from_bytes(h, "big", signed=True)

    def _connect(self) -> psycopg.Connection[Any]:
        db = psycopg.connect(self._conninfo, autocommit=True, application_name="roadstream-fleet",
                             connect_timeout=max(1, math.ceil(self.connect_timeout_s)))
        try:
            enc = db.execute("SHOW server_encoding").fetchone()
            if enc is None or str(enc[0]).upper() not in ("UTF8", "UTF-8"):
                raise ConfigError(f"map store {self.path!r}: the database's encoding is {enc and enc[0]!r}; "
                                  "the map store needs UTF8 (CREATE DATABASE ... ENCODING 'UTF8')")
            db.execute(sql.SQL("SET search_path TO {}").format(sql.Identifier(self.schema)))
            wait_ms = max(1, int(self.lock_wait_s * 1000))
            db.execute("SELECT set_config('lock_timeout', %s, false)", (f"{wait_ms}ms",))
            if self.readonly:
                db.execute("SET default_transaction_read_only = on")
        except BaseException:
            db.close()
            raise
        return db

    def _has_meta(self) -> bool:
        """Whether the schema holds a map (a catalog query: it does not go through the cached search_path)."""
        row = self._db.execute("SELECT 1 FROM pg_catalog.pg_tables WHERE schemaname = %s "
                               "AND tablename = 'meta'", (self.schema,)).fetchone()
        return row is not None

    def _open_schema(self, params: FusionParams | None) -> FusionParams:
        """Create the schema and its tables if missing, and check the stored version and fusion params.

        Writers opening a new schema together take turns on a session advisory lock, each checking in a
        transaction begun after it got the lock (so it sees the previous holder's tables: a transaction
        that waited for an advisory lock can still resolve names with its old catalog view)."""
        db = self._db
        if self.readonly:
            if not self._has_meta():
                raise ConfigError(f"map store {self.path!r}: no map in schema {self.schema!r} (read-only)")
            return self._check_meta(dict(db.execute("SELECT name, value FROM meta").fetchall()), params)
        key = self._lock_key("ddl")
        db.execute("SELECT pg_advisory_lock(%s)", (key,))
        try:
            db.execute("BEGIN")
            if not self._has_meta():
                found = db.execute("SELECT 1 FROM pg_namespace WHERE nspname = %s", (self.schema,)).fetchone()
                if found is None:
                    db.execute(sql.SQL("CREATE SCHEMA {}").format(sql.Identifier(self.schema)))
                for stmt in DDL.split(";"):
                    if stmt.strip():
                        db.execute(stmt)
                p = params or FusionParams()
                with db.cursor() as cur:
                    cur.executemany("INSERT INTO meta VALUES (%s, %s)",
                                    [("schema_version", str(PG_SCHEMA_VERSION)), ("backend", "postgresql"),
                                     ("fusion", json.dumps(p.to_dict(), sort_keys=True)),
                                     ("generation", "0"), ("calibration_gen", "0")])
            stored = dict(db.execute("SELECT name, value FROM meta").fetchall())
            out = self._check_meta(stored, params)
            db.execute("COMMIT")
        except BaseException:
            self._rollback()
            raise
        finally:
            if not (db.closed or db.broken):
                db.execute("SELECT pg_advisory_unlock(%s)", (key,))
        return out

    def _check_meta(self, stored: Mapping[str, str], params: FusionParams | None) -> FusionParams:
        if stored.get("schema_version") != str(PG_SCHEMA_VERSION) or "fusion" not in stored:
            raise ConfigError(f"map store {self.path!r}: schema {self.schema!r} holds schema version "
                              f"{stored.get('schema_version')!r}, this roadstream reads {PG_SCHEMA_VERSION}")
        saved = FusionParams(**{k: v for k, v in json.loads(stored["fusion"]).items()
                                if k in FusionParams.__dataclass_fields__})
        if params is not None and params != saved:
            raise ConfigError(f"map store {self.path!r} was built with fusion params {saved.to_dict()}, "
                              f"not {params.to_dict()}; use another schema or the same params")
        return saved

    def _rollback(self) -> None:
        db = getattr(self, "_db", None)
        if db is None or db.closed or db.broken:
            return
        try:
            if db.info.transaction_status != psycopg.pq.TransactionStatus.IDLE:
                db.execute("ROLLBACK")
        except psycopg.Error:
            pass

    def _retryable(self, exc: BaseException) -> bool:
        if isinstance(exc, _RETRYABLE):
            return True
        return isinstance(exc, psycopg.OperationalError) and (self._db.closed or self._db.broken)

    def _retrying(self, fn: Callable[[], _T]) -> _T:
        """``fn()`` (one transaction), retried after a rollback on a deadlock, a serialization failure, a
        unique violation or a lost connection (reconnected, map reloaded), at most ``max_retries`` times."""
        delay = 0.005
        attempt = 0
        while True:
            if self._closed:
                raise ConfigError(f"map store {self.path!r} is closed")
            try:
                if self._db.closed or self._db.broken:
                    self._db.close()
                    self._db = self._connect()
                    self._cal_gen = -1  # the next sync reloads the whole map
                return fn()
            except BaseException as exc:
                self._rollback()
                if attempt >= self.max_retries or not self._retryable(exc):
                    raise
                attempt += 1
                self._retries += 1
                log.info("fleet: map store %s: retry %d after %s: %s", self.path, attempt, type(exc).__name__,
                         self._scrub(exc))
                time.sleep(delay * (1.0 + random.random()))
                delay = min(0.5, delay * 2)

    # ---- loading and catching up -----------------------------------------------------------------
    def _meta_gens(self) -> tuple[int, int]:
        m = dict(self._db.execute("SELECT name, value FROM meta "
                                  "WHERE name IN ('generation', 'calibration_gen')"))
        return int(m.get("generation", 0)), int(m.get("calibration_gen", 0))

    def _load_rows(self, since: int | None) -> None:
        """Segments, vehicle sums and pass ids written after generation ``since`` (None: all)."""
        agg, db = self.aggregator, self._db
        where, args = ("", ()) if since is None else (" WHERE gen > %s", (since,))
        for row in db.execute(f"SELECT {', '.join(CELL_COLS)} FROM cells{where} ORDER BY key", args):
            cell = cell_from_row(row)
            old = agg.cells.get(cell.key)
            if old is not None:
                cell.contribs = old.contribs
            agg.add_cell(cell)
        for key, vehicle, *rest in db.execute(
                f"SELECT key, vehicle, {', '.join(CONTRIB_COLS)} FROM contrib{where}", args):
            owner = agg.cells.get(key)
            if owner is not None:
                owner.contribs[vehicle] = VehicleContrib.from_row(rest)
        for vehicle, digest in db.execute(f"SELECT vehicle, digest FROM passes{where}", args):
            agg.mark_seen(vehicle, digest)

    def _recount(self) -> None:
        agg = self.aggregator
        agg.counts["fused"] = len(agg._seen)
        agg.counts["created"] = len(agg.cells)

    def _sync_txn(self) -> None:
        """Catch up with every committed generation, in one REPEATABLE READ snapshot."""
        db = self._db
        db.execute("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")
        try:
            gen, cal = self._meta_gens()
            if cal != self._cal_gen:
                self._cal_gen = -1  # a failure half-way leaves a partial map: reload it all next time
                self.aggregator.clear_map()
                self._load_rows(None)
                self.aggregator.calibration = self._calibration()
                self._gen, self._cal_gen = gen, cal
            elif gen != self._gen:
                self._load_rows(self._gen)
                self._gen = gen
            db.execute("COMMIT")
        finally:
            self._rollback()
            self._recount()
        self._last_sync = time.monotonic()

    def refresh(self) -> None:
        """Catch up with what the other writers committed."""
        with self._lock:
            self._retrying(self._sync_txn)

    def _maybe_refresh(self) -> None:
        """A read's refresh, at most every ``max_staleness_s``; if the database is unreachable the last map is
        served (counted in ``stats()['refresh_errors']``)."""
        if self._closed or time.monotonic() - self._last_sync < self.max_staleness_s:
            return
        try:
            self._retrying(self._sync_txn)
        except psycopg.Error as exc:
            self._last_sync = time.monotonic()
            self._refresh_errors += 1
            log.warning("fleet: map store %s: refresh failed, serving the last map: %s", self.path,
                        self._scrub(exc))

    # ---- ingest ---------------------------------------------------------------------------------
    def _search_units(self, mid_lat: float, mid_lon: float) -> set[tuple[int, int]]:
        """The lock units of the 9 spatial-hash cells ``Aggregator.match`` searches for this midpoint."""
        agg = self.aggregator
        r0, _ = agg._row_col(mid_lat, mid_lon)
        out = set()
        for r in (r0 - 1, r0, r0 + 1):
            _, c0 = agg._row_col(mid_lat, mid_lon, r)
            for c in (c0 - 1, c0, c0 + 1):
                out.add((r // GRID_UNIT, c // GRID_UNIT))
        return out

    def _unit_of(self, cell: MapCell) -> tuple[int, int]:
        r, c = self.aggregator._row_col(cell.mid_lat, cell.mid_lon)
        return r // GRID_UNIT, c // GRID_UNIT

    def _plan(self, items: Sequence[Any]) -> tuple[list[tuple[str, str]], set[tuple[int, int]]]:
        """The pass ids and lock units of the items that pass ``Aggregator.check`` (the others lock nothing:
        the fusion rejects them with their reason)."""
        agg = self.aggregator
        pids: set[tuple[str, str]] = set()
        units: set[tuple[int, int]] = set()
        for item in items:
            try:
                vehicle, t_ns, msg = item
                lat0, lon0, lat1, lon1, _, _ = agg.check(vehicle, t_ns, msg)
                pid = (vehicle, pass_digest(msg))
            except Exception:  # noqa: BLE001 - rejected in the fusion, which says why
                continue
            if not storable(vehicle):
                continue
            pids.add(pid)
            units |= self._search_units(0.5 * (lat0 + lat1), 0.5 * (lon0 + lon1))
        return sorted(pids), units

    def _cells_in(self, units: set[tuple[int, int]]) -> list[MapCell]:
        if not units:
            return []
        rows, cols = zip(*sorted(units), strict=True)
        cells = [cell_from_row(r) for r in self._db.execute(
            f"SELECT {', '.join(CELL_COLS)} FROM cells WHERE (grid_row, grid_col) IN "
            "(SELECT * FROM unnest(%s::bigint[], %s::bigint[])) ORDER BY key", (list(rows), list(cols)))]
        by_key = {c.key: c for c in cells}
        if by_key:
            for key, vehicle, *rest in self._db.execute(
                    f"SELECT key, vehicle, {', '.join(CONTRIB_COLS)} FROM contrib WHERE key = ANY(%s)",
                    (list(by_key),)):
                by_key[key].contribs[vehicle] = VehicleContrib.from_row(rest)
        return cells

    def _stored_ids(self, pids: list[tuple[str, str]]) -> list[tuple[str, str]]:
        if not pids:
            return []
        vs, ds = zip(*pids, strict=True)
        return [(v, d) for v, d in self._db.execute(
            "SELECT vehicle, digest FROM passes WHERE (vehicle, digest) IN "
            "(SELECT * FROM unnest(%s::text[], %s::text[]))", (list(vs), list(ds)))]

    def _lend_windows(self, scratch: Aggregator, items: Sequence[Any]) -> None:
        """The new-segment rate windows of the batch's vehicles, copied (kept only if the batch commits)."""
        main = self.aggregator
        mine: dict[str, list[int]] = {}
        for item in items:
            try:
                v = item[0]
            except Exception:  # noqa: BLE001 - not an item: rejected as malformed by the fusion
                continue
            if isinstance(v, str) and v in main._new_by_vehicle:
                mine[v] = list(main._new_by_vehicle[v])
        scratch._new_by_vehicle = mine
        scratch._new_total = list(main._new_total)

    def _fuse_item(self, scratch: Aggregator, item: Any, now: int | None) -> IngestResult:
        try:
            vehicle = item[0] if isinstance(item, (tuple, list)) and len(item) == 3 else None
        except Exception:  # noqa: BLE001 - the fusion rejects it
            vehicle = None
        if isinstance(vehicle, str) and not storable(vehicle):
            shown = repr(vehicle)
            shown = shown if len(shown) <= 80 else shown[:77] + "..."
            return scratch._reject("vehicle", f"map store: vehicle id {shown} holds a NUL or an unpaired "
                                              "surrogate (not storable as UTF-8 text)")
        return scratch.ingest_many([item], now_ns=now)[0]

    def _cell_rows(self, cells: Iterable[MapCell], gen: int) -> list[tuple[Any, ...]]:
        return [(*cell_values(c), *self._unit_of(c), gen) for c in cells]

    def _ingest_txn(self, items: Sequence[Any], pids: list[tuple[str, str]], units: set[tuple[int, int]],
                    now: int | None) -> tuple[Aggregator, list[IngestResult], int | None, int]:
        """One attempt: lock, re-read, fuse into a scratch aggregator, write, commit."""
        db = self._db
        exclusive = len(units) > self.max_lock_units
        db.execute("BEGIN ISOLATION LEVEL READ COMMITTED")
        lock = "pg_advisory_xact_lock" if exclusive else "pg_advisory_xact_lock_shared"
        db.execute(f"SELECT {lock}(%s)", (self._global_key,))
        _, cal_gen = self._meta_gens()  # no recalibration can commit while we hold the map's lock
        main = self.aggregator
        scratch = Aggregator(main.params, main.limits)
        scratch.calibration = main.calibration if cal_gen == self._cal_gen else self._calibration()
        if units and not exclusive:
            db.execute(SQL_LOCK_UNITS, (sorted({self._lock_key("unit", *u) for u in units}),))
        for cell in self._cells_in(units):
            scratch.add_cell(cell)
        for vehicle, digest in self._stored_ids(pids):
            scratch.mark_seen(vehicle, digest)
        self._lend_windows(scratch, items)
        results = [self._fuse_item(scratch, item, now) for item in items]
        fused = [r for r in results if r.status == "fused" and r.key is not None and r.pass_row is not None]
        gen = None
        if fused:
            row = db.execute(SQL_NEXT_GEN).fetchone()  # meta stays locked until COMMIT: gens commit in order
            gen = int(row[0])  # type: ignore[index]
            with db.cursor() as cur:
                keys = sorted({str(r.key) for r in fused})
                cur.executemany(SQL_CELL_UPSERT, self._cell_rows([scratch.cells[k] for k in keys], gen))
                pairs = sorted({(str(r.key), r.pass_row[0]) for r in fused})  # type: ignore[index]
                cur.executemany(SQL_CONTRIB_UPSERT,
                                [(k, v, *scratch.cells[k].contribs[v].to_row(), gen) for k, v in pairs])
                cur.executemany(SQL_PASS_INSERT, [(*r.pass_row, gen) for r in fused])  # type: ignore[misc]
        db.execute("COMMIT")
        return scratch, results, gen, cal_gen

    def _merge(self, scratch: Aggregator, results: list[IngestResult], gen: int | None, cal_gen: int) -> None:
        """After a commit: the batch's segments (as committed) into the map in memory, and its counters."""
        main = self.aggregator
        if cal_gen == self._cal_gen:
            for cell in scratch.cells.values():
                main.add_cell(cell)
            for r in results:
                if r.status == "fused" and r.pass_row is not None:
                    main.mark_seen(r.pass_row[0], r.pass_row[1])
            if gen is not None and gen == self._gen + 1:  # nobody else wrote since our last sync
                self._gen = gen
        for k in ("duplicate", "rejected"):
            main.counts[k] += scratch.counts[k]
        for code, n in scratch.rejected_by.items():
            main.rejected_by[code] = main.rejected_by.get(code, 0) + n
        main._new_by_vehicle.update(scratch._new_by_vehicle)
        main._new_total = scratch._new_total
        if len(main._new_by_vehicle) >= 100_000:  # as the aggregator does: only the current window's
            win = main._new_total[0]
            main._new_by_vehicle = {v: w for v, w in main._new_by_vehicle.items() if w[0] == win}
        self._recount()

    def ingest(self, items: Iterable[tuple[str, int, Mapping[str, Any]]], now_ns: int | None = None
               ) -> list[IngestResult]:
        """Fuse ``(vehicle, log_time_ns, segment message)`` items and commit them in one transaction.

        A bad item is rejected on its own (its result says why) and the others go in. A pass fused by
        another writer already is a duplicate. If the transaction fails (after its retries), the error is
        raised and nothing of the batch is in the database or in memory. ``now_ns``: the arrival time
        (default ``clock()``) for the new-segment rate windows.
        """
        self._writable()
        items = list(items)
        now = self.clock() if now_ns is None else now_ns
        with self._lock:
            pids, units = self._plan(items)
            scratch, results, gen, cal_gen = self._retrying(lambda: self._ingest_txn(items, pids, units, now))
            self._merge(scratch, results, gen, cal_gen)
            try:  # committed: a failed catch-up is only a stale cache (the next read or ingest retries it)
                self._sync_txn()
            except psycopg.Error as exc:
                self._rollback()
                self._refresh_errors += 1
                log.warning("fleet: map store %s: catch-up after ingest failed: %s", self.path,
                            self._scrub(exc))
            return results

    def _writable(self) -> None:
        if self.readonly:
            raise ConfigError(f"map store {self.path!r} is open read-only")
        if self._closed:
            raise ConfigError(f"map store {self.path!r} is closed")

    # ---- queries ----------------------------------------------------------------------------------
    def cells(self) -> list[MapCell]:
        with self._lock:
            self._maybe_refresh()
            return self.aggregator.sorted_cells()

    def cell(self, key: str) -> MapCell | None:
        with self._lock:
            self._maybe_refresh()
            return self.aggregator.cells.get(key)

    def in_bbox(self, min_lon: float, min_lat: float, max_lon: float, max_lat: float) -> list[MapCell]:
        with self._lock:
            self._maybe_refresh()
            return self.aggregator.in_bbox(min_lon, min_lat, max_lon, max_lat)

    def _read(self, query: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return self._retrying(lambda: self._db.execute(query, args).fetchall())

    def passes_of(self, key: str) -> list[dict[str, Any]]:
        """The fused passes of one map segment (the audit trail), oldest first (as ``MapStore.passes_of``)."""
        names = ("vehicle", "t_ns", "start_distance", "iri", "weight", "road_class", "confidence",
                 "iri_sigma", "gq_n0", "factor")
        if not isinstance(key, str) or not storable(key):
            return []
        rows = self._read(f"SELECT {', '.join(names)} FROM passes WHERE key = %s ORDER BY t_ns, vehicle",
                          (key,))
        return [dict(zip(names, r, strict=True)) for r in rows]

    def _raw_passes(self) -> list[RawPass]:
        return [RawPass(*r) for r in self._db.execute(f"SELECT {', '.join(RawPass._fields)} FROM passes "
                                                      "ORDER BY t_ns, vehicle, digest")]

    def raw_passes(self) -> list[RawPass]:
        """Every fused pass as reported, in a fixed order (time, vehicle, digest)."""
        with self._lock:
            return self._retrying(self._raw_passes)

    def _reference(self) -> dict[str, float]:
        return {k: v for k, v in self._db.execute("SELECT key, iri FROM reference")}

    def reference(self) -> dict[str, float]:
        """Segments of known IRI: key -> IRI (m/km)."""
        with self._lock:
            return self._retrying(self._reference)

    def _calibration(self) -> dict[str, VehicleCalibration]:
        rows = self._db.execute(SQL_CALIBRATION).fetchall()
        return {r[0]: calibration_from_row(r) for r in rows}

    def calibration(self) -> dict[str, VehicleCalibration]:
        """The stored per-vehicle factors (vehicles without one are absent: factor 1)."""
        with self._lock:
            return self._retrying(self._calibration)

    # ---- reference and calibration (exclusive: no ingest runs meanwhile) -------------------------------
    def set_reference(self, items: Iterable[tuple[str, float, str]], replace: bool = True) -> int:
        """Store ``(key, iri, source)`` reference segments (all replaced unless ``replace=False``)."""
        self._writable()
        items = list(items)

        def txn() -> int:
            db = self._db
            db.execute("BEGIN")
            db.execute("SELECT pg_advisory_xact_lock(%s)", (self._global_key,))
            keys = [it[0] for it in items if isinstance(it, (tuple, list)) and it and isinstance(it[0], str)
                    and storable(it[0])]
            known = {r[0] for r in db.execute("SELECT key FROM cells WHERE key = ANY(%s)", (keys,))}
            rows = []
            for item in items:
                try:
                    key, iri, source = item
                except (TypeError, ValueError):
                    raise ConfigError(f"map store: reference item {str(item)[:80]!r} is not "
                                      "(key, iri, source)") from None
                if key not in known:
                    raise ConfigError(f"map store: reference segment {key!r} is not a segment of this map")
                if not (isinstance(iri, (int, float)) and iri > 0 and iri < float("inf")):
                    raise ConfigError(f"map store: reference segment {key!r}: iri must be a positive number, "
                                      f"got {iri!r}")
                if not storable(str(source)):
                    raise ConfigError(f"map store: reference segment {key!r}: source {str(source)[:80]!r} "
                                      "holds a NUL or an unpaired surrogate")
                rows.append((key, float(iri), str(source)))
            if replace:
                db.execute("DELETE FROM reference")
            with db.cursor() as cur:
                cur.executemany("INSERT INTO reference VALUES (%s, %s, %s) ON CONFLICT (key) DO UPDATE "
                                "SET iri = EXCLUDED.iri, source = EXCLUDED.source", rows)
            db.execute("COMMIT")
            return len(rows)

        with self._lock:
            return self._retrying(txn)

    def _recalibrate(self, fit: Callable[[list[RawPass], dict[str, float]], dict[str, VehicleCalibration]],
                     updated_ns: int) -> dict[str, VehicleCalibration]:
        """One transaction under the map's exclusive lock: fit, store the factors, re-fuse every pass."""
        self._writable()

        def txn() -> dict[str, VehicleCalibration]:
            db = self._db
            db.execute("BEGIN ISOLATION LEVEL READ COMMITTED")
            db.execute("SELECT pg_advisory_xact_lock(%s)", (self._global_key,))
            raw = self._raw_passes()
            fitted = fit(raw, self._reference())
            cals = [c for c in fitted.values() if c.method != "none"]
            agg = Aggregator(self.aggregator.params, self.aggregator.limits)
            for row in db.execute(f"SELECT {', '.join(CELL_COLS)} FROM cells ORDER BY key"):
                agg.add_cell(cell_from_row(row))
            agg.calibration = {c.vehicle: c for c in cals}
            applied = agg.rebuild(raw)
            gen = int(db.execute(SQL_NEXT_GEN).fetchone()[0])  # type: ignore[index]
            db.execute("UPDATE meta SET value = (value::bigint + 1)::text WHERE name = 'calibration_gen'")
            db.execute("DELETE FROM calibration")
            db.execute("DELETE FROM contrib")
            with db.cursor() as cur:
                cur.executemany("INSERT INTO calibration VALUES (%s, %s, %s, %s, %s, %s, %s)",
                                [calibration_row(c, updated_ns) for c in cals])
                cur.executemany("UPDATE passes SET weight = %s, factor = %s, gen = %s "
                                "WHERE vehicle = %s AND digest = %s",
                                [(w, f, gen, p.vehicle, p.digest)
                                 for p, (w, f) in zip(raw, applied, strict=True)])
                cur.executemany(SQL_CELL_UPSERT, self._cell_rows(agg.sorted_cells(), gen))
                cur.executemany(SQL_CONTRIB_UPSERT, [(k, v, *vc.to_row(), gen)
                                                      for k, c in sorted(agg.cells.items())
                                                      for v, vc in sorted(c.contribs.items())])
            db.execute("COMMIT")
            return fitted

        with self._lock:
            fitted = self._retrying(txn)
            self._retrying(self._sync_txn)  # calibration_gen moved: the whole map again
            return fitted

    def calibrate(self, *, min_passes: int = 3, relative: bool = False) -> dict[str, VehicleCalibration]:
        """Fit every vehicle's factor from the passes and the reference, store it and re-fuse the map."""
        def fit(raw: list[RawPass], ref: dict[str, float]) -> dict[str, VehicleCalibration]:
            return fit_calibration(((p.vehicle, p.key, p.iri) for p in raw), ref, min_passes=min_passes,
                                   relative=relative)

        return self._recalibrate(fit, 0)

    def set_calibration(self, cals: Iterable[VehicleCalibration], *, updated_ns: int = 0,
                        _raw: list[RawPass] | None = None) -> None:
        """Replace the per-vehicle factors and re-fuse every pass with them, in one transaction.

        A vehicle absent from ``cals`` (or with method ``none``) gets factor 1. (``_raw`` is ignored: the
        passes are read inside the transaction.)
        """
        given = {c.vehicle: c for c in cals}
        self._recalibrate(lambda raw, ref: given, updated_ns)

    # ---- the rest ---------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        with self._lock:
            self._maybe_refresh()
            agg = self.aggregator
            classes = {k: sum(1 for c in agg.cells.values() if c.road_class == k) for k in CLASS_LETTERS}
            return {**agg.stats(), "path": self.path, "backend": "postgresql", "retries": self._retries,
                    "refresh_errors": self._refresh_errors, "classes": classes}

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._db.close()

    def __enter__(self) -> PgMapStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
