"""Store: one writer per database (a clear error for the second), and no lost update even without the lock."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.core.errors import ConfigError
from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.store import MapStore


def test_a_second_writer_is_refused_with_a_clear_error(tmp_path):
    """Before: a second aggregator opened the same database and the two overwrote each other's cells."""
    db = tmp_path / "map.sqlite"
    with MapStore(db) as st:
        st.ingest([("car1", 1, H.segment(48.0, 11.0))])
        with pytest.raises(ConfigError, match=r"open for writing by another .*pid \d+"):
            MapStore(db)
        code = ("import sys; from roadstream.fleet.store import MapStore\n"
                "try:\n    MapStore(sys.argv[1])\nexcept Exception as e:\n    print(type(e).__name__, e); sys.exit(3)")
        p = subprocess.run([sys.executable, "-c", code, str(db)], check=False, capture_output=True, text=True,
                           timeout=120,
                           cwd=Path(__file__).resolve().parents[2])
        assert p.returncode == 3 and "ConfigError" in p.stdout and "open for writing" in p.stdout, p
        with MapStore(db, readonly=True) as ro:  # a reader is fine beside the writer
            assert ro.stats()["fused"] == 1
            st.ingest([("car2", 2, H.segment(48.0, 11.0, iri=2.5))])
            ro.refresh()
            assert ro.stats()["fused"] == 2 and H.cell_view(ro) == H.cell_view(st)
            with pytest.raises(ConfigError, match="read-only"):
                ro.ingest([("car3", 3, H.segment(48.0, 11.0))])
    with MapStore(db) as st:  # closed: the next writer opens
        assert st.stats()["fused"] == 2


def test_writers_that_bypass_the_lock_lose_no_update(tmp_path):
    """Someone removes the lock file (it looked stale): two writers. Each write is a read-modify-write in one
    BEGIN IMMEDIATE transaction after catching up with the other's commits, so nothing is lost."""
    db = tmp_path / "map.sqlite"
    lock = db.with_name(db.name + ".lock")
    st1 = MapStore(db)
    if lock.exists():
        lock.unlink()
    st2 = MapStore(db)
    items = []
    for i in range(40):  # one map segment both fuse into, and new segments from both
        items.append((f"car{i}", i, H.segment(48.0, 11.0, iri=2.0 + 0.05 * (i % 5))))
        items.append((f"car{i}", 100 + i, H.segment(48.0 + 0.0009 * (1 + i % 6), 11.0, iri=3.0 + 0.01 * i)))
    try:
        for k in range(0, len(items), 2):
            (st1 if k % 4 else st2).ingest(items[k:k + 2])
        st1.ingest(items[:6])  # redeliveries the other writer fused: duplicates
        assert st1.stats()["duplicate"] == 6
    finally:
        st1.close()
        st2.close()
    ref = Aggregator()
    ref.ingest_many(items)
    with MapStore(db) as st:
        got = H.cell_view(st)
        assert st.stats()["fused"] == len(items) and len(st.raw_passes()) == len(items)
    assert {k: v[:2] for k, v in got.items()} == {k: v[:2] for k, v in H.cell_view(ref).items()}
    main = max(got.values(), key=lambda v: v[0])
    assert main[0] == 40 and main[1] == 40  # every pass and vehicle of the shared segment
    assert got == H.cell_view(ref)
