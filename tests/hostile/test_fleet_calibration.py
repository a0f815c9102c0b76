"""Calibration: one vehicle's many passes cannot move the others' factors; absurd factors and bad survey files."""

from __future__ import annotations

import math

from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.calibration import fit_calibration, snap_reference

LEVELS = {f"k{i}": 2.0 + 0.5 * i for i in range(10)}
REF = {k: LEVELS[k] for k in ("k0", "k1", "k2")}


def fleet(factors: dict[str, float], skip_ref: tuple[str, ...] = ()) -> list:
    return [(v, k, iri / f) for v, f in factors.items() for k, iri in LEVELS.items()
            if not (v in skip_ref and k in REF)]


def test_many_passes_of_one_vehicle_weigh_as_one_vehicle_in_the_transfer():
    """Before: the transfer levels were a mean over passes, so 300 passes of one (calibrated) vehicle on the
    segments a new car shares set that car's factor."""
    passes = fleet({"car1": 1.0, "car2": 1.0, "car3": 1.0}) + fleet({"new": 1.1}, skip_ref=("new",))
    passes += [("liar", k, 3.0) for k in REF for _ in range(5)]  # calibrated on the reference: factor ~1 ...
    passes += [("liar", k, LEVELS[k] * 3) for k in LEVELS if k not in REF for _ in range(300)]  # ... then lies
    cal = fit_calibration(passes, REF)
    assert cal["new"].method == "transfer"
    assert abs(cal["new"].factor / 1.1 - 1) < 0.02, cal["new"]  # before: 2.7 (pulled by the liar)


def test_an_absurd_factor_is_refused():
    passes = fleet({"car1": 1.0}) + fleet({"broken": 1000.0})
    cal = fit_calibration(passes, REF)
    assert cal["car1"].method == "reference" and cal["broken"].method == "none" and cal["broken"].factor == 1.0
    rel = fit_calibration(fleet({"a": 1.0, "b": 1e4}), {}, relative=True)
    assert all(c.factor < 5 and c.factor > 0.2 for c in rel.values())


def test_bad_survey_features_are_listed_not_raised():
    agg = Aggregator()
    agg.ingest("car1", 1, {"start": {"latitude": 48.0, "longitude": 11.0}, "end": {"latitude": 48.0009,
                           "longitude": 11.0}, "iri": 2.0, "valid": True, "flags": []})
    ls = {"type": "LineString", "coordinates": [[11.0, 48.0], [11.0, 48.0009]]}
    bad = [5, "x", {"geometry": [1]}, {"geometry": {"type": "LineString", "coordinates": [[1], [2]]}},
           {"geometry": {"type": "LineString", "coordinates": [["a", "b"], [1, 2]]}},
           {"geometry": {"type": "LineString", "coordinates": [[11.0, 900.0], [11.0, 48.0]]}},
           {"geometry": {"type": "LineString", "coordinates": [[math.inf, 48.0], [11.0, 48.0]]}},
           {"geometry": {"type": "LineString", "coordinates": "abc"}},
           {"geometry": ls, "properties": {"iri": 1e300}}, {"geometry": ls, "properties": {"iri": True}},
           {"geometry": ls, "properties": [1]}]
    matched, problems = snap_reference(agg, bad + [{"geometry": ls, "properties": {"iri": 2.2}}])
    assert len(problems) == len(bad) and len(matched) == 1
