"""fleet-demo on the street network: cars on different routes through the intersections build one map of
segments fixed to the ways; passes of one segment meet under one key; both directions apart.

Short drives (three cars, 900 m each) over config/network/demo_streets.geojson, with the STAND-IN
estimator (roadstream/fleet/standin.py: the truth road plus an emulated error) so it runs in seconds.
With a perfect estimator (error level 0) the fused IRI equals the truth IRI of the same fixed 100 m
to what the 100 Hz rows smooth away (~1 %): the cut, the lead-in and the truth follow one rule.
``roadstream fleet-demo --vehicles 5`` with the real estimators is measured in docs/network.md.
"""

from __future__ import annotations

import json

import pytest
from fleet_helpers import served_store

pytest.importorskip("zenoh")

from roadstream.fleet.demo import DEFAULT_NETWORK, DemoVehicle, run_network_demo  # noqa: E402
from roadstream.fleet.service import query_map  # noqa: E402

ROUTES = ("lindenweg:0:600;ulmenring:0:300", "ulmenring:300:0;lindenweg:600:0",
          "eichenweg:300:0;lindenweg:0:600")


def _fleet(quality: float) -> list[DemoVehicle]:
    return [DemoVehicle(f"car{i + 1}", {"ms": 1.0}, speed, quality, 100 + i)
            for i, speed in enumerate((36.0, 50.0, 60.0))]


@pytest.fixture(scope="module")
def perfect(tmp_path_factory):
    out = tmp_path_factory.mktemp("net_demo_perfect")
    return out, run_network_demo(3, out, DEFAULT_NETWORK, routes=ROUTES, png=False, log=lambda *_: None,
                                 estimator="standin", survey_ways=None, fleet=_fleet(0.0))


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    out = tmp_path_factory.mktemp("net_demo_noisy")
    return out, run_network_demo(3, out, DEFAULT_NETWORK, routes=ROUTES, png=True, log=lambda *_: None,
                                 estimator="standin", survey_ways=None, fleet=_fleet(1.0))


def test_segments_are_fixed_to_the_ways_and_both_directions_kept_apart(perfect):
    out, res = perfect
    assert all(v["all_arrived"] and not v["errors"] for v in res["vehicles"])
    assert [v["segments"] for v in res["vehicles"]] == [9, 9, 9]
    assert res["map"]["rejected"] == 0
    ev = res["evaluation"]
    cov = ev["coverage"]
    assert cov["lindenweg"]["segments"] == {"+": 6, "-": 6}
    assert cov["lindenweg"]["vehicles"] == ["car1", "car2", "car3"]
    assert cov["ulmenring"]["segments"] == {"+": 3, "-": 3}
    assert cov["eichenweg"]["segments"] == {"+": 0, "-": 3}
    assert res["map"]["cells"] == 21 == ev["fused"]["segments"]
    fc = json.loads((out / "map.geojson").read_text())
    keys = {f["properties"]["key"]: f["properties"]["passes"] for f in fc["features"]}
    # lindenweg forwards: car1 and car3, every pass of a bin under one key; backwards: car2 alone
    assert all(keys[f"lindenweg:+:{c}"] == 2 for c in range(0, 600, 100))
    assert all(keys[f"lindenweg:-:{c}"] == 1 for c in range(0, 600, 100))
    # the way's own geometry: lindenweg runs east along one latitude
    lats = {round(c[1], 6) for f in fc["features"] if f["properties"]["key"].startswith("lindenweg")
            for c in f["geometry"]["coordinates"]}
    assert len(lats) == 1
    assert (out / "network.geojson").exists()
    assert "network" in (out / "vehicles" / "car1" / "graph.yaml").read_text()


def test_a_perfect_estimator_meets_the_truth_of_the_fixed_segments(perfect):
    err = perfect[1]["evaluation"]["fused"]["iri_abs_rel_error"]
    assert err["median"] < 0.02 and err["worst"] < 0.03


def test_noisy_estimates_fuse_within_the_target(noisy):
    out, res = noisy
    f = res["evaluation"]["fused"]
    assert f["segments"] == 21 and f["iri_abs_rel_error"]["median"] <= 0.03
    assert f["class_accuracy"] >= 0.9
    assert (out / "map.png").stat().st_size > 10_000


def test_restarted_aggregator_serves_the_same_network_map(noisy):
    out, _ = noisy
    saved = json.loads((out / "map.geojson").read_text())
    with served_store(out / "map.sqlite") as (_store, cli):
        assert query_map(cli, "roadstream/@v1/map/geojson") == saved
        cell = query_map(cli, "roadstream/@v1/map/cell/lindenweg:+:300")
        assert cell["key"] == "lindenweg:+:300" and cell["passes"] == 2
        assert cell["length_m"] == pytest.approx(100, abs=1)
