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


def test_p4_scales_recovered_from_accelerations() -> None:
    res = identify_drive(p4())  # truth: ms x 1.2, kt x 0.9
    assert res.ok and res.hold == "mu_ks"
    assert res.ratios["ks/ms"] == pytest.approx(1 / 1.2, rel=0.015)
    assert res.ratios["cs/ms"] == pytest.approx(1 / 1.2, rel=0.015)
    assert res.scales["ms"] == pytest.approx(1.2, rel=0.02)
    assert res.scales["cs"] == pytest.approx(1.0, abs=0.02)
    assert res.scales["ks"] == 1.0 and res.scales["mu"] == 1.0
    assert res.ratios["kt/mu"] == pytest.approx(0.9, rel=0.08)
    assert res.vehicle.ms == pytest.approx(480.0, rel=0.02)
    assert res.vehicle.kt == pytest.approx(200000.0 * res.scales["kt"])
    assert res.suspension_r2 > 0.99
    assert res.stderr["ks/ms"] < 0.01 and res.stderr["cs/ms"] < 0.01


def test_nominal_car_gives_unit_scales() -> None:
    d = c_road(3, 30.0)
    res = identify_drive(d)
    for k in ("ks/ms", "cs/ms"):
        assert res.ratios[k] == pytest.approx(1.0, abs=0.01)
    assert res.ratios["kt/mu"] == pytest.approx(1.0, abs=0.08)
    for k in ("ms", "ks", "cs"):
        assert res.scales[k] == pytest.approx(1.0, abs=0.01)
    # a ratio within its noise keeps the vehicle file's value
    for k in res.gated:
        key = {"ks/ms": "ms", "kt/mu": "kt"}.get(k)
        if key:
            assert res.scales[key] == 1.0


def test_suspension_ratios_follow_spring_and_damper_changes() -> None:
    d = c_road(4, 30.0, ks_l=0.9, ks_n=0.9, cs_l=1.15, cs_n=1.15, cs_a=1.15)
    (alpha, beta), r2, se = suspension_fit(d.suspension["acc_sprung"], d.suspension["acc_unsprung"], 100.0,
                                           d.vehicle)
    assert alpha == pytest.approx(0.9, rel=0.015) and beta == pytest.approx(1.15, rel=0.015)
    assert r2 > 0.99 and np.all(se < 0.01)
    res = identify_drive(d)  # hold mu_ks blames the spring change on the mass: ms = ms0 / 0.9
    assert res.scales["ms"] == pytest.approx(1 / 0.9, rel=0.02)
    assert res.scales["cs"] == pytest.approx(1.15 / 0.9, rel=0.03)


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
    a, b = identify_drive(d), identify_drive(d, hold="mu")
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
