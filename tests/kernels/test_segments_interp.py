"""The segment kernel's profile resampling (roadstream.kernels.segments.profile_on_grid): a cubic spline through
the estimate's samples (V / 100 Hz apart), linear where the spacing is irregular (issue 12: linear interpolation
took 3 % of the IRI at 80 km/h)."""

from __future__ import annotations

import numpy as np

from roadstream.kernels.segments import SegmentSpec, _iri_between, analyse_segment, profile_on_grid


def _road(x: np.ndarray, seed: int = 3) -> np.ndarray:
    """A smooth random road with content at 0.7-30 m (the band an estimate low-passed at 40 Hz carries at 80 km/h)."""
    rng = np.random.default_rng(seed)
    n = np.exp(rng.uniform(np.log(1 / 30), np.log(1 / 0.7), 300))
    amp = 2e-3 * (n / 0.1) ** -1.0 / np.sqrt(300)
    ph = rng.uniform(0, 2 * np.pi, 300)
    return np.sum(amp[:, None] * np.cos(2 * np.pi * n[:, None] * x[None, :] + ph[:, None]), axis=0)


def test_spline_matches_the_profile_between_samples_where_linear_does_not() -> None:
    d = np.arange(0.0, 60.0, 0.22)  # 80 km/h at 100 Hz
    x = np.arange(1.0, 58.0, 0.05)
    z, truth = _road(d), _road(x)
    err_spline = np.sqrt(np.mean((profile_on_grid(d, z, x) - truth) ** 2))
    err_linear = np.sqrt(np.mean((np.interp(x, d, z) - truth) ** 2))
    assert err_spline < 0.2 * err_linear
    assert np.allclose(profile_on_grid(d, z, d[5:-5]), z[5:-5], rtol=0, atol=1e-12)  # through the samples


def test_segment_iri_at_80_kmh_follows_the_profile() -> None:
    """analyse_segment's IRI from 100 Hz samples at 80 km/h against the golden car on the profile itself."""
    d = np.arange(0.0, 130.0, 0.22)
    z = _road(d, seed=7)
    fine = np.arange(0.0, d[-1], 0.05)
    i0, i1 = int(np.searchsorted(fine, 20.0)), int(np.searchsorted(fine, 120.0))
    ref = _iri_between(_road(fine, seed=7), 0.05, i0, i1)  # the golden car from 0 on the profile itself
    nan = np.full(d.size, np.nan)
    sel = d < 120.0
    n_in = int(np.count_nonzero((d >= 20.0) & (d < 120.0)))
    row = analyse_segment(SegmentSpec(n_draws=0), 20.0, 120.0, d[sel], z[sel], nan[sel], np.full(sel.sum(), 22.2),
                          nan[sel], nan[sel], nan[sel], np.zeros(sel.sum()), n_in, 0.01)
    lin = _iri_between(np.interp(fine, d, z), 0.05, i0, i1)
    assert abs(row["iri"] / ref - 1) < 0.01
    assert abs(lin / ref - 1) > 2 * abs(row["iri"] / ref - 1)  # what the kernel did before (linear) is worse


def test_irregular_spacing_falls_back_to_linear() -> None:
    """A car stopping: samples 1 mm apart next to 0.2 m apart, noisy; no spline overshoot there."""
    d = np.concatenate([np.arange(0.0, 5.0, 0.2), 5.0 + np.cumsum(np.full(20, 1e-3)), 5.1 + np.arange(0.0, 5.0, 0.2)])
    z = np.random.default_rng(1).normal(0.0, 1e-3, d.size)
    x = np.arange(0.0, d[-1], 0.0005)
    y = profile_on_grid(d, z, x)
    k = np.clip(np.searchsorted(d, x, side="right") - 1, 0, d.size - 2)
    lo, hi = np.minimum(z[k], z[k + 1]), np.maximum(z[k], z[k + 1])
    dense = (x > 5.001) & (x < 5.1)  # the 1 mm samples and the step out of them: linear
    assert np.all((y[dense] >= lo[dense] - 1e-15) & (y[dense] <= hi[dense] + 1e-15))
    assert np.all(np.isfinite(y)) and np.max(np.abs(y)) < 2.0 * np.max(np.abs(z))  # no ringing from the stop


def test_few_samples_are_linear() -> None:
    d, z = np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 0.0])
    x = np.array([0.5, 1.5])
    assert profile_on_grid(d, z, x).tolist() == [0.5, 0.5]
