"""Issue 13 (aggregator): a vehicle id the database cannot store must be rejected as ``vehicle``.

Before: ``"car\\ud800"`` (an unpaired UTF-16 surrogate, which JSON's ``\\ud800`` escape gives) was a
str of 1-64 characters, so ``Aggregator.check`` passed it; the SQLite store then failed on encoding
it to UTF-8 and the whole batch, good passes included, raised out of ``MapStore.ingest``.
"""

from __future__ import annotations

import importlib.util
import json
import uuid
from pathlib import Path

import pytest

from hostile import fleet_helpers as H
from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.store import MapStore, open_store

_spec = importlib.util.spec_from_file_location("hostile_pg_helpers",
                                               Path(__file__).resolve().parents[1] / "fleet" / "pg_helpers.py")
_pg = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_pg)
pg_server = _pg.pg_server_fixture  # the session fixture (skips without the server binaries)

BAD_IDS = ["car\ud800", "\udfff", "car\ud83d", "a\x00b", "car\ud800\udc00"]  # lone surrogates, NUL, a pair


def _items(n: int = 20) -> list:
    return [(f"car{i % 3}", i, H.segment(48.0 + (i % 5) * 0.0009, 11.0, iri=2.0 + 0.01 * i,
                                          start_distance=100.0 * i)) for i in range(n)]


@pytest.mark.parametrize("vid", BAD_IDS)
def test_check_rejects_an_id_that_is_not_valid_text(vid):
    agg = Aggregator()
    r = agg.ingest(vid, 1, H.segment(48.0, 11.0))
    assert r.status == "rejected" and r.code == "vehicle", r
    assert agg.stats()["rejected_by"] == {"vehicle": 1} and agg.stats()["cells"] == 0


def test_a_json_decoded_surrogate_id_reaches_check_as_such():
    """What a peer can send: the JSON escape decodes to the lone surrogate the store cannot encode."""
    vid = json.loads('"car\\ud800"')
    assert vid == "car\ud800"
    with pytest.raises(UnicodeEncodeError):
        vid.encode("utf-8")


@pytest.mark.parametrize("vid", BAD_IDS)
def test_one_bad_id_in_a_store_batch_rejects_only_itself(tmp_path, vid):
    items = _items()
    batch = items[:10] + [(vid, 10_000, H.segment(48.2, 11.0, iri=3.0))] + items[10:]
    with MapStore(tmp_path / "map.sqlite") as st:
        res = st.ingest(batch)
        assert [r.status for r in res] == ["fused"] * 10 + ["rejected"] + ["fused"] * 10
        assert res[10].code == "vehicle"
        stats = st.stats()
        assert stats["fused"] == 20 and stats["rejected_by"] == {"vehicle": 1}
        mem = H.cell_view(st)
    with MapStore(tmp_path / "map.sqlite") as st:  # the database holds what memory held
        assert H.cell_view(st) == mem


def test_valid_unicode_ids_are_still_accepted(tmp_path):
    ids = ["Fahrzeug-Ü1", "車両7", "car\U0001f697"]  # a pair-encoded emoji is a valid code point
    with MapStore(tmp_path / "map.sqlite") as st:
        res = st.ingest([(v, i, H.segment(48.0 + i * 0.01, 11.0)) for i, v in enumerate(ids)])
        assert [r.status for r in res] == ["fused"] * 3
    with MapStore(tmp_path / "map.sqlite") as st:
        assert {v for c in st.cells() for v in c.vehicles} == set(ids)


@pytest.mark.parametrize("vid", ["car\ud800", "a\x00b"])
def test_postgresql_store_rejects_the_same_ids_alone(pg_server, vid):
    """PostgreSQL text takes neither a lone surrogate nor NUL: the same check keeps them out of its batch."""
    pytest.importorskip("psycopg")
    schema = f"t_{uuid.uuid4().hex[:12]}"
    items = _items()
    batch = items[:10] + [(vid, 10_000, H.segment(48.2, 11.0, iri=3.0))] + items[10:]
    with open_store(pg_server.url(), schema=schema) as st:
        res = st.ingest(batch)
        assert [r.status for r in res] == ["fused"] * 10 + ["rejected"] + ["fused"] * 10
        assert res[10].code == "vehicle" and st.stats()["rejected_by"] == {"vehicle": 1}
        mem = H.cell_view(st)
    with open_store(pg_server.url(), schema=schema) as st:
        assert H.cell_view(st) == mem
