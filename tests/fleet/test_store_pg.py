"""The PostgreSQL map store against a real PostgreSQL server (tests/fleet/pg_helpers.py starts one).

* it builds the same map as the SQLite store from the same passes (and the same after a recalibration);
* several processes writing overlapping passes at once (same segments, both directions, redeliveries)
  fuse every pass exactly once, create no segment twice, and end with the single-writer map;
* a restart (close, reopen) serves the same map; hostile values are rejected as the SQLite store rejects
  them; a failed or retried transaction and a server restart lose nothing and count nothing twice.
"""

from __future__ import annotations

import math
import multiprocessing
import random
import uuid
from typing import Any

import psycopg
import pytest
from fleet_helpers import segment
from pg_helpers import PgServer, cache_view, pg_server_fixture, writer_process  # noqa: F401 - pg_server

from roadstream.core.errors import ConfigError
from roadstream.fleet.aggregator import Aggregator, FusionParams, MapCell
from roadstream.fleet.calibration import VehicleCalibration
from roadstream.fleet.store import MapStore, open_store
from roadstream.fleet.store_pg import PgMapStore, parse_pg_url

DAY_NS = 86_400 * 10**9
T0 = 20 * DAY_NS  # every pass of the concurrent test in one vehicle window (order-independent sums)


@pytest.fixture
def schema() -> str:
    """A fresh PostgreSQL schema name per test (one server, one map per test)."""
    return f"t_{uuid.uuid4().hex[:12]}"


def full_view(cells: list[MapCell]) -> dict[str, dict[str, Any]]:
    """Everything a map segment serves and is fused from, by key."""
    out = {}
    for c in cells:
        out[c.key] = {"geometry": (c.start_lat, c.start_lon, c.end_lat, c.end_lon, c.heading, c.length_m),
                      "passes": c.passes, "vehicles": sorted(c.vehicles), "trimmed": c.trimmed,
                      "first_ns": c.first_ns, "last_ns": c.last_ns, "road_class": c.road_class,
                      "values": (c.iri, c.iri_sigma, c.spread, c.confidence, c.gq_n0, c.sw, c.swx, c.sc,
                                 *c.votes),
                      "contribs": {v: vc.to_row() for v, vc in sorted(c.contribs.items())}}
    return out


def cal_view(cals: dict[str, VehicleCalibration]) -> dict[str, str]:
    """Calibrations comparable with ==: NaN sigmas and spreads as their repr."""
    return {v: repr(c) for v, c in cals.items()}


def assert_same_map(got: dict[str, dict[str, Any]], want: dict[str, dict[str, Any]],
                    contribs: bool = True) -> None:
    assert sorted(got) == sorted(want)
    for key, w in want.items():
        g = got[key]
        for name in ("geometry", "passes", "vehicles", "trimmed", "first_ns", "last_ns", "road_class"):
            assert g[name] == w[name], (key, name, g[name], w[name])
        for a, b in zip(g["values"], w["values"], strict=True):
            same = (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)
            assert same, (key, g, w)
        if contribs:
            assert g["contribs"] == w["contribs"], key


def varied_batches(seed: int = 3) -> list[list[tuple[str, int, dict]]]:
    """Batches of passes over 6 segments in both directions: 7 vehicles, jittered positions (matching),
    several days (vehicle windows), an outlier vehicle (trimming), redeliveries."""
    rng = random.Random(seed)
    items = []
    for k in range(60):
        v = k % 7
        seg = (k * 5) % 6
        north = (k // 6) % 2 == 0
        lat = 48.0 + seg * 0.0009 + rng.uniform(-4e-5, 4e-5)
        lon = 11.0 + rng.uniform(-4e-5, 4e-5)
        iri = (2.0 + 0.3 * seg + 0.05 * v) * (3.0 if v == 6 else 1.0) + rng.uniform(0, 0.1)
        msg = segment(lat if north else lat + 0.0009, lon, iri=iri, sigma=0.05 + 0.01 * v,
                      cls="ABC"[(seg + v) % 3], conf=0.55 + 0.05 * v, dlat=0.0009 if north else -0.0009,
                      start_distance=100.0 * k)
        items.append((f"car{v}", T0 + (k // 12) * DAY_NS + k, msg))
    batches = [items[i:i + 9] for i in range(0, len(items), 9)]
    batches.append(items[5:15])  # redeliveries
    return batches


def test_postgresql_store_builds_the_same_map_as_the_sqlite_store(pg_server: PgServer, schema: str, tmp_path):
    """Same batches into SQLite and into PostgreSQL (also with one batch-wide lock instead of unit locks):
    the same segments, values, vehicle sums, audit trail and counters; and again after a recalibration."""
    batches = varied_batches()
    with MapStore(tmp_path / "map.sqlite") as sq, open_store(pg_server.url(), schema=schema) as pg, \
            open_store(pg_server.url(), schema=schema + "_x", max_lock_units=1) as pgx:
        assert isinstance(pg, PgMapStore)
        for b in batches:
            want = [(r.status, r.key, r.created, r.code) for r in sq.ingest(b, now_ns=T0)]
            assert [(r.status, r.key, r.created, r.code) for r in pg.ingest(b, now_ns=T0)] == want
            assert [(r.status, r.key, r.created, r.code) for r in pgx.ingest(b, now_ns=T0)] == want
        ref = full_view(sq.cells())
        assert len(ref) == 12  # 6 segments, both directions
        assert any(v["trimmed"] for v in ref.values())  # an outlier vehicle left out
        for st in (pg, pgx):
            assert_same_map(full_view(st.cells()), ref)
            assert st.raw_passes() == sq.raw_passes()
            assert all(st.passes_of(k) == sq.passes_of(k) for k in ref)
            keep = ("cells", "fused", "duplicate", "rejected", "created", "outliers", "classes")
            assert {k: st.stats()[k] for k in keep} == {k: sq.stats()[k] for k in keep}
        survey = [(k, 2.2 + 0.1 * i, "survey") for i, k in enumerate(sorted(ref)[:4])]
        for st in (sq, pg, pgx):
            assert st.set_reference(survey) == 4
        cal = sq.calibrate(min_passes=2)
        assert cal_view(pg.calibrate(min_passes=2)) == cal_view(cal) == cal_view(pgx.calibrate(min_passes=2))
        assert any(c.method != "none" and c.factor != 1.0 for c in cal.values())
        recal = full_view(sq.cells())
        assert recal != ref
        for st in (pg, pgx):
            assert_same_map(full_view(st.cells()), recal)
            assert cal_view(st.calibration()) == cal_view(sq.calibration())
            assert st.reference() == sq.reference()
            assert st.passes_of(sorted(ref)[0]) == sq.passes_of(sorted(ref)[0])  # factor and weight per pass


def concurrent_passes() -> list[tuple[str, int, dict]]:
    """8 vehicles over 10 segments in both directions (exact geometry per segment), some twice: 200 passes."""
    items = []
    for seg in range(10):
        for north in (True, False):
            lat = 48.0 + seg * 0.0009 + (0.0 if north else 0.0009)
            for v in range(8):
                iri = 1.5 + 0.4 * seg + 0.07 * v + (0.2 if north else 0.0)
                for rep in range(2 if v < 4 and seg % 2 else 1):
                    msg = segment(lat, 11.0, iri=iri + 0.01 * rep, sigma=0.04 + 0.013 * v,
                                  cls="ABCD"[(seg + v) % 4], conf=0.5 + 0.047 * v,
                                  dlat=0.0009 if north else -0.0009, start_distance=100.0 * seg + rep)
                    items.append((f"veh{v}", T0 + seg * 10**9 + v * 10**6 + rep, msg))
    return items


def test_three_processes_writing_at_once_lose_nothing_and_double_nothing(pg_server: PgServer, schema: str):
    """Three aggregator processes open a new schema together (they create it at once), then ingest the same
    200 passes in different orders and batch sizes (forward, backward with every batch partly redelivered,
    shuffled), so they create the same segments at the same time and fuse into the same segments: every pass
    is fused exactly once, each segment exists once, the map equals one writer's, and each writer's map in
    memory (its own commits plus its catch-ups with the others') equals the database's."""
    items = concurrent_passes()
    assert len(items) == 200
    fwd = [items[i:i + 7] for i in range(0, len(items), 7)] + [items[:40]]
    rev = items[::-1]
    bwd = [rev[max(0, i - 2):i + 5] for i in range(0, len(rev), 5)]  # each batch redelivers 2 of the last one
    shuf = items[:]
    random.Random(1).shuffle(shuf)
    mixed = [shuf[i:i + 11] for i in range(0, len(shuf), 11)]
    ctx = multiprocessing.get_context("spawn")
    barrier, out = ctx.Barrier(3), ctx.Queue()
    procs = [ctx.Process(target=writer_process, args=(pg_server.url(), schema, b, barrier, out))
             for b in (fwd, bwd, mixed)]
    for p in procs:
        p.start()
    try:
        reports = [out.get(timeout=120) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    assert all(r[0] == "ok" for r in reports), reports
    fused = [len(r[2]) for r in reports]
    assert sum(fused) == len(items)  # each pass fused by exactly one writer
    assert all(n > 0 for n in fused), fused  # each got to some passes first: they did race
    assert all(set(r[1]) <= {"fused", "duplicate"} for r in reports)
    single = Aggregator()
    single.ingest_many(items)
    want = full_view(single.sorted_cells())
    assert len(want) == 20
    per_cell = [(v, k) for k, c in single.cells.items() for v, vc in c.contribs.items()
                for _ in range(vc.passes)]
    assert sorted(p for r in reports for p in r[2]) == sorted(per_cell)  # (vehicle, segment) of every pass
    with open_store(pg_server.url(), schema=schema) as st:
        got = st.raw_passes()
        assert len(got) == len(items) and len({(p.vehicle, p.digest) for p in got}) == len(items)
        assert st.stats()["fused"] == len(items) and st.stats()["cells"] == 20
        assert_same_map(full_view(st.cells()), want, contribs=False)
        final = cache_view(st.cells())
        assert all(r[4] == final for r in reports)  # every writer's own map caught up exactly
        assert [r.status for r in st.ingest(items[::9])] == ["duplicate"] * len(items[::9])


HOSTILE: list[tuple[Any, Any, Any, str]] = [  # (message, vehicle, t_ns, code): what Aggregator.check rejects
    ({"start": [1, 2], "iri": 2.0}, "car9", 1, "malformed"),
    (segment(48.0, 11.0, iri=float("nan")), "car9", 1, "no_iri"),
    (segment(48.0, 11.0, iri=float("inf")), "car9", 1, "iri_range"),
    (segment(48.0, 11.0, iri=1e300), "car9", 1, "iri_range"),
    (segment(48.0, 11.0, iri="2.0"), "car9", 1, "malformed"),  # type: ignore[arg-type]
    (segment(48.0, 11.0, end={"latitude": float("inf"), "longitude": 11.0}), "car9", 1, "position_range"),
    (segment(48.0, 11.0, confidence=2.0), "car9", 1, "confidence"),
    (segment(48.0, 11.0, samples=-1), "car9", 1, "samples"),
    (segment(48.0, 11.0, valid=False), "car9", 1, "flagged"),
    (segment(48.0, 11.0), "x" * 129, 1, "vehicle"),
    (segment(48.0, 11.0), "car9", -5, "time"),
    (segment(48.0, 11.0), "car9", True, "time"),
    ("not an object", "car9", 1, "malformed"),
]
UNSTORABLE = ["car\x00evil", "car\ud800"]  # a NUL, an unpaired surrogate: no PostgreSQL text can hold them


def test_restart_serves_the_same_map_and_hostile_values_are_rejected(pg_server: PgServer, schema: str,
                                                                     tmp_path):
    good = [(f"car{i % 3}", T0 + i, segment(48.0 + (i % 4) * 0.0009, 11.0, iri=2.0 + 0.1 * i,
                                             sigma=0.05 + 0.01 * i, cls="AB"[i % 2], conf=0.6 + 0.01 * i))
            for i in range(24)]
    bad: list[Any] = [(v, t, m) for m, v, t, _ in HOSTILE]
    bad += [(v, T0, segment(48.0, 11.0)) for v in UNSTORABLE]
    bad += [("car1", 1), "not an item"]
    batch = good[:10] + bad + good[10:]
    ref = Aggregator()
    ref_res = ref.ingest_many(batch)
    url = pg_server.url() + f"?schema={schema}"  # the schema named in the URL this time
    with open_store(url) as st:
        res = st.ingest(batch)
        codes = [r.code for r in res[10:10 + len(bad)]]
        assert codes == [c for *_, c in HOSTILE] + ["vehicle"] * len(UNSTORABLE) + ["malformed", "malformed"]
        assert codes[:len(HOSTILE)] == [r.code for r in ref_res[10:10 + len(HOSTILE)]]  # Aggregator.check's
        assert all(r.reason for r in res[10:10 + len(bad)])
        assert "NUL or an unpaired surrogate" in res[10 + len(HOSTILE)].reason
        assert [r.status for r in res[:10] + res[10 + len(bad):]] == ["fused"] * 24
        before = full_view(st.cells())
        audit = {k: st.passes_of(k) for k in before}
        stats = st.stats()
        assert stats["fused"] == 24 and stats["rejected"] == len(bad) and stats["cells"] == 4
    with open_store(url) as st:  # the restart
        assert_same_map(full_view(st.cells()), before)
        assert {k: st.passes_of(k) for k in before} == audit
        assert st.stats()["fused"] == 24 and {p.vehicle for p in st.raw_passes()} == {"car0", "car1", "car2"}
        again = st.ingest(good + bad)
        assert [r.status for r in again[:24]] == ["duplicate"] * 24
        assert [r.status for r in again[24:]] == ["rejected"] * len(bad)
        assert_same_map(full_view(st.cells()), before)
    with MapStore(tmp_path / "map.sqlite") as sq:  # the SQLite store serves the same map (without the
        sq.ingest(good[:10] + bad[:len(HOSTILE)] + good[10:])  # surrogate id, which fails its whole batch)
        assert_same_map(full_view(sq.cells()), before)


def test_writers_and_readers_in_one_database_see_each_other(pg_server: PgServer, schema: str):
    """Two writers and a read-only store on one schema: each sees the other's passes (refresh, and after
    each ingest), a recalibration by one reaches the others, and the read-only one refuses to write."""
    items = concurrent_passes()[:60]
    with open_store(pg_server.url(), schema=schema) as a, open_store(pg_server.url(), schema=schema) as b:
        a.ingest(items[:30])
        assert [r.status for r in b.ingest(items[:40])] == ["duplicate"] * 30 + ["fused"] * 10
        with open_store(pg_server.url(), schema=schema, readonly=True, max_staleness_s=0.0) as ro:
            a.ingest(items[40:])
            b.refresh()
            want = full_view(a.cells())
            assert full_view(b.cells()) == want and full_view(ro.cells()) == want
            assert ro.stats()["fused"] == a.stats()["fused"] == b.stats()["fused"] == 60
            with pytest.raises(ConfigError, match="read-only"):
                ro.ingest(items[:1])
            a.set_calibration([VehicleCalibration("veh1", 1.1, 0.01, 5, "reference", 0.02)])
            b.refresh()
            recal = full_view(a.cells())
            assert recal != want and full_view(b.cells()) == recal and full_view(ro.cells()) == recal
            assert cal_view(b.calibration()) == cal_view(a.calibration())
            assert b.calibration()["veh1"].factor == 1.1


class FailAt:
    """A psycopg connection whose ``fail_at``-th COMMIT (or every one, ``fail_at=0``) raises ``exc()``."""

    def __init__(self, db: psycopg.Connection, exc: type[Exception], fail_at: int = 1) -> None:
        self._db, self.exc, self.fail_at, self.commits = db, exc, fail_at, 0

    def execute(self, query: Any, *args: Any) -> Any:
        if str(query).strip().upper() == "COMMIT":
            self.commits += 1
            if self.fail_at in (0, self.commits):
                raise self.exc("injected failure at COMMIT")
        return self._db.execute(query, *args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._db, name)


def test_retried_failed_and_cut_transactions_count_every_pass_once(pg_server: PgServer, schema: str):
    """A deadlock at COMMIT is retried (the batch fused once); one that keeps failing past the bound, and a
    non-retryable error, raise with nothing of the batch in memory or in the database (its redelivery is
    fused); a server restart cuts the connection: the store reconnects and the next batch goes in."""
    a, b, c, d = (concurrent_passes()[i:i + 30] for i in (0, 30, 60, 90))
    with open_store(pg_server.url(), schema=schema, max_retries=3) as st:
        real = st._db
        st._db = FailAt(real, psycopg.errors.DeadlockDetected)
        assert [r.status for r in st.ingest(a)] == ["fused"] * 30
        assert st.stats()["retries"] == 1 and st.stats()["fused"] == 30
        after_a = full_view(st.cells())
        for exc, fail_at in ((psycopg.errors.DeadlockDetected, 0), (psycopg.errors.DiskFull, 1)):
            st._db = FailAt(real, exc, fail_at)
            with pytest.raises(exc):
                st.ingest(b)
            st._db = real
            assert full_view(st.cells()) == after_a and st.stats()["fused"] == 30
            assert len(st.raw_passes()) == 30
        assert st.stats()["retries"] == 4  # 1, then the bound of 3
        assert [r.status for r in st.ingest(b)] == ["fused"] * 30  # the redelivery
        pg_server.restart()
        assert [r.status for r in st.ingest(c)] == ["fused"] * 30
        assert st.stats()["retries"] == 5  # the lost connection: reconnected, map reloaded, batch retried
        st.ingest(d)
        single = Aggregator()
        single.ingest_many(a + b + c + d)
        assert_same_map(full_view(st.cells()), full_view(single.sorted_cells()))
    with open_store(pg_server.url(), schema=schema) as st:
        assert st.stats()["fused"] == 120 and len(st.raw_passes()) == 120


def test_bad_urls_params_and_schemas_are_refused_clearly(pg_server: PgServer, schema: str):
    with open_store(pg_server.url(), schema=schema):
        pass
    with pytest.raises(ConfigError, match="fusion params"):
        open_store(pg_server.url(), FusionParams(match_radius_m=10.0), schema=schema)
    with pytest.raises(ConfigError, match="no map in schema"):
        open_store(pg_server.url(), schema=schema + "_none", readonly=True)
    with pytest.raises(ConfigError, match="cannot connect") as err:
        open_store("postgresql://map:s3cret@127.0.0.1:1/fleet", connect_timeout_s=2)
    assert "s3cret" not in str(err.value) and "map:***@" in str(err.value)
    for url, match in (("postgresql://u@h/db?schema=Bad-Name", "schema"),
                       ("mysql://u@h/db", "unknown URL scheme"),
                       ("postgresql://u@h/db?schema=a&schema=b", "given 2 times"),
                       ("postgresql://u@h/" + "x" * 5000, "at most 4096")):
        with pytest.raises(ConfigError, match=match):
            open_store(url)
    assert parse_pg_url("postgres://u:pw@h:5/db?sslmode=require&password=pw2")[2] == \
        "postgres://u:***@h:5/db?sslmode=require&password=%2A%2A%2A"


def test_the_fleet_command_exports_a_postgresql_map(pg_server: PgServer, schema: str, tmp_path):
    """`roadstream fleet --db postgresql://...` opens the shared store (open_store), as the service does."""
    import json

    from roadstream.cli import main

    url = f"{pg_server.url()}?schema={schema}"
    with open_store(url) as store:
        res = store.ingest([("car1", T0, segment(48.1, 11.5, iri=2.0)), ("car2", T0 + 1, segment(48.1, 11.5, iri=2.2))])
        assert [r.status for r in res] == ["fused", "fused"]
    out = tmp_path / "map.geojson"
    assert main(["fleet", "--db", url, "--export-geojson", str(out)]) == 0
    feats = json.loads(out.read_text())["features"]
    assert len(feats) == 1 and feats[0]["properties"]["passes"] == 2
