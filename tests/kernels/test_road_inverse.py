"""Eq. 5 inverted: the road from the accelerations and (ms/mu, kt/mu) alone, any car, chunked == one pass."""

from __future__ import annotations

import numpy as np
import pytest

from roadstream.analysis.metrics import m2_inband
from roadstream.kernels.road_inverse import RoadInverseParams, road_inverse_init, road_inverse_run
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate

P = RoadInverseParams()


def _r2(d, car: tuple[float, float]) -> float:
    _, y = road_inverse_run(P, road_inverse_init(P), d.suspension["acc_sprung"], d.suspension["acc_unsprung"], car)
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
