"""Helpers for the fleet tests (importable by spawned worker processes)."""

from __future__ import annotations

import socket
from pathlib import Path

from roadstream.fleet.batch_replay import segments_from_mcap


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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
