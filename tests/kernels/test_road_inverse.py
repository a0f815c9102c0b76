"""Eq. 5 inverted: the road from the accelerations and (ms/mu, kt/mu) alone, any car, chunked == one pass."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roadstream.analysis.metrics import m2_inband
from roadstream.kernels.road_inverse import (
    RoadInverseParams,
    road_inverse_init,
    road_inverse_run,
    suspension_law,
)
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate

P = RoadInverseParams()


def _r2(d, car: tuple[float, float]) -> float:
    s = d.suspension
    _, y = road_inverse_run(P, road_inverse_init(P), s["acc_sprung"], s["acc_unsprung"], car)
    return m2_inband(d.truth["distance"], d.truth["elevation"], np.concatenate([y[1:], y[-1:]])).r2


@pytest.mark.parametrize("car", [VehicleParams(), VehicleParams(ms=280.0, mu=40.0, cs_a=-900.0, kt=290000.0),
                                 VehicleParams(ms=590.0, mu=88.0, ks_l=21000.0, cs_n=300.0, kt=160000.0)])
def test_any_car_from_its_two_ratios(car: VehicleParams) -> None:
    # the truth simulation (1 kHz RK4, 40 Hz anti-alias, paper noise), a joint A-B-D-C-E road at 36 km/h:
    # no training, only (ms/mu, kt/mu); the output is one sample late (the anti-alias delay)
    d = simulate(custom_scenario("A:100,B:100,D:100,C:100,E:100", 36.0, 0.001), seed=4, truth_vehicle=car)
    assert _r2(d, (car.ms / car.mu, car.kt / car.mu)) > 0.97


def test_wrong_car_ratios_cost_accuracy() -> None:
    car = VehicleParams(ms=300.0, mu=45.0, kt=280000.0)
    d = simulate(custom_scenario("C:400", 36.0, 0.001), seed=5, truth_vehicle=car)
    right, wrong = _r2(d, (car.ms / car.mu, car.kt / car.mu)), _r2(d, (400 / 70, 200000 / 70))
    assert right > 0.97 and right - wrong > 0.01, (right, wrong)


def test_chunked_equals_one_pass_and_bad_samples_are_zero() -> None:
    d = simulate(custom_scenario("D:300", 36.0, 0.03), seed=2, duration_s=20.0)
    a, u = d.suspension["acc_sprung"].copy(), d.suspension["acc_unsprung"].copy()
    a[100] = np.nan
    u[200] = np.inf
    car = (400 / 70, 200000 / 70)
    _, one = road_inverse_run(P, road_inverse_init(P), a, u, car)
    st, parts = road_inverse_init(P), []
    for lo, hi in ((0, 1), (1, 777), (777, 778), (778, 2001)):
        st, y = road_inverse_run(P, st, a[lo:hi], u[lo:hi], car)
        parts.append(y)
    np.testing.assert_array_equal(np.concatenate(parts), one)
    assert np.all(np.isfinite(one))
    with pytest.raises(ValueError, match="car"):
        road_inverse_run(P, road_inverse_init(P), a, u, (float("nan"), 1.0))


# ---- the gap-aware mode (issue 13, item 4): the resampler's ``filled`` mask ------------------------
def _filled_drive(seed: int = 2, every: int = 53):
    """A D road at 36 km/h; every ``every``-th a_u sample (runs of 1-3) replaced by the mean of its
    neighbours and flagged as the resampler would, an a_s fill inside a run, a run across a batch cut."""
    car = VehicleParams()
    d = simulate(custom_scenario("D:300", 36.0, 0.03), seed=seed, duration_s=20.0, truth_vehicle=car)
    a, u = d.suspension["acc_sprung"].copy(), d.suspension["acc_unsprung"].copy()
    bits = np.zeros(a.size)
    rng = np.random.default_rng(seed)
    for j in range(60, a.size - 10, every):
        run = int(rng.integers(1, 4))
        u[j:j + run] = 0.5 * (u[j - 1] + u[j + run])
        bits[j:j + run] = 2.0
    bits[matching := 60 + 5 * every] += 1.0  # an a_s fill inside a run: the anchor waits
    u[999:1001] = 0.5 * (u[998] + u[1001])
    bits[999:1001] = 2.0  # a run across the batch cut at 1000
    assert bits[matching] == 3.0
    return d, car, a, u, bits


def test_no_filled_a_u_is_bit_identical_to_the_plain_kernel() -> None:
    d, car, a, u, bits = _filled_drive()
    ratios = (car.ms / car.mu, car.kt / car.mu)
    _, plain = road_inverse_run(P, road_inverse_init(P), a, u, ratios)
    only_s = np.where(bits == 3.0, 1.0, 0.0)  # sprung fills alone never correct a_u
    law = suspension_law(car)
    _, masked = road_inverse_run(P, road_inverse_init(P), a, u, ratios, filled=only_s, law=law)
    np.testing.assert_array_equal(masked, plain)


def test_gap_aware_chunked_equals_one_pass() -> None:
    d, car, a, u, bits = _filled_drive()
    ratios, law = (car.ms / car.mu, car.kt / car.mu), suspension_law(car)
    _, one = road_inverse_run(P, road_inverse_init(P), a, u, ratios, filled=bits, law=law)
    rng = np.random.default_rng(3)
    random_cuts = sorted(rng.choice(np.arange(1, a.size), 150, replace=False).tolist())
    for cuts in ([1, 2, 3, 1000, 1001], random_cuts):
        st, parts = road_inverse_init(P), []
        edges = [0, *cuts, a.size]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            st, y = road_inverse_run(P, st, a[lo:hi], u[lo:hi], ratios, filled=bits[lo:hi], law=law)
            parts.append(y)
        np.testing.assert_array_equal(np.concatenate(parts), one)
    assert np.all(np.isfinite(one))


def test_gap_aware_undoes_most_of_the_fill_error() -> None:
    """With the car's own force law the fills' wheel-velocity steps are re-anchored: the estimate stays
    much closer to the one from the true samples than the plain kernel's on the same filled input."""
    d, car, a, u, bits = _filled_drive()
    ratios = (car.ms / car.mu, car.kt / car.mu)
    _, truth_in = road_inverse_run(P, road_inverse_init(P), a, d.suspension["acc_unsprung"], ratios)
    _, plain = road_inverse_run(P, road_inverse_init(P), a, u, ratios)
    _, aware = road_inverse_run(P, road_inverse_init(P), a, u, ratios, filled=bits, law=suspension_law(car))
    e_plain, e_aware = np.std(plain - truth_in), np.std(aware - truth_in)
    assert e_aware < 0.3 * e_plain, (e_aware, e_plain)


def test_gap_aware_bad_inputs() -> None:
    d, car, a, u, bits = _filled_drive()
    ratios = (car.ms / car.mu, car.kt / car.mu)
    with pytest.raises(ValueError, match="filled"):
        road_inverse_run(P, road_inverse_init(P), a, u, ratios, filled=bits[:-1])
    with pytest.raises(ValueError, match="suspension law"):
        suspension_law({"ks_l/ms": 1.0, "ks_n/ms": 0.0, "cs_l/ms": math.nan, "cs_a/ms": 0.0, "cs_n/ms": 0.0})
    junk = bits.copy()
    junk[::7] = np.nan  # a hostile mask: NaN reads as not filled, never an error
    a2 = a.copy()
    a2[500] = np.inf
    _, y = road_inverse_run(P, road_inverse_init(P), a2, u, ratios, filled=junk)
    assert np.all(np.isfinite(y))


# ---- the complementary mode (issue 13, item 4): below blend_hz, zu = zs - d(a_s, law) ------------------
B = RoadInverseParams(blend_hz=5.0)


def _wild_fills(seed: int = 2, frac: float = 0.02):
    """The D road of _filled_drive with ``frac`` of the a_u samples replaced by their neighbours' mean (the
    fill error of white-ish a_u) and flagged, the first one at sample 300."""
    car = VehicleParams()
    d = simulate(custom_scenario("D:300", 36.0, 0.03), seed=seed, duration_s=20.0, truth_vehicle=car)
    a, u = d.suspension["acc_sprung"].copy(), d.suspension["acc_unsprung"].copy()
    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(rng.random(a.size) < frac)
    idx = idx[(idx > 300) & (idx < a.size - 1)]
    idx = np.concatenate([[300], idx])
    u[idx] = 0.5 * (u[idx - 1] + u[idx + 1])
    bits = np.zeros(a.size)
    bits[idx] = 2.0
    return d, car, a, u, bits


def test_blend_off_is_bit_identical_to_today() -> None:
    d, car, a, u, bits = _wild_fills()
    ratios, law = (car.ms / car.mu, car.kt / car.mu), suspension_law(car)
    _, plain = road_inverse_run(P, road_inverse_init(P), a, u, ratios)
    _, no_law = road_inverse_run(B, road_inverse_init(B), a, u, ratios)  # no law: the plain kernel
    np.testing.assert_array_equal(no_law, plain)
    _, gated = road_inverse_run(B, road_inverse_init(B), a, u, ratios, filled=np.zeros(a.size), law=law)
    np.testing.assert_array_equal(gated, plain)  # nothing filled: off
    _, on = road_inverse_run(B, road_inverse_init(B), a, u, ratios, filled=bits, law=law)
    np.testing.assert_array_equal(on[:300], plain[:300])  # off until the first filled a_u
    assert np.max(np.abs(on[300:] - plain[300:])) > 1e-4


@pytest.mark.parametrize("always", [False, True])
def test_blend_chunked_equals_one_pass(always: bool) -> None:
    d, car, a, u, bits = _wild_fills()
    ratios, law = (car.ms / car.mu, car.kt / car.mu), suspension_law(car)
    p = RoadInverseParams(blend_hz=5.0, blend_always=always)
    _, one = road_inverse_run(p, road_inverse_init(p), a, u, ratios, filled=bits, law=law)
    rng = np.random.default_rng(3)
    for cuts in ([1, 2, 3, 300, 301, 1000], sorted(rng.choice(np.arange(1, a.size), 150, replace=False).tolist())):
        st, parts = road_inverse_init(p), []
        edges = [0, *cuts, a.size]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            st, y = road_inverse_run(p, st, a[lo:hi], u[lo:hi], ratios, filled=bits[lo:hi], law=law)
            parts.append(y)
        np.testing.assert_array_equal(np.concatenate(parts), one)
    st, empty = road_inverse_run(p, road_inverse_init(p), a[:0], u[:0], ratios, filled=bits[:0], law=law)
    assert empty.size == 0 and st.blend is not None


def test_blend_takes_the_fills_random_walk_out() -> None:
    """2 % of a_u filled: the plain kernel's wheel position random-walks; the complementary mode with the car's
    law stays close to the estimate from the true samples, in band, and costs the clean input little."""
    d, car, a, u, bits = _wild_fills()
    ratios, law = (car.ms / car.mu, car.kt / car.mu), suspension_law(car)
    dist, elev = d.truth["distance"], d.truth["elevation"]

    def r2(y: np.ndarray) -> float:
        return m2_inband(dist, elev, np.concatenate([y[1:], y[-1:]])).r2

    a_true = d.suspension["acc_unsprung"]
    _, clean = road_inverse_run(P, road_inverse_init(P), a, a_true, ratios)
    _, plain = road_inverse_run(P, road_inverse_init(P), a, u, ratios)
    _, blend = road_inverse_run(B, road_inverse_init(B), a, u, ratios, filled=bits, law=law)
    always = RoadInverseParams(blend_hz=5.0, blend_always=True)
    _, blend_clean = road_inverse_run(always, road_inverse_init(always), a, a_true, ratios, law=law)
    loss_plain, loss_blend = r2(clean) - r2(plain), r2(clean) - r2(blend)
    assert loss_plain > 0.2, (r2(clean), r2(plain))  # the loss to be taken out is real (0.42)
    assert loss_blend < 0.1 * loss_plain, (loss_blend, loss_plain)  # 0.018: a 20 s drive, on from 3 s
    assert abs(r2(clean) - r2(blend_clean)) < 0.005, (r2(clean), r2(blend_clean))


def test_blend_hostile_input_and_laws_stay_finite() -> None:
    d, car, a, u, bits = _wild_fills()
    ratios = (car.ms / car.mu, car.kt / car.mu)
    a2, u2 = a.copy(), u.copy()
    a2[500], a2[501], u2[700], a2[900] = 1e301, np.nan, -np.inf, -1e300
    for law in (suspension_law(car), (30.0, -50.0, 4.0, 6.0, -1.0), (5000.0, 0.0, 0.5, 0.0, 0.0)):
        # a non-monotone damper (|cs_a| > cs_l, cs_n < 0) uses its linear part; a stiff one substeps
        _, y = road_inverse_run(B, road_inverse_init(B), a2, u2, ratios, filled=bits, law=law)
        assert np.all(np.isfinite(y))
    with pytest.raises(ValueError, match="blend_hz"):
        RoadInverseParams(blend_hz=0.01)
    with pytest.raises(ValueError, match="blend_hz"):
        RoadInverseParams(blend_hz=math.nan)
