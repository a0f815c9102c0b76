"""Aggregator: values outside physical ranges are rejected (counted by code, the field and value named)."""

from __future__ import annotations

import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.store import MapStore

S = H.segment
BAD = {  # name: (vehicle, t_ns, message, code, text in the reason)
    "lat 500": ("car1", 1, S(500.0, 11.0), "position_range", "'start.latitude' = 500.0"),
    "lon 900": ("car1", 1, S(48.0, 900.0), "position_range", "'start.longitude' = 900.0"),
    "end lat -91": ("car1", 1, S(-90.0, 11.0, dlat=-1.0), "position_range", "'end.latitude'"),
    "lat inf": ("car1", 1, S(float("inf"), 11.0), "position_range", "inf"),
    "iri 1e300": ("car1", 1, S(48.0, 11.0, iri=1e300), "iri_range", "'iri' = 1e+300"),
    "iri 51": ("car1", 1, S(48.0, 11.0, iri=51.0), "iri_range", "[0, 50] m/km"),
    "iri negative": ("car1", 1, S(48.0, 11.0, iri=-1.0), "iri_range", "'iri' = -1.0"),
    "iri inf": ("car1", 1, S(48.0, 11.0, iri=float("inf")), "iri_range", "inf"),
    "iri_sigma negative": ("car1", 1, S(48.0, 11.0, sigma=-0.1), "iri_sigma", "'iri_sigma'"),
    "iri_sigma 1e300": ("car1", 1, S(48.0, 11.0, sigma=1e300), "iri_sigma", "'iri_sigma'"),
    "confidence 2": ("car1", 1, S(48.0, 11.0, conf=2.0), "confidence", "'confidence' = 2.0"),
    "gq_n0 negative": ("car1", 1, S(48.0, 11.0, gq_n0=-1e-4), "gq_n0", "'gq_n0'"),
    "gq_n0 1e300": ("car1", 1, S(48.0, 11.0, gq_n0=1e300), "gq_n0", "'gq_n0'"),
    "zero length": ("car1", 1, S(48.0, 11.0, dlat=0.0), "length", "segment length"),
    "50 km long": ("car1", 1, S(48.0, 11.0, dlat=0.45), "length", "segment length"),
    "samples -5": ("car1", 1, S(48.0, 11.0, samples=-5), "samples", "'samples' = -5"),
    "samples 1.5": ("car1", 1, S(48.0, 11.0, samples=1.5), "samples", "'samples' = 1.5"),
    "start_distance 1e300": ("car1", 1, S(48.0, 11.0, start_distance=1e300), "distance", "'start_distance'"),
    "end_distance nan": ("car1", 1, S(48.0, 11.0, end_distance=float("nan")), "distance", "'end_distance'"),
    "vehicle id 10 kB": ("x" * 10_000, 1, S(48.0, 11.0), "vehicle", "vehicle id"),
    "vehicle id empty": ("", 1, S(48.0, 11.0), "vehicle", "vehicle id"),
    "vehicle id not a string": (17, 1, S(48.0, 11.0), "vehicle", "vehicle id 17"),
    "time negative": ("car1", -1, S(48.0, 11.0), "time", "time -1"),
    "time 2^64": ("car1", 1 << 64, S(48.0, 11.0), "time", "time"),
    "time a float": ("car1", 1.5, S(48.0, 11.0), "time", "time 1.5"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_out_of_range_passes_are_rejected_and_counted(name):
    """Before: lat 500 / lon 900 and an IRI of 1e300 were stored (and the map served them)."""
    vehicle, t, msg, code, text = BAD[name]
    agg = Aggregator()
    r = agg.ingest(vehicle, t, msg)
    assert (r.status, r.code) == ("rejected", code) and text in r.reason, r.reason
    assert r.reason.startswith("aggregator:")
    assert agg.cells == {} and agg.stats()["rejected_by"] == {code: 1} and agg.counts["rejected"] == 1


def test_none_of_them_reaches_the_database_and_good_ones_still_do(tmp_path):
    db = tmp_path / "map.sqlite"
    with MapStore(db) as st:
        res = st.ingest([BAD[n][:3] for n in sorted(BAD)] + [("car1", 5, S(48.0, 11.0, iri=2.0))])
        assert [r.status for r in res] == ["rejected"] * len(BAD) + ["fused"]
        by = st.stats()["rejected_by"]
        assert sum(by.values()) == len(BAD) and by["position_range"] == 4 and by["iri_range"] == 4
    with MapStore(db) as st:
        (cell,) = st.cells()
        assert cell.passes == 1 and cell.iri == 2.0 and -90 <= cell.start_lat <= 90
        assert len(st.raw_passes()) == 1


def test_edges_of_the_ranges_are_accepted():
    agg = Aggregator()
    ok = [S(89.99, 179.99, iri=0.0, conf=0.0), S(-89.99, -179.99, iri=50.0, conf=1.0),
          S(0.0, 0.0, sigma=None, conf=None, gq_n0=None), S(10.0, 10.0, samples=0, gq_n0=0.0)]
    assert [agg.ingest("car1", i, m).status for i, m in enumerate(ok)] == ["fused"] * len(ok)
