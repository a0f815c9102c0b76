"""fleet-demo with the real estimator chain (narx -> pasckf -> arbiter in fusion mode)."""

from __future__ import annotations

import pytest

pytest.importorskip("zenoh")

from roadstream.fleet.demo import run_demo  # noqa: E402


def test_fused_map_from_the_real_estimators_beats_the_best_single_vehicle(tmp_path):
    res = run_demo(5, tmp_path, png=False, log=lambda *_: None)
    ev = res["evaluation"]
    assert ev["estimator"].startswith("narx")
    fused = ev["fused"]
    assert fused["segments"] == ev["truth_segments"] == 20
    assert fused["class_accuracy"] >= ev["best_single_class_accuracy"]
    assert fused["iri_median_abs_rel_error"] <= ev["best_single_iri_error"]
    # the targets for 5 vehicles: class >= 97 %, IRI error <= 3 %
    assert fused["class_accuracy"] >= 0.97
    assert fused["iri_median_abs_rel_error"] <= 0.03
