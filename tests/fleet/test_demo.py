"""fleet-demo: 5 vehicles over Zenoh; the fused map beats the best single vehicle; a restart serves the same map.

The estimates come from the STAND-IN estimator (roadstream/fleet/standin.py: the truth road
with an emulated, vehicle-dependent error), so this measures the fusion, not the estimators,
and runs in seconds. `roadstream fleet-demo` itself runs the real estimator chain; with it the
NARX's amplitude gain (~0.9) is a bias common to every vehicle, which fusing passes cannot
remove (docs/fleet.md).
"""

from __future__ import annotations

import json

import pytest
from fleet_helpers import served_store

from roadstream.fleet.demo import DEFAULT_ROAD_SEED, DEFAULT_ROUTE, evaluate, run_demo
from roadstream.fleet.service import query_map

zenoh = pytest.importorskip("zenoh")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet_demo")
    # the stand-in's errors have no per-car bias (a zero-mean wandering gain): nothing to calibrate, and a
    # 300 m reference would only fit its noise (measured: fused error 0.76 % -> 1.55 %); the chain test calibrates
    return out, run_demo(5, out, png=True, log=lambda *_: None, estimator="standin", reference_m=None)


def test_every_vehicle_published_and_the_map_covers_the_route(demo):
    out, res = demo
    assert all(v["all_arrived"] and v["segments"] >= 12 for v in res["vehicles"])
    assert res["map"]["cells"] == res["evaluation"]["truth_segments"] == 20
    assert res["calibration"] == {} and res["evaluation_uncalibrated"] is None
    fc = json.loads((out / "map.geojson").read_text())
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 20
    for f in fc["features"]:
        assert f["geometry"]["type"] == "LineString" and len(f["geometry"]["coordinates"]) == 2
        p = f["properties"]
        assert p["iri"] > 0 and p["road_class"] in "ABCDE" and 0 < p["confidence"] <= 1 and p["passes"] >= 3
        assert p["time"].endswith("Z")
    assert (out / "map.png").stat().st_size > 10_000
    assert (out / "vehicles" / "car2" / "vehicle.yaml").read_text().startswith("ms: 480.0")


def test_fused_map_is_at_least_as_good_as_the_best_single_vehicle(demo):
    ev = demo[1]["evaluation"]
    fused = ev["fused"]
    assert fused["segments"] == 20
    assert fused["class_accuracy"] >= ev["best_single_class_accuracy"]
    assert fused["iri_median_abs_rel_error"] <= ev["best_single_iri_error"]
    assert fused["iri_median_abs_rel_error"] <= 0.03  # issue 7 target (stand-in estimates)


def test_restarted_aggregator_serves_the_same_map(demo):
    out, res = demo
    saved = json.loads((out / "map.geojson").read_text())
    with served_store(out / "map.sqlite") as (store, cli):
        served = query_map(cli, "roadstream/@v1/map/geojson")
        assert served == saved
        assert evaluate(store, DEFAULT_ROUTE, DEFAULT_ROAD_SEED) == res["evaluation"]
        assert query_map(cli, "roadstream/@v1/map/calibration") == {"vehicles": []}
