"""Per-vehicle IRI calibration: the fit, its use in the fusion, the store (re-fuse, restart, migration), the CLI."""

from __future__ import annotations

import json
import math
import random
import sqlite3

import pytest
from fleet_helpers import segment

from roadstream.analysis.iso8608 import classify
from roadstream.cli import main as cli_main
from roadstream.fleet.aggregator import Aggregator
from roadstream.fleet.calibration import VehicleCalibration, fit_calibration, snap_reference
from roadstream.fleet.store import MapStore

TRUE_FACTORS = {"car1": 1.05, "car2": 1.09, "car3": 0.97, "car4": 1.07, "car5": 1.20}
LEVELS = {f"k{i}": 2.0 + 0.7 * i for i in range(20)}  # the true IRI of 20 segments


def _passes(seed: int = 0, noise: float = 0.01, skip: dict[str, set[str]] | None = None):
    """Raw passes: true IRI / factor, with a multiplicative noise."""
    rng = random.Random(seed)
    out = []
    for v, f in TRUE_FACTORS.items():
        for k, iri in LEVELS.items():
            if skip and k in skip.get(v, set()):
                continue
            out.append((v, k, iri / f * math.exp(rng.gauss(0.0, noise))))
    return out


def test_reference_fit_recovers_each_vehicles_factor():
    ref = {k: LEVELS[k] for k in ("k5", "k6", "k7")}
    cal = fit_calibration(_passes(), ref)
    for v, f in TRUE_FACTORS.items():
        c = cal[v]
        assert c.method == "reference" and c.passes == 3
        assert abs(c.factor / f - 1) < 0.02, (v, c.factor, f)
        assert 0 < c.sigma < 0.03 and 0 <= c.spread < 0.05


def test_a_vehicle_that_never_drove_the_reference_is_calibrated_through_the_others():
    ref = {k: LEVELS[k] for k in ("k5", "k6", "k7")}
    cal = fit_calibration(_passes(skip={"car5": {"k5", "k6", "k7"}}), ref)
    assert cal["car5"].method == "transfer" and cal["car5"].passes == 17
    assert abs(cal["car5"].factor / TRUE_FACTORS["car5"] - 1) < 0.02
    assert cal["car5"].sigma > 0  # carries the others' calibration error too


def test_without_reference_vehicles_keep_factor_one_unless_relative():
    passes = _passes()
    cal = fit_calibration(passes, {})
    assert all(c.method == "none" and c.factor == 1.0 for c in cal.values())
    rel = fit_calibration(passes, {}, relative=True)
    assert all(c.method == "relative" for c in rel.values())
    assert math.isclose(math.prod(c.factor for c in rel.values()), 1.0, rel_tol=1e-9)  # geometric mean 1
    gm = math.prod(TRUE_FACTORS.values()) ** (1 / len(TRUE_FACTORS))
    for v, f in TRUE_FACTORS.items():  # right up to the fleet's common scale
        assert abs(rel[v].factor / (f / gm) - 1) < 0.02


def test_a_bad_pass_does_not_move_the_factor_and_too_few_passes_give_none():
    ref = {k: LEVELS[k] for k in ("k5", "k6", "k7", "k8", "k9")}
    passes = _passes() + [("car1", "k5", 50.0)]  # a pothole pass, or a mis-snapped one
    assert abs(fit_calibration(passes, ref)["car1"].factor / TRUE_FACTORS["car1"] - 1) < 0.02
    few = [("carX", "k5", 3.0), ("carX", "k6", 3.5), ("carX", "k7", float("nan"))]
    assert fit_calibration(few, ref)["carX"].method == "none"
    assert fit_calibration(few, ref, min_passes=2)["carX"].method == "reference"
    with pytest.raises(ValueError, match="min_passes"):
        fit_calibration(few, ref, min_passes=0)
    with pytest.raises(ValueError, match="factor"):
        VehicleCalibration("carX", factor=-1.0)
    with pytest.raises(ValueError, match="method"):
        VehicleCalibration("carX", factor=1.0, method="guess")


def test_the_fusion_applies_the_factor_to_iri_sigma_and_class():
    agg = Aggregator()
    agg.calibration = {"car2": VehicleCalibration("car2", 1.25, method="manual")}
    seg = segment(48.0, 11.0, iri=2.0, sigma=0.1, cls="B", gq_n0=1.0e-4)
    agg.ingest("car2", 1, seg)
    cell = next(iter(agg.cells.values()))
    assert math.isclose(cell.iri, 2.5)
    assert math.isclose(cell.iri_sigma, 0.125)
    assert math.isclose(cell.gq_n0, 1.0e-4 * 1.25**2)
    assert cell.road_class == classify(1.0e-4 * 1.25**2)
    agg.ingest("car1", 2, seg)  # uncalibrated: as reported
    assert cell.passes == 2 and cell.road_class in "BC"


def _build(store: MapStore) -> None:
    """Five cars over 20 segments along a meridian, each with its own bias."""
    rng = random.Random(1)
    items = []
    for i, k in enumerate(LEVELS):
        for v, f in TRUE_FACTORS.items():
            iri = LEVELS[k] / f * math.exp(rng.gauss(0.0, 0.01))
            items.append((v, i * 10 + 1, segment(48.0 + 0.0009 * i, 11.0, iri=iri, sigma=0.05 * iri, cls="B",
                                                 gq_n0=1e-4 / f**2)))
    store.ingest(items)


def _errors(store: MapStore) -> list[float]:
    cells = store.cells()  # sorted by key; keys are geohashes along the meridian: the same order as LEVELS
    by_lat = sorted(cells, key=lambda c: c.start_lat)
    return [abs(c.iri / LEVELS[f"k{i}"] - 1) for i, c in enumerate(by_lat)]


def test_store_calibrates_refuses_and_a_restart_serves_the_same_map(tmp_path):
    path = tmp_path / "map.sqlite"
    with MapStore(path) as st:
        _build(st)
        before = _errors(st)
        by_lat = sorted(st.cells(), key=lambda c: c.start_lat)
        st.set_reference([(by_lat[i].key, LEVELS[f"k{i}"], "survey") for i in (5, 6, 7)])
        cal = st.calibrate()
        after = _errors(st)
        saved = {c.key: c.to_message() for c in st.cells()}
        raw = st.passes_of(by_lat[0].key)
    assert sorted(before)[10] > 0.05  # the fleet's mean bias is in the uncalibrated map
    assert sorted(after)[10] < 0.01
    assert all(abs(cal[v].factor / f - 1) < 0.02 for v, f in TRUE_FACTORS.items())
    assert all(p["factor"] == pytest.approx(TRUE_FACTORS[p["vehicle"]], rel=0.02) for p in raw)
    assert all(abs(p["iri"] * TRUE_FACTORS[p["vehicle"]] / LEVELS["k0"] - 1) < 0.04 for p in raw)  # stay raw
    with MapStore(path) as st:
        assert {c.key: c.to_message() for c in st.cells()} == saved
        assert {v: c.factor for v, c in st.calibration().items()} == {v: c.factor for v, c in cal.items()}
        # a new pass of a calibrated car is fused calibrated
        key = min(st.cells(), key=lambda c: c.start_lat).key
        n0 = st.cell(key).passes
        st.ingest([("car5", 999, segment(48.0, 11.0, iri=LEVELS["k0"] / 1.2, sigma=0.1, cls="B"))])
        cell = st.cell(key)
        assert cell.passes == n0 + 1 and abs(cell.iri / LEVELS["k0"] - 1) < 0.01
        st.set_calibration([])  # back to raw: the map is the uncalibrated one again (plus that pass)
        assert st.calibration() == {}
        assert sorted(_errors(st))[10] > 0.05


def test_reference_must_name_map_segments(tmp_path):
    from roadstream.core.errors import ConfigError

    with MapStore(tmp_path / "m.sqlite") as st:
        _build(st)
        with pytest.raises(ConfigError, match="not a segment"):
            st.set_reference([("nosuchkey-000", 3.0, "x")])
        key = st.cells()[0].key
        with pytest.raises(ConfigError, match="positive"):
            st.set_reference([(key, -1.0, "x")])


def test_a_schema_1_store_is_migrated_and_keeps_its_map(tmp_path):
    path = tmp_path / "v1.sqlite"
    with MapStore(path) as st:
        _build(st)
        saved = {c.key: c.to_message() for c in st.cells()}
    db = sqlite3.connect(path)  # make it a schema-1 file: the passes table of version 1
    db.executescript("""
        CREATE TABLE p1 AS SELECT vehicle, digest, t_ns, start_distance, key, iri, weight, road_class, confidence
            FROM passes;
        DROP TABLE passes; ALTER TABLE p1 RENAME TO passes; DROP TABLE calibration; DROP TABLE reference;
        UPDATE meta SET value = '1' WHERE name = 'schema_version';""")
    db.commit()
    db.close()
    with MapStore(path) as st:
        assert {c.key: c.to_message() for c in st.cells()} == saved
        assert st.aggregator.counts["fused"] == 100
        by_lat = sorted(st.cells(), key=lambda c: c.start_lat)
        st.set_reference([(by_lat[i].key, LEVELS[f"k{i}"], "survey") for i in (5, 6, 7)])
        st.calibrate()
        assert sorted(_errors(st))[10] < 0.01
    with MapStore(path) as st:
        assert st.calibration()["car5"].method == "reference"


def _feature(lat0: float, lat1: float, iri: object) -> dict:
    return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[11.0, lat0], [11.0, lat1]]},
            "properties": {"iri": iri}}


def test_snap_reference_matches_by_midpoint_and_heading_and_says_why_not():
    agg = Aggregator()
    agg.ingest("car1", 1, segment(48.0, 11.0, iri=2.0))
    feats = [_feature(48.0, 48.0009, 2.2), _feature(48.0009, 48.0, 2.2),  # same place, other direction
             _feature(48.5, 48.5009, 2.2), _feature(48.0, 48.0009, "rough"), {"geometry": {"type": "Point"}}]
    matched, problems = snap_reference(agg, feats, source="survey.geojson")
    assert matched == [(next(iter(agg.cells)), 2.2, "survey.geojson")]
    assert len(problems) == 4
    assert "feature 1: no map segment" in problems[0] and "feature 3: property iri" in problems[2]
    assert "feature 4: geometry must be a LineString" in problems[3]


def test_cli_fleet_calibrate(tmp_path, capsys):
    path = tmp_path / "map.sqlite"
    with MapStore(path) as st:
        _build(st)
        lats = sorted(c.start_lat for c in st.cells())
    assert cli_main(["fleet-calibrate", "--db", str(path)]) == 2
    assert "no reference segments" in capsys.readouterr().err
    survey = tmp_path / "survey.geojson"
    survey.write_text(json.dumps({"type": "FeatureCollection", "features": [
        _feature(lats[i], lats[i] + 0.0009, LEVELS[f"k{i}"]) for i in (5, 6, 7)]}))
    assert cli_main(["fleet-calibrate", "--db", str(path), "--reference", str(survey)]) == 0
    out = capsys.readouterr()
    assert "3 reference segments" in out.err
    rows = {line.split()[0]: line.split() for line in out.out.splitlines()[1:]}
    assert set(rows) == set(TRUE_FACTORS) and all(r[-1] == "reference" for r in rows.values())
    assert float(rows["car5"][1]) == pytest.approx(1.20, rel=0.02)
    factors = tmp_path / "f.yaml"
    factors.write_text("car1: 1.5\n")
    assert cli_main(["fleet-calibrate", "--db", str(path), "--factors", str(factors)]) == 0
    assert "car1" in capsys.readouterr().out
    with MapStore(path) as st:
        assert {v: (c.factor, c.method) for v, c in st.calibration().items()} == {"car1": (1.5, "manual")}
    factors.write_text("car1: -2\n")
    assert cli_main(["fleet-calibrate", "--db", str(path), "--factors", str(factors)]) == 2
    assert "factor must be a positive number" in capsys.readouterr().err
    assert cli_main(["fleet-calibrate", "--db", str(tmp_path / "missing.sqlite")]) == 2
