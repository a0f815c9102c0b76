"""Displacement PSD, resampling to distance, ISO 8608 classes and the unbiased Gd(n0) fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roadstream.analysis.iso8608 import (
    N0,
    class_bounds,
    class_gd_n0,
    classify,
    fit_gd_n0,
)
from roadstream.analysis.psd import displacement_psd, resample_to_distance

CLASS_MEANS = {"A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6, "E": 4096e-6}


def random_walk(length_m: float, dx: float, gd_n0: float, seed: int) -> np.ndarray:
    """Integrated white noise: one-sided PSD Gd(n) = q / (2 pi^2 n^2), q = 2 pi^2 n0^2 Gd(n0).

    Sampled at dx it is a random walk with step variance q dx; its sampled PSD is
    q dx^2 / (2 sin^2(pi n dx)), within 0.3 % of the continuous one up to 2 cycles/m at
    dx = 0.02 m.
    """
    rng = np.random.default_rng(seed)
    q = 2 * math.pi**2 * N0**2 * gd_n0
    return np.cumsum(rng.normal(0.0, math.sqrt(q * dx), round(length_m / dx)))


def harmonics(length_m: float, dx: float, gd_n0: float, seed: int) -> np.ndarray:
    """ISO 8608 harmonic superposition: amplitude sqrt(2 Gd(n_i) dn), random phases."""
    rng = np.random.default_rng(seed)
    dn = 0.01
    n = np.arange(0.01, 2.5, dn)
    n = n + rng.uniform(0, dn, n.size)  # one harmonic at a random place in each dn cell
    amp = np.sqrt(2 * gd_n0 * (n / N0) ** -2 * dn)
    phase = rng.uniform(0, 2 * math.pi, n.size)
    x = np.arange(round(length_m / dx)) * dx
    return np.sum(amp[:, None] * np.sin(2 * math.pi * n[:, None] * x[None, :] + phase[:, None]), axis=0)


# --- classes -----------------------------------------------------------------------------


def test_class_means_and_bounds_are_iso_8608() -> None:
    for letter, gd in CLASS_MEANS.items():
        assert class_gd_n0(letter) == pytest.approx(gd, rel=1e-12)
        assert classify(gd) == letter
        lo, hi = class_bounds(letter)
        assert math.isclose(math.sqrt(max(lo, gd / 2) * hi), gd, rel_tol=1e-12)
    assert class_gd_n0("h") == pytest.approx(262144e-6)
    assert class_bounds("A") == (0.0, 32e-6)
    assert class_bounds("H")[1] == math.inf
    # Bounds belong to the upper class; just below stays in the lower one.
    assert classify(32e-6) == "B" and classify(31.99e-6) == "A"
    assert classify(128e-6) == "C" and classify(127.99e-6) == "B"
    assert classify(8192e-6) == "F" and classify(1.0) == "H"


@pytest.mark.parametrize("bad", ["Z", "", "AB", "1"])
def test_unknown_class_letter_names_the_value(bad: str) -> None:
    with pytest.raises(ValueError, match=repr(bad)):
        class_gd_n0(bad)


def test_classify_rejects_negative_or_nan() -> None:
    with pytest.raises(ValueError, match="-1"):
        classify(-1e-6)
    with pytest.raises(ValueError, match="nan"):
        classify(float("nan"))


# --- PSD ---------------------------------------------------------------------------------


def test_white_noise_psd_level_and_parseval() -> None:
    dx, sigma = 0.05, 2e-3
    y = np.random.default_rng(0).normal(0, sigma, 40000)
    p = displacement_psd(y, dx, detrend="constant")
    inner = (p.n > 0.5) & (p.n < 9.5)
    # One-sided density of white noise: 2 sigma^2 dx (m^3)
    assert np.mean(p.g[inner]) == pytest.approx(2 * sigma**2 * dx, rel=0.02)
    assert np.trapezoid(p.g, p.n) == pytest.approx(sigma**2, rel=0.02)
    assert p.nperseg == 2000 and p.noverlap == 1000 and p.n_segments == 39


def test_psd_of_a_sine_integrates_to_its_variance_at_its_frequency() -> None:
    x = np.arange(0, 500, 0.1)
    p = displacement_psd(0.02 * np.sin(2 * np.pi * 0.37 * x), 0.1)
    assert p.n[np.argmax(p.g)] == pytest.approx(0.37, abs=0.01)
    assert np.trapezoid(p.g, p.n) == pytest.approx(0.02**2 / 2, rel=0.01)


# --- Gd(n0) fit --------------------------------------------------------------------------


@pytest.mark.parametrize("letter", list(CLASS_MEANS))
def test_fit_recovers_level_and_class_of_a_long_random_walk(letter: str) -> None:
    gd = CLASS_MEANS[letter]
    fit = fit_gd_n0(random_walk(1000.0, 0.02, gd, seed=ord(letter)), 0.02)
    assert fit.gd_n0 == pytest.approx(gd, rel=0.10)
    assert fit.road_class == letter
    assert fit.confidence > 0.99
    assert fit.band[0] >= 0.05 and fit.band[1] <= 2.0 and fit.n_bins == 196


@pytest.mark.parametrize("letter", ["A", "C", "E"])
def test_fit_recovers_level_and_class_of_harmonic_superposition(letter: str) -> None:
    gd = CLASS_MEANS[letter]
    fit = fit_gd_n0(harmonics(1000.0, 0.05, gd, seed=7), 0.05)
    assert fit.gd_n0 == pytest.approx(gd, rel=0.10)
    assert fit.road_class == letter


def test_fit_is_unbiased_over_many_seeds_and_its_error_bar_is_right() -> None:
    gd = 256e-6
    est = np.array([fit_gd_n0(random_walk(200.0, 0.02, gd, seed=s), 0.02).gd_n0 for s in range(120)])
    ratio = est / gd
    predicted_se = fit_gd_n0(random_walk(200.0, 0.02, gd, seed=0), 0.02).rel_std_error
    # Mean over 120 records: standard error ~0.6 %; a 3 % tolerance is 5 of them.
    assert ratio.mean() == pytest.approx(1.0, abs=0.03)
    assert ratio.std(ddof=1) == pytest.approx(predicted_se, rel=0.2)
    # The log-periodogram least-squares fit this estimator replaces is biased low:
    # same records, same band, fixed slope -2, level = exp(mean log(G_i (n_i/n0)^2)).
    log_ls = []
    for s in range(120):
        p = displacement_psd(random_walk(200.0, 0.02, gd, seed=s), 0.02)
        band = (p.n >= 0.05) & (p.n <= 2.0)
        log_ls.append(np.exp(np.mean(np.log(p.g[band] * (p.n[band] / N0) ** 2))))
    assert np.mean(log_ls) / gd < 0.85


def test_confidence_is_calibrated_for_roads_spread_over_classes() -> None:
    rng = np.random.default_rng(11)
    conf, hit = [], []
    for _ in range(300):
        gd = 32e-6 * 4 ** rng.uniform(0, 3)  # log-uniform over classes B-D
        y = np.cumsum(rng.normal(0, math.sqrt(2 * math.pi**2 * N0**2 * gd * 0.05), 1000))  # 50 m
        fit = fit_gd_n0(y, 0.05)
        conf.append(fit.confidence)
        hit.append(fit.road_class == classify(gd))
    assert np.mean(hit) < 0.97  # short records: the class is not always right...
    assert np.mean(conf) == pytest.approx(np.mean(hit), abs=0.05)  # ...and confidence says how often


def test_fit_waviness_parameter_is_used() -> None:
    # A white profile has waviness 0: with w = 0 the fitted level is its flat density.
    dx, sigma = 0.05, 1e-3
    y = np.random.default_rng(2).normal(0, sigma, 20000)
    flat = fit_gd_n0(y, dx, waviness=0.0)
    assert flat.gd_n0 == pytest.approx(2 * sigma**2 * dx, rel=0.05)
    assert fit_gd_n0(y, dx).gd_n0 > 10 * flat.gd_n0


def test_fit_band_outside_the_record_is_a_clear_error() -> None:
    y = random_walk(100.0, 0.25, 256e-6, seed=1)
    with pytest.raises(ValueError, match="no PSD bin in band"):
        fit_gd_n0(y, 0.25, band=(3.0, 5.0))  # above Nyquist (2 cycles/m)
    with pytest.raises(ValueError, match="band"):
        fit_gd_n0(y, 0.25, band=(2.0, 1.0))


# --- resampling --------------------------------------------------------------------------


def test_resample_time_series_to_distance_grid() -> None:
    t = np.arange(0, 20, 0.01)
    speed = 10 + 3 * np.sin(0.5 * t)
    distance = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * 0.01)])
    elevation = 0.01 * np.sin(2 * np.pi * distance / 8.0)
    grid, y = resample_to_distance(distance, elevation, 0.05)
    assert grid[0] == 0.0 and np.allclose(np.diff(grid), 0.05)
    assert grid[-1] <= distance[-1] < grid[-1] + 0.05
    np.testing.assert_allclose(y, 0.01 * np.sin(2 * np.pi * grid / 8.0), atol=2e-5)


def test_resample_averages_a_stop_and_rejects_going_backwards() -> None:
    grid, y = resample_to_distance(
        np.array([0.0, 1.0, 1.0, 1.0, 2.0]), np.array([0.0, 1.0, 2.0, 3.0, 2.0]), 1.0
    )
    assert grid.tolist() == [0.0, 1.0, 2.0] and y.tolist() == [0.0, 2.0, 2.0]
    with pytest.raises(ValueError, match="decreases at index 2"):
        resample_to_distance(np.array([0.0, 1.0, 0.5]), np.zeros(3), 0.1)
    with pytest.raises(ValueError, match="estimate has a non-finite value"):
        resample_to_distance(np.array([0.0, 1.0, 2.0]), np.array([0.0, np.nan, 0.0]), 0.1, name="estimate")


def test_fit_ignores_a_road_grade() -> None:
    # A 4 % grade is 4 m over a 100 m Welch segment; linear detrending keeps it out of the PSD.
    x = np.arange(50000) * 0.02
    y = random_walk(1000.0, 0.02, 64e-6, seed=5)
    flat, graded = fit_gd_n0(y, 0.02), fit_gd_n0(y + 0.04 * x, 0.02)
    assert graded.road_class == "B"
    assert graded.gd_n0 == pytest.approx(flat.gd_n0, rel=0.01)


@pytest.mark.parametrize("detrend", ["linear", "constant"])
def test_vectorised_welch_equals_scipy_welch(detrend: str) -> None:
    from scipy import signal

    from roadstream.analysis.psd import welch

    rng = np.random.default_rng(3)
    for n in (8, 9, 1001, 4003):
        y = np.cumsum(rng.normal(size=n)) + 0.01 * np.arange(n)  # a wander and a grade
        for nps in sorted({8, min(n, 9), min(n, 400), min(n, 401), n}):
            f1, g1 = signal.welch(y, fs=20.0, window="hann", nperseg=nps, noverlap=nps // 2, detrend=detrend,
                                  scaling="density")
            f2, g2 = welch(y, 20.0, nps, nps // 2, detrend)  # type: ignore[arg-type]
            assert np.array_equal(f1, f2)
            assert np.max(np.abs(g2 - g1)) <= 1e-12 * np.max(g1), (n, nps)
