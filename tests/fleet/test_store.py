"""SQLite persistence: a reopened store is the same map, and refuses other fusion params."""

from __future__ import annotations

import pytest
from fleet_helpers import segment

from roadstream.core.errors import ConfigError
from roadstream.fleet.aggregator import FusionParams
from roadstream.fleet.geojson import cell_feature
from roadstream.fleet.store import MapStore


def test_reopened_store_serves_the_same_map_and_dedups_across_restarts(tmp_path):
    db = tmp_path / "map.sqlite"
    items = [(f"car{i % 3}", i, segment(48.0 + (i % 4) * 0.0009, 11.0, iri=2.0 + 0.1 * i, sigma=0.05 + 0.01 * i,
                                        cls="AB"[i % 2], conf=0.6 + 0.01 * i)) for i in range(24)]
    with MapStore(db) as st:
        st.ingest(items[:12])
        st.ingest(items[12:])
        before = [cell_feature(c.to_message()) for c in st.cells()]
        passes = st.passes_of(st.cells()[0].key)
    with MapStore(db) as st:
        after = [cell_feature(c.to_message()) for c in st.cells()]
        assert after == before and st.passes_of(st.cells()[0].key) == passes
        res = st.ingest(items[:5])  # a replay of passes already fused
        assert [r.status for r in res] == ["duplicate"] * 5
        assert [cell_feature(c.to_message()) for c in st.cells()] == before
        assert st.stats()["fused"] == 24 and st.stats()["cells"] == 4


def test_store_refuses_other_fusion_params(tmp_path):
    db = tmp_path / "map.sqlite"
    MapStore(db).close()
    with pytest.raises(ConfigError, match="fusion params"):
        MapStore(db, FusionParams(match_radius_m=10.0))
