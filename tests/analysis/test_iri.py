"""Standard IRI (golden car) against TP-46 and a real profile's reference, and Eq. 2 IRI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from roadstream.analysis.iri import (
    GOLDEN_CAR,
    golden_car_matrices,
    iri_continuous,
    iri_cumulative,
    iri_segments,
    iri_stroke,
)
from roadstream.io.profile import read_profile

DATA = Path(__file__).resolve().parents[1] / "data"


def _tp46_bump() -> tuple[np.ndarray, np.ndarray]:
    # Header of iri_tp46_triangle_bump.csv: y in mm, 0 for x < 1, 10 (x - 1) up to x = 3,
    # 10 (5 - x) down to x = 5, 0 after; sampled every 0.25 m from x = 0 (to 30 m).
    x = np.arange(0, 121) * 0.25
    y_mm = np.where(x < 1, 0.0, np.where(x <= 3, 10 * (x - 1), np.where(x <= 5, 10 * (5 - x), 0.0)))
    return x, y_mm / 1000.0


def test_tp46_triangle_bump_every_value_within_1e_3() -> None:
    table = np.loadtxt(DATA / "iri_tp46_triangle_bump.csv", delimiter=",", comments="#", skiprows=5)
    x, y = _tp46_bump()
    cum = iri_cumulative(y, 0.25)
    idx = np.round(table[:, 0] / 0.25).astype(int)
    assert np.allclose(x[idx], table[:, 0])
    err = np.abs(cum[idx] - table[:, 1])
    assert table.shape[0] == 120
    assert err.max() < 1e-3, f"worst {err.max():.2e} m/km at {table[err.argmax(), 0]} m"


def _reference() -> np.ndarray:
    return np.genfromtxt(
        DATA / "real_profile_1_iri_reference.csv", delimiter=",", comments="#", skip_header=3
    )


@pytest.mark.parametrize("segment_length", [20.0, 100.0])
def test_real_profile_reference_segments_within_1_percent(segment_length: float) -> None:
    distance, elevation = read_profile(DATA.parents[1] / "roadstream" / "data" / "real_profile_1.txt")
    # The file is in metres (elevations ~583 m, 0.25 m spacing), so no unit conversion.
    assert 500 < np.median(elevation) < 700
    ref = _reference()
    ref = ref[ref[:, 0] == segment_length]
    got = iri_segments(distance, elevation, segment_length, start_m=478.5)
    assert len(got) == len(ref)
    starts = np.array([s.start_m for s in got])
    ends = np.array([s.end_m for s in got])
    values = np.array([s.iri_m_per_km for s in got])
    assert np.allclose(starts, ref[:, 1]) and np.allclose(ends, ref[:, 2])
    rel = np.abs(values / ref[:, 3] - 1)
    assert rel.max() < 0.01, f"worst {rel.max():.4f} in segment starting {starts[rel.argmax()]} m"


def test_continuous_report_with_step_equal_window_equals_segments() -> None:
    distance, elevation = read_profile(DATA.parents[1] / "roadstream" / "data" / "real_profile_1.txt")
    seg = iri_segments(distance, elevation, 20.0)
    cont = iri_continuous(elevation, 0.25, window=20.0, step=20.0, start_m=float(distance[0]))
    assert len(seg) == len(cont) > 20
    np.testing.assert_allclose(np.array(cont), np.array(seg), rtol=0, atol=1e-12)
    fine = iri_continuous(elevation, 0.25, window=20.0, step=0.25, start_m=float(distance[0]))
    assert fine[80].start_m == pytest.approx(distance[0] + 20.0)
    assert fine[80].iri_m_per_km == pytest.approx(seg[1].iri_m_per_km, abs=1e-12)
    assert len(fine) == (distance.size - 1) - 80 + 1


def test_exact_discretisation_matches_a_fine_ode_solution() -> None:
    rng = np.random.default_rng(3)
    dx = 0.25
    y = np.cumsum(rng.normal(0, 2e-3, 200))  # 50 m
    a, b = GOLDEN_CAR.state_space()
    v = GOLDEN_CAR.speed_m_s
    x = np.arange(y.size) * dx
    s0 = (y[44] - y[0]) / 11.0
    h = dx / v

    # Displacement form, profile linear between samples, started in steady state on slope s0.
    # The input has a kink at every sample, so the solver is restarted there: on each interval
    # the right-hand side is smooth and DOP853 converges at its nominal order. (Integrating
    # across the kinks in one call made the error at one sample depend on the platform's step
    # choice: 1.4e-7 m/s against a 1e-8 tolerance on one machine, in tolerance on another.)
    state = np.array([y[0], s0 * v, y[0], s0 * v])
    stroke_rate = []
    iri_ode = 0.0
    for k in range(y.size - 1):
        slope = (y[k + 1] - y[k]) / h

        def rhs(t: float, s: np.ndarray, k: int = k, slope: float = slope) -> np.ndarray:
            return a @ s + b * (y[k] + slope * t)

        sol = solve_ivp(rhs, (0.0, h), state, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True)
        tt = np.linspace(0.0, h, 201)
        st = sol.sol(tt)
        iri_ode += float(np.trapezoid(np.abs(st[1] - st[3]), tt))
        state = sol.y[:, -1]
        stroke_rate.append(state[1] - state[3])
    iri_ode *= 1000 / x[-1]
    # The discrete algorithm samples |z1 - z3| at the sample points: compare the stroke rate there.
    st_m, pr_m = golden_car_matrices(dx)
    z = np.array([s0, 0.0, s0, 0.0])
    samples = []
    for k in range(y.size - 1):
        z = st_m @ z + pr_m * (y[k + 1] - y[k]) / dx
        samples.append(z[0] - z[2])
    rate = np.array(stroke_rate)
    # Relative to the signal's scale (0.1-0.3 m/s): 1e-9 of it holds with any IEEE-754 platform's
    # solver steps (the two sides agree to ~1e-12 here); a wrong discretisation misses by > 1e-3.
    np.testing.assert_allclose(np.array(samples) * v, rate, rtol=0, atol=1e-9 * np.abs(rate).max())
    assert iri_cumulative(y, dx)[-1] == pytest.approx(iri_ode, rel=0.05)


def test_steady_slope_is_a_fixed_point_and_a_graded_road_has_zero_iri() -> None:
    st, pr = golden_car_matrices(0.1)
    z = np.array([0.05, 0.0, 0.05, 0.0])
    np.testing.assert_allclose(st @ z + pr * 0.05, z, atol=1e-14)
    x = np.arange(0, 120, 0.1)
    assert np.nanmax(np.abs(iri_cumulative(0.05 * x + 3.0, 0.1))) < 1e-10


def test_iri_is_linear_in_the_profile() -> None:
    _, y = _tp46_bump()
    np.testing.assert_allclose(iri_cumulative(3 * y, 0.25), 3 * iri_cumulative(y, 0.25), rtol=1e-12)


def test_250mm_moving_average_applies_below_0_25m_spacing() -> None:
    dx = 0.05
    x = np.arange(0, 60, dx)
    # A 0.25 m wavelength averages out exactly over the 250 mm box (5 samples).
    short = 0.005 * np.sin(2 * np.pi * x / 0.25 + 0.3)
    cum = iri_cumulative(short, dx)
    assert np.isnan(cum[-4:]).all() and not np.isnan(cum[:-4]).any()
    assert np.nanmax(cum) < 1e-9
    # Without the box the same profile would be very rough: the box is what removes it.
    raw_slope_iri = 1000 * np.mean(np.abs(np.diff(short))) / dx
    assert raw_slope_iri > 50
    # A long wavelength passes: fine and coarse sampling agree.
    road = 0.01 * np.sin(2 * np.pi * x / 7.0) + 0.004 * np.sin(2 * np.pi * x / 2.3)
    fine = iri_cumulative(road, dx)[1000]
    coarse = iri_cumulative(road[::5], 0.25)[200]
    assert fine == pytest.approx(coarse, rel=0.03)


def test_segments_reject_non_uniform_distance() -> None:
    x = np.array([0.0, 0.25, 0.5, 0.8, 1.0])
    with pytest.raises(ValueError, match="uniformly"):
        iri_segments(x, np.zeros(5), 0.5)


def test_iri_rejects_nan_naming_the_index() -> None:
    y = np.zeros(100)
    y[17] = np.nan
    with pytest.raises(ValueError, match="index 17"):
        iri_cumulative(y, 0.25)


def test_eq2_stroke_iri_units_and_value() -> None:
    dt = 0.01
    t = np.arange(0, 10, dt)
    rel_v = 0.05 * np.sin(2 * np.pi * 1.5 * t)  # mean |v| = 0.05 * 2 / pi
    iri = iri_stroke(rel_v, dt, distance_travelled=100.0)  # 10 m/s for 10 s
    assert iri == pytest.approx(1000 * 0.05 * 2 / np.pi * 10 / 100.0, rel=1e-3)
    with pytest.raises(ValueError, match="distance_travelled"):
        iri_stroke(rel_v, dt, 0.0)
    rel_v[3] = np.inf
    with pytest.raises(ValueError, match="index 3"):
        iri_stroke(rel_v, dt, 100.0)
