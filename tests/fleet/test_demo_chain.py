"""fleet-demo with the real estimator chain (narx -> pasckf -> arbiter in fusion mode), calibrated.

Measured (this test's seeds, `roadstream fleet-demo --vehicles 5 --out DIR`), on the 17 segments
outside the surveyed stretch (500-800 m) the vehicles are calibrated on: fused class accuracy
100 %, fused IRI median error 0.41 %; the single vehicles, calibrated, 0.18 % (car3, on 9
segments), 0.40 %, 0.51 %, 0.56 %, 0.77 %. Uncalibrated: fused 1.46 %, the cars 1.3-2.1 %: the
segments' IRI comes from the PASCKF's road, which is told each car's suspension, so cars with
different suspensions already report on one scale (factors 1.012-1.025). The fused map beats the
typical car but not always the best one: what is left is mostly common to all cars (the
estimators err alike on the same segment), which fusing cannot average out. The stand-in test
(tests/fleet/test_demo.py), with independent errors, shows the fusion beating the best vehicle.
"""

from __future__ import annotations

import pytest

pytest.importorskip("zenoh")

import json

from fleet_helpers import served_store

from roadstream.fleet.demo import run_demo
from roadstream.fleet.service import query_map


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet_demo_chain")
    return out, run_demo(5, out, png=False, log=lambda *_: None)


def test_fleet_map_from_the_real_estimators(demo):
    res = demo[1]
    assert res["estimator"].startswith("narx")
    ev = res["evaluation"]
    fused = ev["fused"]
    assert fused["segments"] == ev["truth_segments"] == 17
    assert fused["class_accuracy"] >= 0.97  # the class target for 5 vehicles
    assert fused["class_accuracy"] >= ev["best_single_class_accuracy"]
    assert fused["iri_median_abs_rel_error"] <= 0.03  # the target
    singles = sorted(v["iri_median_abs_rel_error"] for v in ev["vehicles"].values())
    # calibrated, the cars' own errors are a few tenths of a percent (fleet-demo): the robust fusion (each vehicle one
    # pass-equivalent per cell and day, outliers by median/MAD) stays inside the cars' spread, never worse
    assert fused["iri_median_abs_rel_error"] <= max(singles)
    raw = res["evaluation_uncalibrated"]
    assert raw["fused"]["segments"] == 17
    # the calibration takes each car's amplitude error out: it must lower the fused error (measured 2026-12-17:
    # 0.23 % calibrated, 0.36 % without; before the resampler's 6-point interpolation the cars read further off
    # and the calibration halved it)
    assert fused["iri_median_abs_rel_error"] < raw["fused"]["iri_median_abs_rel_error"]
    assert raw["fused"]["iri_median_abs_rel_error"] <= 0.03  # one scale even before calibration
    factors = {v: c["factor"] for v, c in res["calibration"].items()}
    assert len(factors) == 5 and all(0.9 < f < 1.1 for f in factors.values())


def test_restarted_aggregator_serves_the_same_calibrated_map(demo):
    out, res = demo
    saved = json.loads((out / "map.geojson").read_text())
    with served_store(out / "map.sqlite") as (store, cli):
        assert query_map(cli, "roadstream/@v1/map/geojson") == saved
        served = query_map(cli, "roadstream/@v1/map/calibration")
        assert {c["vehicle"]: c for c in served["vehicles"]} == res["calibration"]
        assert all(c["method"] == "reference" and c["passes"] == 3 for c in res["calibration"].values())
        assert len(store.reference()) == 3
