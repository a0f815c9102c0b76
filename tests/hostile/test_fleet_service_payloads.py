"""The fleet service's ingest worker survives hostile segment payloads (a deep nesting killed it before)."""

from __future__ import annotations

import json

from roadstream.fleet.service import FleetService
from roadstream.fleet.store import MapStore


def test_nested_and_junk_payloads_are_counted_not_fatal(tmp_path) -> None:
    with MapStore(tmp_path / "map.sqlite") as store:
        svc = FleetService(store, session=None)  # the worker's ingest alone: no Zenoh needed
        svc._ingest([("car1", 1, b"[" * 65000), ("car1", 2, b"\xff\xfe"), ("car1", 3, json.dumps([1, 2]).encode())])
        assert svc._handled == 3 and svc._errors == 3
