"""The harmonic road generator (tools/population/roads.py): its PSD is its class, class changes are continuous."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from tools.population.roads import CLASS_GD, N0, Part, build_road, harmonic_road, measured_profile


def _welch(z: np.ndarray, dx: float) -> tuple[np.ndarray, np.ndarray]:
    # one-sided PSD in cycles/m (scipy's 'density' scaling is one-sided for a real signal)
    return signal.welch(z, fs=1.0 / dx, nperseg=int(200 / dx), noverlap=int(100 / dx), window="hann")


@pytest.mark.parametrize("letter", list(CLASS_GD))
def test_psd_level_and_waviness_match_the_class(letter: str) -> None:
    dx = 0.05
    road = harmonic_road(CLASS_GD[letter], np.random.default_rng(11 + ord(letter)), n_harmonics=1500)
    z = road.on_grid(0.0, dx, int(3000 / dx))
    n, g = _welch(z, dx)
    band = (n >= 0.05) & (n <= 2.0)
    level = float(np.mean(g[band] * (n[band] / N0) ** 2))  # unbiased level estimate for waviness 2
    assert level == pytest.approx(CLASS_GD[letter], rel=0.15)
    slope = np.polyfit(np.log(n[band]), np.log(g[band]), 1)[0]
    assert slope == pytest.approx(-2.0, abs=0.1)
    # and the project's measuring stick agrees on the letter
    from roadstream.analysis.iso8608 import fit_gd_n0

    assert fit_gd_n0(z, dx).road_class == letter


def test_variance_is_the_integral_of_the_psd() -> None:
    gd = 256e-6
    road = harmonic_road(gd, np.random.default_rng(3))
    # sum of A_i^2 / 2 = integral of Gd(n) dn over the band = Gd(n0) n0^2 (1/n_lo - 1/n_hi)
    want = gd * N0 ** 2 * (1 / 0.011 - 1 / 10.0)
    assert float(np.sum(road.amplitude ** 2) / 2) == pytest.approx(want, rel=0.01)


def test_on_grid_equals_the_direct_sum() -> None:
    road = harmonic_road(1024e-6, np.random.default_rng(5), n_harmonics=300)
    x = 12.5 + 0.05 * np.arange(5000)
    np.testing.assert_allclose(road.on_grid(12.5, 0.05, 5000), road(x), atol=1e-12)


def test_joint_route_is_continuous_and_each_part_keeps_its_class() -> None:
    from roadstream.analysis.iso8608 import fit_gd_n0

    parts = [Part(c, 500.0) for c in "ABDCE"]
    road = build_road(parts, np.random.default_rng(7), x0=-50.0)
    steps = np.abs(np.diff(road.z))
    x = road.x[:-1]
    near = ~road.clear_of_boundaries(x, 0.0)
    # no step at a class change: the steps there are no larger than inside the rougher neighbour
    for b in road.bounds[1:-1]:
        at = np.abs(x - b) < road.crossfade_m
        inside = (np.abs(x - b) > road.crossfade_m) & (np.abs(x - b) < 100)
        assert steps[at].max() <= 1.5 * steps[inside].max()
    assert near.any()
    for i, p in enumerate(parts):
        sel = (road.x > road.bounds[i] + 10) & (road.x < road.bounds[i + 1] - 10)
        assert fit_gd_n0(road.z[sel], road.dx).road_class == p.kind
    assert list(road.kind_at(np.array([0.0, 460.0, 1000.0, 1500.0, 2000.0]))) == list("ABDCE")


def test_measured_part_is_the_profile() -> None:
    d, z = measured_profile()
    assert d[-1] > 540 and abs(float(np.polyfit(d, z, 1)[0])) < 1e-4  # long-wave trend gone
    road = build_road([Part("B", 100.0), Part("M", 500.0), Part("C", 100.0)], np.random.default_rng(2), x0=0.0)
    x = np.arange(120.0, 580.0, 0.25)
    # the profile starts crossfade/2 before its part's start
    np.testing.assert_allclose(road.elevation(x), np.interp(x - 100.0 + 5.0, d, z), atol=2e-4)
