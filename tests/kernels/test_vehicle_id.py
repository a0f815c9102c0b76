"""Vehicle identification from the two accelerations: known scales recovered, the nominal car left alone."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest

from roadstream.kernels.vehicle_id import VehicleIdError, identify, identify_drive, suspension_fit, tyre_fit
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import Drive, custom_scenario, get_scenario, simulate


@cache
def p4(seconds: float = 30.0, seed: int = 7) -> Drive:
    return simulate(get_scenario("P4"), seed=seed, duration_s=seconds)


@cache
def c_road(seed: int, seconds: float, **truth_scale: float) -> Drive:
    sc = custom_scenario(f"C:{seconds * 10 + 20:.0f}", 36.0, 0.03)
    nominal = VehicleParams()
    return simulate(sc, seed=seed, duration_s=seconds, truth_vehicle=nominal.scaled(**truth_scale))


def theta_of(v: VehicleParams) -> np.ndarray:
    return np.array([v.ks_l, v.ks_n, v.cs_l, v.cs_a, v.cs_n]) / v.ms


def test_p4_scales_recovered_from_accelerations() -> None:
    res = identify_drive(p4(), hold="mu_ks")  # truth: ms x 1.2, kt x 0.9; the load model holds ks and mu
    assert res.ok and res.hold == "mu_ks"
    assert res.ratios["ks/ms"] == pytest.approx(1 / 1.2, rel=0.015)
    assert res.ratios["cs/ms"] == pytest.approx(1 / 1.2, rel=0.015)
    assert res.scales["ms"] == pytest.approx(1.2, rel=0.02)
    assert res.scales["cs"] == pytest.approx(1.0, abs=0.02)
    assert res.scales["ks"] == pytest.approx(1.0, rel=1e-12) and res.scales["mu"] == 1.0
    assert res.ratios["kt/mu"] == pytest.approx(0.9, rel=0.08)
    assert res.vehicle.ms == pytest.approx(480.0, rel=0.02)
    assert res.suspension_r2 > 0.99
    assert res.stderr["ks/ms"] < 0.01 and res.stderr["cs/ms"] < 0.01


def test_nominal_car_gives_its_own_force_law() -> None:
    d = c_road(3, 30.0)
    res = identify_drive(d)
    for k in ("ks/ms", "cs/ms"):
        assert res.ratios[k] == pytest.approx(1.0, abs=0.01)
    th = theta_of(d.truth_vehicle)
    assert res.coefficients["cs_a/ms"] == pytest.approx(th[3], rel=0.05)
    assert res.coefficients["cs_n/ms"] == pytest.approx(th[4], rel=0.10)
    assert res.ratios["kt/mu"] == pytest.approx(1.0, abs=0.08)
    assert res.ratios["ms/mu"] == pytest.approx(1.0, abs=max(0.1, 3 * res.stderr["ms/mu"]))


@pytest.mark.parametrize("scale", [dict(ks_l=0.9, ks_n=0.9, cs_l=1.15, cs_n=1.15, cs_a=1.15),
                                   dict(ms=0.7, cs_l=1.3, cs_a=-0.6, cs_n=3.0),
                                   dict(ms=1.4, mu=0.6, ks_l=1.3, cs_a=0.3)])
def test_the_whole_force_law_follows_spring_and_damper_changes(scale: dict[str, float]) -> None:
    d = c_road(4, 30.0, **scale)
    fit = suspension_fit(d.suspension["acc_sprung"], d.suspension["acc_unsprung"], 100.0, d.vehicle)
    th = theta_of(d.truth_vehicle)
    assert fit.r2 > 0.99
    assert fit.theta[0] == pytest.approx(th[0], rel=0.015) and fit.theta[2] == pytest.approx(th[2], rel=0.015)
    assert fit.theta[3] == pytest.approx(th[3], rel=0.05, abs=0.05 * th[2])  # the asymmetry, sign included
    assert np.sign(fit.theta[3]) == np.sign(th[3])
    assert fit.theta[4] == pytest.approx(th[4], rel=0.15)
    assert fit.stderr[0] < 0.01 * th[0] and fit.stderr[2] < 0.01 * th[2]
    res = identify_drive(d, hold="mu_ks")  # hold mu_ks blames a spring change on the mass: ms = ks0 / (ks/ms)
    assert res.scales["ms"] == pytest.approx(VehicleParams().ks_l / th[0] / VehicleParams().ms, rel=0.02)


def test_a_measured_damper_curve_is_fitted_by_the_parametric_law() -> None:
    # a dyno sheet with a digressive valve: steep to 0.1 m/s, then flatter; rebound 3x compression
    curve = {"rebound": [[0.05, 220], [0.1, 420], [0.3, 700], [0.6, 1000], [1.2, 1500]],
             "compression": [[0.05, 80], [0.1, 150], [0.3, 250], [0.6, 350], [1.2, 520]]}
    truth = VehicleParams.from_mapping({**VehicleParams().to_dict(), "damper_curve": curve})
    sc = custom_scenario("C:320", 36.0, 0.03)
    d = simulate(sc, seed=6, duration_s=30.0, truth_vehicle=truth)
    res = identify_drive(d)
    assert res.ok and res.suspension_r2 > 0.98
    v = np.linspace(-0.3, 0.3, 61)  # where this road drives the damper (|v| < ~0.3 m/s)
    err = res.vehicle.damper(v) / res.vehicle.ms - truth.damper(v) / truth.ms
    assert np.sqrt(np.mean(err**2)) < 0.08 * np.sqrt(np.mean((truth.damper(v) / truth.ms) ** 2))
    assert res.coefficients["cs_a/ms"] > 0  # rebound stiffer


def test_sensor_noise_and_bias_are_estimated() -> None:
    sc = custom_scenario("B:320", 36.0, 0.03)
    d = simulate(sc, seed=8, duration_s=30.0)
    a = d.suspension["acc_sprung"] + 0.04
    u = d.suspension["acc_unsprung"] - 0.03
    res = identify(a, u, 100.0, d.vehicle, antialias_hz=40.0)
    assert res.sensors["sigma_sprung"] == pytest.approx(0.03, rel=0.25)
    assert res.sensors["bias_sprung"] == pytest.approx(0.04, abs=0.01)
    assert res.sensors["bias_unsprung"] == pytest.approx(-0.03, abs=0.02)
    msg = res.to_message()
    assert msg["coefficients"]["ks_l/ms"] > 0 and "sigma_sprung" in msg["sensors"]


def test_tyre_stiffness_from_the_wheel_hop() -> None:
    d = c_road(5, 60.0, kt=0.8)
    sus = d.suspension
    _, kt_mu, misfit = tyre_fit(sus["acc_sprung"], sus["acc_unsprung"], 100.0, d.vehicle, ms_mu=1.0, noise_sigma=0.03)
    assert kt_mu == pytest.approx(0.8, rel=0.06)
    assert misfit < 0.5
    # a wrong ms/mu hypothesis fits the road spectrum worse than the right one
    _, _, misfit_wrong = tyre_fit(sus["acc_sprung"], sus["acc_unsprung"], 100.0, d.vehicle, ms_mu=1.6,
                                  noise_sigma=0.03)
    assert misfit_wrong > misfit


def test_only_ratios_matter() -> None:
    d = p4(20.0)
    a = identify_drive(d)
    big = d.vehicle.scaled(ms=2.0, mu=2.0, ks_l=2.0, ks_n=2.0, cs_l=2.0, cs_n=2.0, cs_a=2.0, kt=2.0)
    b = identify_drive(dataclasses.replace(d, vehicle=big))
    for k in ("ks/ms", "cs/ms", "kt/mu", "ms/mu"):
        assert b.ratios[k] == pytest.approx(a.ratios[k], rel=1e-6)
    assert b.vehicle.ms == pytest.approx(2 * a.vehicle.ms, rel=1e-6)


def test_hold_mu_mode_gives_the_same_suspension_ratios() -> None:
    d = p4()
    a, b = identify_drive(d, hold="mu_ks"), identify_drive(d, hold="mu")
    assert b.hold == "mu" and b.scales["mu"] == 1.0

    def ratio(v: VehicleParams) -> tuple[float, float]:
        return v.ks_l / v.ms, v.cs_l / v.ms
    assert ratio(a.vehicle) == pytest.approx(ratio(b.vehicle), rel=1e-9) or "ms/mu" in b.gated


def test_bad_inputs_are_refused() -> None:
    v = VehicleParams()
    z = np.zeros(2000)
    with pytest.raises(VehicleIdError, match="must match"):
        identify(z, z[:-1], 100.0, v)
    with pytest.raises(VehicleIdError, match="at least"):
        identify(z[:500], z[:500], 100.0, v)
    bad = z.copy()
    bad[10] = np.nan
    with pytest.raises(VehicleIdError, match="NaN"):
        identify(bad, z, 100.0, v)
    with pytest.raises(VehicleIdError, match="hold"):
        identify(z, z, 100.0, v, hold="ks")  # type: ignore[arg-type]
