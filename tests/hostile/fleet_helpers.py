"""Helpers for the hostile fleet tests (tests/hostile/test_fleet_*.py).

The test files load this module by its path under the name ``hostile_fleet_helpers`` (each has
a four-line ``_helpers()``), so it never clashes with tests/fleet/fleet_helpers.py, whatever the
import mode or package layout of tests/.
"""

from __future__ import annotations

import math
import sqlite3
from typing import Any

import numpy as np

from roadstream.core.batch import Batch
from roadstream.io.zenoh_session import free_loopback_port as free_port  # noqa: F401 - for the test files

M_PER_DEG = 111_195.0  # metres per degree of latitude (the aggregator's earth radius)


def segment(lat: float, lon: float, iri: float = 3.0, sigma: float | None = 0.1, cls: str = "B",
            conf: float | None = 0.8, dlat: float = 0.0009, dlon: float = 0.0, **extra: object) -> dict:
    """A valid roadstream.Segment message of a 100 m segment northwards from (lat, lon)."""
    msg = {"start_distance": 0.0, "end_distance": 100.0, "iri": iri, "iri_sigma": sigma, "iri_stroke": None,
           "road_class": cls, "gq_n0": 1e-4, "speed_mean": 10.0,
           "start": {"latitude": lat, "longitude": lon}, "end": {"latitude": lat + dlat, "longitude": lon + dlon},
           "samples": 1000, "confidence": conf, "valid": True, "flags": []}
    msg.update(extra)
    return msg


def cell_view(store_or_agg: Any) -> dict[str, tuple]:
    """Every map segment's key -> (passes, vehicles, iri, iri_sigma, class, gq_n0), comparable across objects."""
    agg = getattr(store_or_agg, "aggregator", store_or_agg)
    out = {}
    for c in agg.sorted_cells():
        out[c.key] = (c.passes, len(c.vehicles), _r(c.iri), _r(c.iri_sigma), c.road_class, _r(c.gq_n0))
    return out


def _r(v: float) -> float | None:
    return None if not math.isfinite(v) else float(f"{v:.9g}")


class FailingConnection:
    """An sqlite3 connection whose ``fail_at``-th COMMIT raises (a disk I/O error at the worst moment)."""

    def __init__(self, db: sqlite3.Connection, fail_at: int = 1) -> None:
        self._db = db
        self._commits = 0
        self.fail_at = fail_at

    def execute(self, sql: str, *args: Any) -> Any:
        if sql.strip().upper().startswith("COMMIT"):
            self._commits += 1
            if self._commits == self.fail_at:
                raise sqlite3.OperationalError("disk I/O error")
        return self._db.execute(sql, *args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._db, name)


# ---- fleet-ingest -----------------------------------------------------------------------------
def grid(n: int, t0_ns: int = 1_000_000_000, seed: int = 0) -> Batch:
    """n rows of a resampled 100 Hz grid as the vehicle half sends it (port 'estimate')."""
    rng = np.random.default_rng(seed)
    t = t0_ns + np.arange(n, dtype=np.int64) * 10_000_000
    return Batch(t, {"acc_sprung": rng.normal(0, 0.3, n), "acc_unsprung": rng.normal(0, 2.0, n),
                     "speed": np.full(n, 12.0), "distance": 12.0 * 0.01 * np.arange(n),
                     "latitude": np.full(n, 48.0), "longitude": np.full(n, 11.0), "gap": np.zeros(n)})


class FakeSession:
    """Records session.put calls (key, payload) as FleetIngestService makes them."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: Any, payload: Any, **kw: Any) -> None:
        self.puts.append((str(key), bytes(payload)))

    def estimates(self) -> dict[str, list]:
        """Decoded estimate frames per vehicle, in order."""
        from roadstream.io.zenoh_codec import decode_frame

        out: dict[str, list] = {}
        for key, payload in self.puts:
            out.setdefault(key.split("/")[3], []).append(decode_frame(payload))
        return out

    def rows(self, vid: str) -> int:
        return sum(len(f.batches["estimate"]) for f in self.estimates().get(vid, []) if not f.eos)


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


# ---- an aggregator process killed while it ingests ---------------------------------------------
def batch_of(b: int, n: int = 20) -> list[tuple[str, int, dict]]:
    """Batch b of a deterministic stream of passes (every message distinct) over ten map segments."""
    return [(f"car{(b + i) % 7}", b * 1000 + i,
             segment(48.0 + (i % 10) * 0.0009, 11.0, iri=2.0 + 0.001 * b + 0.1 * (i % 3),
                     start_distance=100.0 * (b * n + i)))
            for i in range(n)]


def ingest_forever(db: str) -> None:
    """What the killed process runs: batch after batch, printing 'ack <b>' once batch b is committed."""
    from roadstream.fleet.store import MapStore

    st = MapStore(db)
    b = 0
    while True:
        st.ingest(batch_of(b))
        print(f"ack {b}", flush=True)
        b += 1


if __name__ == "__main__":  # python fleet_helpers.py ingest DB
    import sys

    if sys.argv[1:2] == ["ingest"]:
        ingest_forever(sys.argv[2])
