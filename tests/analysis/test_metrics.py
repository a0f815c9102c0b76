"""Metrics M1-M4 (EVALUATION.md section 4)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from roadstream.analysis.iso8608 import N0
from roadstream.analysis.metrics import (
    bandpass_distance,
    m1_paper,
    m2_inband,
    m3_class_accuracy,
    m4_iri_error,
    paper_metrics,
)


def road(length_m: float, dx: float, gd_n0: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random-walk road with one-sided PSD Gd(n0) (n/n0)^-2 (see test_psd_iso)."""
    rng = np.random.default_rng(seed)
    n = round(length_m / dx) + 1
    q = 2 * math.pi**2 * N0**2 * gd_n0
    return np.arange(n) * dx, np.cumsum(rng.normal(0.0, math.sqrt(q * dx), n))


# --- M1 ----------------------------------------------------------------------------------


def test_rmse_at_least_mae_and_perfect_estimate() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=500)
    for _ in range(20):
        m = paper_metrics(y, y + rng.standard_t(2, 500) * 0.1)
        assert m.rmse >= m.mae > 0
    perfect = paper_metrics(y, y.copy())
    assert perfect.r2 == 1.0 and perfect.rmse == 0.0 and perfect.mae == 0.0


def test_offset_and_gain_give_the_expected_values() -> None:
    y = np.sin(np.linspace(0, 20 * np.pi, 2000, endpoint=False))  # var 0.5
    off = paper_metrics(y, y + 0.1)
    assert off.rmse == pytest.approx(0.1) and off.mae == pytest.approx(0.1)
    assert off.r2 == pytest.approx(1 - 0.01 / 0.5)
    half = paper_metrics(y, 0.5 * y)
    assert half.rmse == pytest.approx(0.5 * math.sqrt(0.5))
    assert half.mae == pytest.approx(0.5 * 2 / math.pi, rel=1e-3)
    assert half.r2 == pytest.approx(1 - 0.25)


def test_m1_starts_at_5_s() -> None:
    t = np.arange(0, 20, 0.01)
    y = np.sin(t)
    est = y.copy()
    est[t < 5] += 10.0  # the NARX warm-up: ignored by M1
    m = m1_paper(t, y, est)
    assert m.r2 == 1.0 and m.n == int(np.sum(t >= 5))
    est[t >= 5] += 0.01
    assert m1_paper(t, y, est).rmse == pytest.approx(0.01)
    with pytest.raises(ValueError, match="no sample after"):
        m1_paper(t[:100], y[:100], est[:100])


def test_nan_in_estimate_is_reported_by_field_not_dropped() -> None:
    t = np.arange(0, 10, 0.01)
    est = np.sin(t)
    est[600] = np.nan
    with pytest.raises(ValueError, match=r"estimate has 1 non-finite value.*index 600"):
        m1_paper(t, np.sin(t), est)
    with pytest.raises(ValueError, match="truth"):
        paper_metrics(np.full(3, np.inf), np.zeros(3))
    with pytest.raises(ValueError, match="equal length"):
        m1_paper(t, np.sin(t), np.zeros(5))


# --- M2 ----------------------------------------------------------------------------------


def test_m2_removes_a_long_wavelength_drift() -> None:
    x, y = road(600.0, 0.05, 256e-6, seed=1)
    drift = 0.05 * np.sin(2 * np.pi * x / 60.0)  # 60 m wavelength, out of band
    raw = paper_metrics(y, y + drift)
    m = m2_inband(x, y, y + drift)
    assert raw.r2 < 0.9
    assert m.r2 > 0.995 and m.r == pytest.approx(1.0, abs=2e-3) and m.gain == pytest.approx(1.0, abs=5e-3)
    assert m.dx == pytest.approx(0.05) and m.n == x.size - 2 * 600


def test_m2_gain_offset_and_correlation() -> None:
    x, y = road(400.0, 0.05, 256e-6, seed=2)
    m = m2_inband(x, y, 0.67 * y + 3.0)  # the constant offset is out of band
    assert m.gain == pytest.approx(0.67, rel=1e-6) and m.std_ratio == pytest.approx(0.67, rel=1e-6)
    assert m.r == pytest.approx(1.0, abs=1e-9)
    assert m.r2 == pytest.approx(1 - 0.33**2, rel=1e-3)
    assert m.rmse >= m.mae


def test_m2_maps_time_samples_to_distance() -> None:
    xr, yr = road(700.0, 0.01, 256e-6, seed=3)
    t = np.arange(0, 60, 0.01)
    distance = 10 * t + 20 * (1 - np.cos(0.2 * t))  # speed 10 +/- 4 m/s
    truth_t = np.interp(distance, xr, yr)
    m = m2_inband(distance, truth_t, truth_t.copy(), dx=0.05)
    assert m.r2 == pytest.approx(1.0, abs=1e-12)
    noisy = m2_inband(distance, truth_t, truth_t + np.random.default_rng(0).normal(0, 1e-3, t.size), dx=0.05)
    assert 0.5 < noisy.r2 < 1.0


def test_bandpass_passes_the_band_and_stops_outside() -> None:
    dx = 0.05
    x = np.arange(0, 600, dx)
    inner = slice(1200, -1200)
    for wavelength, expect in ((5.0, 1.0), (1.0, 1.0), (100.0, 0.0), (0.2, 0.0)):
        s = np.sin(2 * np.pi * x / wavelength)
        amp = np.abs(bandpass_distance(s, dx)[inner]).max()
        assert amp == pytest.approx(expect, abs=0.02), wavelength


# --- M3 ----------------------------------------------------------------------------------


def test_m3_class_accuracy() -> None:
    x, y = road(500.0, 0.05, 256e-6, seed=4)
    same = m3_class_accuracy(x, y, y.copy())
    assert same.accuracy == 1.0 and same.n_segments == 5 and same.gd_ratio_median == 1.0
    assert {s.class_truth for s in same.segments} == {"C"}
    up_one = m3_class_accuracy(x, y, 2 * y)  # 4 x the PSD: exactly one class rougher
    assert up_one.accuracy == 0.0 and up_one.within_one == 1.0
    assert up_one.gd_ratio_median == pytest.approx(4.0)
    assert {s.class_estimate for s in up_one.segments} == {"D"}
    json.dumps(up_one.to_dict())
    with pytest.raises(ValueError, match="no full 100.0 m segment"):
        m3_class_accuracy(x[:1000], y[:1000], y[:1000])


# --- M4 ----------------------------------------------------------------------------------


def test_m4_iri_error() -> None:
    # dx < 0.25 m: the 250 mm average needs 0.25 m of profile past a segment's end.
    x, y = road(400.25, 0.05, 256e-6, seed=5)
    assert m4_iri_error(x[:-5], y[:-5], y[:-5]).n_segments == 3
    assert m4_iri_error(x, y, y.copy()).median_abs_rel_error == 0.0
    m = m4_iri_error(x, y, 1.2 * y + 0.3)
    assert m.n_segments == 4
    assert m.median_abs_rel_error == pytest.approx(0.2, rel=1e-9)
    assert all(s.iri_truth > 0 for s in m.segments)
    # Out-of-band drift barely moves IRI; in-band noise does.
    drift = m4_iri_error(x, y, y + 0.05 * np.sin(2 * np.pi * x / 200.0))
    assert drift.median_abs_rel_error < 0.02
    other = road(400.25, 0.05, 256e-6, seed=50)[1]  # an unrelated road of the same class
    in_band = m4_iri_error(x, y, y + other)
    assert in_band.median_abs_rel_error > 0.2
    d = m.to_dict()
    assert json.loads(json.dumps(d))["segments"][0]["start_m"] == 0.0


def test_to_dict_is_json_ready() -> None:
    x, y = road(300.0, 0.05, 64e-6, seed=6)
    for result in (paper_metrics(y, y + 0.001), m2_inband(x, y, y)):
        assert json.loads(json.dumps(result.to_dict())).keys() == result.to_dict().keys()
