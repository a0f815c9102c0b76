"""Sensors, the time base of the scoring, and a 2-car quick run of the whole harness (tools/evaluate_population.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tools.population.cars import NOMINAL, truth_ratios
from tools.population.chain import ChainOutput
from tools.population.drives import drive_plan, plan_road
from tools.population.scoring import score_drive
from tools.population.sensors import EPOCH_NS, SensorSpec, antialias, measure, write_mcap
from tools.population.truth import simulate


@pytest.fixture(scope="module")
def drive() -> tuple:
    plan = drive_plan(900002, duration_s=20.0, lead_s=3.0)  # a joint road
    road = plan_road(plan, n_harmonics=400)
    return plan, simulate(NOMINAL, road, plan.speed, plan.duration_s, lead_s=plan.lead_s)


def test_sensors_sample_the_filtered_truth_at_their_times(drive: tuple) -> None:
    plan, truth = drive
    spec = SensorSpec(sigma_sprung=0.0, sigma_unsprung=0.0, acc_phase_ms=3, speed_offset_ms=7, speed_sigma=0.0)
    rec = measure(truth, spec, np.random.default_rng(0), plan.duration_s)
    t = (rec.acc_t_ns - EPOCH_NS) / 1e9
    assert np.allclose(np.diff(t), 0.01) and t[0] == pytest.approx(0.003)
    lp = antialias(truth.acc_unsprung, truth.rate_hz, spec)
    np.testing.assert_allclose(rec.acc_unsprung, np.interp(t, truth.t, lp), atol=1e-9)
    # the causal anti-alias filter delays the signal by ~10 ms (it is not compensated anywhere)
    full = np.interp(t, truth.t, truth.acc_sprung)
    lags = list(range(4))
    err = [np.sum((rec.acc_sprung[5 + k:] - full[5:full.size - k]) ** 2) for k in lags]
    assert int(np.argmin(err)) == 1
    ts = (rec.speed_t_ns - EPOCH_NS) / 1e9
    assert np.allclose(np.diff(ts), 0.02) and ts[0] == pytest.approx(0.010)
    assert not np.isin(rec.speed_t_ns, rec.acc_t_ns).any()


def test_recording_is_read_by_roadstream_as_the_input_contract(drive: tuple, tmp_path: Path) -> None:
    from roadstream.io.inputs import read_recording

    plan, truth = drive
    rec = measure(truth, plan.sensors, np.random.default_rng(1), plan.duration_s)
    write_mcap(rec, tmp_path / "in.mcap")
    s = read_recording(tmp_path / "in.mcap")
    assert len(s.suspension) == rec.acc_t_ns.size and len(s.speed) == rec.speed_t_ns.size
    assert len(s.gps) == rec.gps_t_ns.size
    np.testing.assert_array_equal(s.suspension.t_ns, rec.acc_t_ns)
    np.testing.assert_allclose(s.suspension["acc_sprung"], rec.acc_sprung)
    assert sum(s.counts.values()) == 0, s.counts


def test_scoring_uses_the_log_times_and_sees_a_one_sample_shift(drive: tuple) -> None:
    plan, truth = drive
    t_ns = EPOCH_NS + np.arange(10_000_000, int(plan.duration_s * 1e9), 10_000_000)
    z = truth.elevation_at((t_ns - EPOCH_NS) / 1e9)
    chain = ChainOutput(estimates={"fused": (t_ns, z), "narx": (t_ns, np.roll(z, 1))})
    res = score_drive(chain, truth, EPOCH_NS, plan.duration_s, truth_ratios(NOMINAL), NOMINAL)
    perfect, shifted = res["estimators"]["fused"], res["estimators"]["narx"]
    assert perfect["inband"]["r2"] == pytest.approx(1.0, abs=1e-9)
    assert perfect["iri"]["median_abs_rel_error"] == pytest.approx(0.0, abs=1e-9)
    assert all(p["r2"] == pytest.approx(1.0, abs=1e-9) for p in perfect["by_part"].values())
    assert perfect["iso_class"]["accuracy"] == 1.0
    assert shifted["inband"]["r2"] < 0.999  # 10 ms late at ~20-90 km/h is visible
    assert {p[0] for p in perfect["by_part"]} <= set("ABCDE")


def test_two_car_quick_run_writes_a_report_with_finite_numbers(tmp_path: Path) -> None:
    from tools.evaluate_population import main

    md, js = tmp_path / "p.md", tmp_path / "p.json"
    code = main(["--quick", "--cars", "2", "--duration", "32", "--workers", "0", "--out", str(md), "--json", str(js),
                 "--no-progress", "--no-baseline"])
    assert code == 0
    doc = json.loads(js.read_text())
    assert [c["seed"] for c in doc["cars"]] == [900000, 900001]
    assert all("error" not in c for c in doc["cars"]), [c.get("error") for c in doc["cars"]]
    for c in doc["cars"]:
        for name in ("narx", "pasckf", "fused", "smoother"):
            r2 = c["estimators"][name]["inband"]["r2"]
            assert math.isfinite(r2) and -50 < r2 <= 1.0, (c["seed"], name, r2)
        assert c["identification"]["identify_cli"]["available"], c["identification"]
    s = doc["summary"]
    assert s["cars_scored"] == 2
    for name in ("narx", "pasckf", "fused", "smoother"):
        assert math.isfinite(s["estimators"][name]["r2"]["p50"])
        assert s["estimators"][name]["iri"]["n"] > 0 and math.isfinite(s["estimators"][name]["iri"]["p50"])
    text = md.read_text()
    assert "## Targets" in text and ("PASS" in text or "FAIL" in text)
    assert text.count("| causal fused in-band R^2") >= 7


def test_identification_messages_are_read_in_every_known_shape() -> None:
    from tools.population.chain import parse_identified
    from tools.population.scoring import score_identification

    car = {"ms": 400.0, "mu": 50.0, "ks_l": 16000.0, "ks_n": 0.0, "cs_l": 1800.0, "cs_n": 0.0, "cs_a": -500.0,
           "kt": 2.0e5}
    want = {"ks_l/ms": 40.0, "cs_l/ms": 4.5, "cs_a/ms": -1.25, "kt/mu": 4000.0}
    for msg in ({"coefficients": {"ks_l_ms": 40.0, "cs_l_ms": 4.5, "cs_a_ms": -1.25, "kt_mu": 4000.0}},
                {"vehicle": car}, dict(want)):
        assert parse_identified(msg, NOMINAL) == pytest.approx(want)
    rel = parse_identified({"ratios": {"ks/ms": 1.1, "cs/ms": 0.9}}, NOMINAL)
    assert rel["ks_l/ms"] == pytest.approx(1.1 * 15680 / 400) and "cs_a/ms" not in rel
    s = score_identification(parse_identified({"coefficients": {"ks_l_ms": 44.0, "cs_a_ms": 1.0}}, NOMINAL),
                             truth_ratios(car), "t")
    assert s["rel_error"]["ks_l/ms"] == pytest.approx(0.1) and s["cs_a_sign_right"] is False
    assert score_identification({}, truth_ratios(car), "t")["available"] is False
