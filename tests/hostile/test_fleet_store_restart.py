"""Store: an aggregator killed while it ingests, then restarted: no acknowledged pass lost, none counted twice."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.store import MapStore


def good_items(n: int, t0: int) -> list:
    return [(f"car{i % 4}", t0 + i, H.segment(48.0 + (i % 7) * 0.0009, 11.0, iri=2.0 + 0.01 * i + 1e-5 * t0,
                                               start_distance=100.0 * (t0 + i))) for i in range(n)]


def test_sigkill_during_ingest_then_restart_and_redelivery(tmp_path):
    """kill -9 in the middle of the ingest loop: the passes of every acknowledged batch are in the store after
    the restart (pass ids persisted), a redelivery of everything fuses each pass once, and the map equals one
    uninterrupted ingest."""
    db = tmp_path / "map.sqlite"
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("fleet_helpers.py")), "ingest", str(db)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[2])
    acked = -1
    try:
        t_end = time.monotonic() + 120
        while acked < 30:
            line = proc.stdout.readline()
            assert line and time.monotonic() < t_end, proc.stderr.read()[-2000:] if proc.poll() else "no ack"
            acked = int(line.split()[1])
    finally:
        proc.kill()  # SIGKILL: no cleanup, mid-batch most likely
        proc.wait()
    n = 20
    with MapStore(db) as st:  # the restart (the OS released the writer lock)
        stored = st.stats()["fused"]
        assert stored >= (acked + 1) * n and stored % n == 0  # every acknowledged batch, whole batches only
        done = stored // n
        redo = [it for b in range(done + 5) for it in H.batch_of(b)]
        res = st.ingest(redo)
        assert [r.status for r in res] == ["duplicate"] * (done * n) + ["fused"] * (5 * n)
        assert st.stats()["fused"] == len(redo) == len(st.raw_passes())
        got = H.cell_view(st)
    ref = Aggregator()
    ref.ingest_many(redo)
    assert got == H.cell_view(ref)


def test_restart_after_a_failed_commit_counts_every_pass_once(tmp_path):
    """The aggregator restarts after a failed transaction (the service reported the batch failed; the vehicles
    redeliver it): every acknowledged pass is kept, none counted twice."""
    db = tmp_path / "map.sqlite"
    a, b, c = good_items(50, 0), good_items(50, 1000), good_items(50, 2000)
    acked = []
    with MapStore(db) as st:
        acked += [r for r in st.ingest(a) if r.status == "fused"]
        real = st._db
        st._db = H.FailingConnection(real)
        with pytest.raises(sqlite3.OperationalError):
            st.ingest(b)
        st._db = real
        acked += [r for r in st.ingest(c) if r.status == "fused"]
    with MapStore(db) as st:  # the restart; then everything is redelivered
        res = st.ingest(a + b + c)
        assert [r.status for r in res] == ["duplicate"] * 50 + ["fused"] * 50 + ["duplicate"] * 50
        assert st.stats()["fused"] == 150 == len(acked) + 50
        got = H.cell_view(st)
    ref = Aggregator()
    for part in (a, c, b):  # the order they were fused in
        ref.ingest_many(part)
    assert got == H.cell_view(ref)
    assert sum(p for p, *_ in got.values()) == 150
