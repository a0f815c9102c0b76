"""Helpers for the fleet tests (importable by spawned worker processes)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from roadstream.fleet.batch_replay import segments_from_mcap
from roadstream.io.zenoh_session import free_loopback_port as free_port


def segment(lat: float, lon: float, iri: float = 3.0, sigma: float | None = 0.1, cls: str = "B",
            conf: float | None = 0.8, dlat: float = 0.0009, dlon: float = 0.0, **extra: object) -> dict:
    msg = {"start_distance": 0.0, "end_distance": 100.0, "iri": iri, "iri_sigma": sigma, "iri_stroke": None,
           "road_class": cls, "gq_n0": 1e-4, "speed_mean": 10.0,
           "start": {"latitude": lat, "longitude": lon}, "end": {"latitude": lat + dlat, "longitude": lon + dlon},
           "samples": 1000, "confidence": conf, "valid": True, "flags": []}
    msg.update(extra)
    return msg


def flaky_job(path: str) -> list:
    """Fails on the first attempt at a file named 'flaky*' (leaves a marker), succeeds on the second."""
    p = Path(path)
    if p.name.startswith("flaky"):
        marker = p.with_suffix(".attempted")
        if not marker.exists():
            marker.write_text("1")
            raise RuntimeError("transient failure (first attempt)")
    return segments_from_mcap(path)


def recording(path: Path, vehicle: str, iri: float) -> None:
    """A vehicle's recorded /segments: 4 segments northwards from 48.0 N 11.0 E, IRI iri .. iri + 3."""
    from roadstream.io.mcap_io import McapJsonWriter

    with McapJsonWriter(path, metadata={"roadstream.graph": {"vehicle_id": vehicle, "stage": "sink"}}) as w:
        for k in range(4):
            w.write("/segments", "roadstream.Segment", (k + 1) * 10**9,
                    segment(48.0 + k * 0.0009, 11.0, iri=iri + k, start_distance=100.0 * k))


def write_logs(d: Path) -> Path:
    """a.mcap (car1), b.mcap (car2), flaky_c.mcap (car3, see flaky_job) and broken.mcap (not MCAP) in d."""
    recording(d / "a.mcap", "car1", 2.0)
    recording(d / "b.mcap", "car2", 2.4)
    recording(d / "flaky_c.mcap", "car3", 2.2)
    (d / "broken.mcap").write_bytes(b"this is not an mcap file")
    return d


@contextlib.contextmanager
def served_store(path: Path) -> Iterator[tuple[Any, Any]]:
    """Reopen a map store, serve it with a FleetService on a fresh loopback port; yields (store, client session)."""
    from roadstream.core.graph import ZenohSettings
    from roadstream.fleet.service import FleetService
    from roadstream.fleet.store import MapStore
    from roadstream.io.zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    store = MapStore(path)
    srv = open_session(ZenohSettings(mode="peer", listen=(ep,)))
    svc = FleetService(store, srv).start()
    cli = open_session(ZenohSettings(mode="peer", connect=(ep,)))
    try:
        yield store, cli
    finally:
        cli.close()
        svc.stop()
        srv.close()
        store.close()
