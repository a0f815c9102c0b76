"""Aggregator / store: one malformed message rejects only itself; memory and database change together."""

from __future__ import annotations

import sqlite3

import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.store import MapStore


def good_items(n: int = 200, t0: int = 0) -> list:
    return [(f"car{i % 4}", t0 + i, H.segment(48.0 + (i % 7) * 0.0009, 11.0, iri=2.0 + 0.01 * i + 1e-5 * t0,
                                               start_distance=100.0 * (t0 + i))) for i in range(n)]


MALFORMED = [  # (message, field named in the reason, code)
    ({"start": [1, 2], "iri": 2.0}, "'start'", "malformed"),
    (H.segment(48.0, 11.0, start_distance="x"), "'start_distance'", "malformed"),
    (H.segment(48.0, 11.0, flags=5), "'flags'", "malformed"),
    (H.segment(48.0, 11.0, iri="2.0"), "'iri'", "malformed"),
    (H.segment(48.0, 11.0, valid="yes"), "'valid'", "malformed"),
    (H.segment(48.0, 11.0, end={"latitude": "48", "longitude": 11.0}), "'end.latitude'", "malformed"),
    (H.segment(48.0, 11.0, confidence=[0.5]), "'confidence'", "malformed"),
    (H.segment(48.0, 11.0, road_class=7), "'road_class'", "malformed"),
    ("not an object", "object", "malformed"),
    (None, "object", "malformed"),
]


def test_one_malformed_message_in_a_batch_rejects_only_itself(tmp_path):
    """Before: the first malformed message raised out of the batch: the passes before it were fused in memory
    but never committed, the batch was reported failed, and its redelivery was taken for duplicates."""
    db = tmp_path / "map.sqlite"
    items = good_items()
    bad = [("car9", 10_000 + i, m) for i, (m, _, _) in enumerate(MALFORMED)]
    batch = items[:100] + bad + items[100:]
    with MapStore(db) as st:
        res = st.ingest(batch)
        assert [r.status for r in res] == ["fused"] * 100 + ["rejected"] * len(bad) + ["fused"] * 100
        for r, (_, field, code) in zip(res[100:100 + len(bad)], MALFORMED, strict=True):
            assert r.code == code and field in r.reason and r.reason.startswith("aggregator:"), r.reason
        stats = st.stats()
        assert stats["fused"] == 200 and stats["rejected"] == len(bad)
        assert stats["rejected_by"] == {"malformed": len(bad)}
        mem = H.cell_view(st)
    with MapStore(db) as st:  # the database holds what memory held
        assert H.cell_view(st) == mem and st.stats()["fused"] == 200
        assert [r.status for r in st.ingest(items)] == ["duplicate"] * 200
    ref = Aggregator()
    ref.ingest_many(items)
    assert H.cell_view(ref) == mem


def test_a_failed_commit_leaves_memory_as_the_database(tmp_path):
    """A transaction that fails (disk I/O error at COMMIT) raises, and the map in memory is the database's:
    before, memory kept the batch, so its redelivery was 'duplicate' and lost, and the next batch's cell rows
    wrote the lost passes' sums into the database (counted twice after a restart and redelivery)."""
    db = tmp_path / "map.sqlite"
    a, b, c = good_items(50, 0), good_items(50, 1000), good_items(50, 2000)
    with MapStore(db) as st:
        st.ingest(a)
        after_a = H.cell_view(st)
        real = st._db
        st._db = H.FailingConnection(real)
        with pytest.raises(sqlite3.OperationalError, match="disk I/O"):
            st.ingest(b)
        st._db = real
        assert H.cell_view(st) == after_a  # nothing of b in memory either
        assert [r.status for r in st.ingest(b)] == ["fused"] * 50  # the redelivery is fused, not a duplicate
        st.ingest(c)
        live = H.cell_view(st)
    ref = Aggregator()
    for part in (a, b, c):
        ref.ingest_many(part)
    assert live == H.cell_view(ref)
    with MapStore(db) as st:
        assert H.cell_view(st) == live
