"""The fleet service over hermetic Zenoh (loopback TCP, multicast off): ingest, queries, export."""

from __future__ import annotations

import json

import pytest
from fleet_helpers import free_port, segment

from roadstream.core.graph import ZenohSettings
from roadstream.fleet.service import FleetService, query_map
from roadstream.fleet.store import MapStore
from roadstream.io.zenoh_session import open_session

zenoh = pytest.importorskip("zenoh")


def test_service_fuses_published_segments_and_answers_queries(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    store = MapStore(tmp_path / "map.sqlite")
    srv = open_session(ZenohSettings(mode="peer", listen=(ep,)))
    svc = FleetService(store, srv, geojson_path=tmp_path / "live.geojson", export_every_s=0.01).start()
    cli = open_session(ZenohSettings(mode="peer", connect=(ep,)))
    try:
        assert query_map(cli, "roadstream/@v1/map/stats")["cells"] == 0  # also the route handshake
        for i, v in enumerate(["car1", "car2", "car1"]):
            cli.put(f"roadstream/@v1/vehicle/{v}/segments", json.dumps(segment(48.0, 11.0, iri=2.0 + i)))
        cli.put("roadstream/@v1/vehicle/car3/segments", json.dumps(segment(48.3, 11.3, iri=7.0)))
        cli.put("roadstream/@v1/vehicle/car3/segments", b"not json")
        assert svc.wait_for(5, timeout=10)
        stats = query_map(cli, "roadstream/@v1/map/stats")
        assert stats["cells"] == 2 and stats["fused"] == 4 and stats["unreadable"] == 1
        cells = query_map(cli, "roadstream/@v1/map/cells")["cells"]
        near = next(c for c in cells if c["passes"] == 3)
        assert near["vehicles"] == 2 and near["iri"] == pytest.approx(3.0)
        assert query_map(cli, f"roadstream/@v1/map/cell/{near['key']}") == near
        boxed = query_map(cli, "roadstream/@v1/map/cells?bbox=11.2,48.2,11.4,48.4")["cells"]
        assert [c["iri"] for c in boxed] == [7.0]
        fc = query_map(cli, "roadstream/@v1/map/**")
        assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 2
        with pytest.raises(LookupError, match="no map segment"):
            query_map(cli, "roadstream/@v1/map/cell/s000000000-000")
        with pytest.raises(LookupError, match="bbox"):
            query_map(cli, "roadstream/@v1/map/cells?bbox=1,2,3")
    finally:
        cli.close()
        svc.stop()
        srv.close()
        store.close()
    live = json.loads((tmp_path / "live.geojson").read_text())
    assert len(live["features"]) == 2
