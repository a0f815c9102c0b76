"""Fusion and spatial keys of the fleet aggregator."""

from __future__ import annotations

import math

import pytest
from fleet_helpers import segment

from roadstream.fleet.aggregator import Aggregator, FusionParams, geohash, parse_segment_key


def test_geohash_matches_the_reference_value():
    assert geohash(57.64911, 10.40744, 11) == "u4pruydqqvj"


def test_inverse_variance_fusion_with_floor_and_spread():
    agg = Aggregator(FusionParams(sigma_floor=0.05, sigma_floor_rel=0.0))
    agg.ingest("a", 1, segment(48.0, 11.0, iri=2.0, sigma=0.1))
    agg.ingest("b", 2, segment(48.0, 11.0, iri=4.0, sigma=0.2))
    agg.ingest("c", 3, segment(48.0, 11.0, iri=3.0, sigma=0.001))  # floored to 0.05
    (cell,) = agg.cells.values()
    w = [1 / 0.1**2, 1 / 0.2**2, 1 / 0.05**2]
    x = [2.0, 4.0, 3.0]
    mean = sum(wi * xi for wi, xi in zip(w, x, strict=True)) / sum(w)
    assert cell.passes == 3 and cell.iri == pytest.approx(mean)
    assert cell.iri_sigma == pytest.approx(1 / math.sqrt(sum(w)))
    var = sum(wi * (xi - mean) ** 2 for wi, xi in zip(w, x, strict=True)) / sum(w)
    assert cell.spread == pytest.approx(math.sqrt(var))
    assert cell.last_ns == 3 and cell.first_ns == 1 and len(cell.vehicles) == 3


def test_class_vote_is_confidence_weighted():
    agg = Aggregator()
    agg.ingest("a", 1, segment(48.0, 11.0, cls="C", conf=0.95))
    agg.ingest("b", 2, segment(48.0, 11.0, cls="B", conf=0.4))
    agg.ingest("c", 3, segment(48.0, 11.0, cls="B", conf=0.4))
    (cell,) = agg.cells.values()
    assert cell.road_class == "C" and 0.5 < cell.confidence < 1.0
    agg.ingest("d", 4, segment(48.0, 11.0, cls="B", conf=0.9))
    assert cell.road_class == "B"


def test_duplicates_invalid_and_unpositioned_segments_are_not_fused():
    agg = Aggregator()
    s = segment(48.0, 11.0)
    assert agg.ingest("a", 1, s).status == "fused"
    assert agg.ingest("a", 1, s).status == "duplicate"
    assert agg.ingest("a", 5, dict(s, valid=False, flags=["low_speed"])).reason == "flagged low_speed"
    assert agg.ingest("a", 6, dict(s, iri=None)).reason == "no iri"
    bad = dict(s, start={"latitude": None, "longitude": None})
    assert agg.ingest("a", 7, bad).reason == "no position"
    assert agg.stats() == {"cells": 1, "fused": 1, "duplicate": 1, "rejected": 3, "created": 1, "outliers": 0,
                           "rejected_by": {"flagged": 1, "no_iri": 1, "no_position": 1}}


def test_matching_by_radius_and_heading_gives_stable_keys():
    agg = Aggregator()
    r1 = agg.ingest("a", 1, segment(48.0, 11.0))
    # 10 m further north: same map segment, key unchanged
    r2 = agg.ingest("b", 2, segment(48.0 + 10 / 111_195, 11.0))
    # the opposite direction of the same road: its own segment
    r3 = agg.ingest("c", 3, segment(48.0009, 11.0, dlat=-0.0009))
    # the next 100 m: its own segment
    r4 = agg.ingest("d", 4, segment(48.0009, 11.0))
    assert r1.key == r2.key and len({r1.key, r3.key, r4.key}) == 3
    gh, heading = parse_segment_key(r1.key)
    assert len(gh) == 9 and heading == 0 and parse_segment_key(r3.key)[1] == 180
    with pytest.raises(ValueError):
        parse_segment_key("nope")


def test_bbox_selects_segments_with_an_end_inside():
    agg = Aggregator()
    agg.ingest("a", 1, segment(48.0, 11.0))
    agg.ingest("a", 2, segment(48.5, 11.5, iri=5.0))
    assert [c.iri for c in agg.in_bbox(10.9, 47.9, 11.1, 48.1)] == [3.0]
    assert len(agg.in_bbox(10, 47, 12, 49)) == 2
