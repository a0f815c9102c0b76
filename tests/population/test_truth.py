"""The independent truth integrator (tools/population/truth.py) against checks that share nothing with it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from tools.population.roads import Part, Road
from tools.population.truth import SpeedProfile, _rhs, damper_force, simulate, spring_force

LINEAR = {"ms": 400.0, "mu": 70.0, "ks_l": 15680.0, "ks_n": 0.0, "cs_l": 1780.0, "cs_n": 0.0, "cs_a": 0.0,
          "kt": 200000.0}


def _road(z_of_x, x0: float = -200.0, length: float = 1200.0, dx: float = 0.025) -> Road:
    x = x0 + dx * np.arange(int(length / dx) + 1)
    z = z_of_x(x)
    return Road(x0=x0, dx=dx, z=z, parts=(Part("C", length),), bounds=(x0, x0 + length), crossfade_m=10.0,
                spline=CubicSpline(x, z))


def _linear_response(car: dict[str, float], w: float) -> tuple[complex, complex]:
    """Zs/Zr and Zu/Zr of the linear quarter car at angular frequency w (solved by hand, 2x2)."""
    s = 1j * w
    k, c, kt, ms, mu = car["ks_l"], car["cs_l"], car["kt"], car["ms"], car["mu"]
    a = np.array([[ms * s * s + c * s + k, -(c * s + k)], [-(c * s + k), mu * s * s + c * s + k + kt]])
    zs, zu = np.linalg.solve(a, np.array([0.0, kt]))
    return complex(zs), complex(zu)


@pytest.mark.parametrize("wavelength", [2.0, 7.0, 25.0])
def test_linear_car_matches_the_analytic_transfer_function(wavelength: float) -> None:
    v, amp = 15.0, 0.01
    road = _road(lambda x: amp * np.cos(2 * np.pi * x / wavelength))
    tr = simulate(LINEAR, road, SpeedProfile(v, v, 0.0, 1.0), duration_s=2.0, lead_s=10.0)  # transient < 1e-9
    w = 2 * np.pi * v / wavelength
    hs, hu = _linear_response(LINEAR, w)
    keep = tr.t >= 0.0
    t = tr.t[keep]
    zr_c = np.exp(1j * w * t)  # zr = amp Re(e^{i w t}), x(0) = 0
    for got, h in ((tr.zs[keep], hs), (tr.zu[keep], hu), (tr.acc_sprung[keep], -w * w * hs),
                   (tr.acc_unsprung[keep], -w * w * hu)):
        want = amp * np.real(h * zr_c)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * np.max(np.abs(want)))


def test_force_law_is_eq_3_to_5_as_printed_plus_cs_a() -> None:
    car = {"ms": 300.0, "mu": 50.0, "ks_l": 20000.0, "ks_n": 5000.0, "cs_l": 1500.0, "cs_n": 200.0, "cs_a": 600.0,
           "kt": 180000.0}
    p = np.array([car[k] for k in ("ms", "mu", "ks_l", "ks_n", "cs_l", "cs_a", "cs_n", "kt")])
    sp = SpeedProfile(10.0, 10.0, 0.0, 1.0).as_array()
    c = np.zeros((10, 4))
    c[:, 3] = 0.004  # a flat road at zr = 4 mm
    for vs, vu in ((0.3, -0.1), (-0.3, 0.1)):
        y = np.array([0.02, vs, 0.005, vu])
        d, v = y[0] - y[2], vs - vu
        fs = car["ks_l"] * d + car["ks_n"] * d ** 3
        fc = car["cs_l"] * v + car["cs_a"] * abs(v) + car["cs_n"] * np.sqrt(abs(v)) * np.sign(v)
        f = _rhs(0.0, y, p, sp, c, 0.0, 1.0)
        assert f[1] == pytest.approx((-fs - fc) / car["ms"], rel=1e-12)
        assert f[3] == pytest.approx((fs + fc - car["kt"] * (y[2] - 0.004)) / car["mu"], rel=1e-12)
        assert fc == pytest.approx(float(damper_force(v, car)), rel=1e-12)
        assert fs == pytest.approx(float(spring_force(d, car)), rel=1e-12)
    # +cs_a: the damper pushes harder in rebound (v > 0) than in compression
    assert damper_force(0.5, car) > -damper_force(-0.5, car)


def test_nonlinear_car_loses_exactly_the_damper_work_on_a_flat_road() -> None:
    """Energy balance E(0) - E(T) = integral of Fc v dt: an integrator check independent of any model twin."""
    car = {"ms": 350.0, "mu": 45.0, "ks_l": 18000.0, "ks_n": 4.0e6, "cs_l": 1200.0, "cs_n": 250.0, "cs_a": -500.0,
           "kt": 160000.0}
    from scipy.integrate import solve_ivp

    road = _road(lambda x: 0.0 * x)
    # from a displaced, moving state (simulate() starts at rest), through the same right-hand side

    p = np.array([car[k] for k in ("ms", "mu", "ks_l", "ks_n", "cs_l", "cs_a", "cs_n", "kt")])
    sp = SpeedProfile(10.0, 10.0, 0.0, 1.0).as_array()
    c = np.ascontiguousarray(road.spline.c.T)
    t = np.arange(0, 40001) / 20000.0
    sol = solve_ivp(_rhs, (0.0, 2.0), np.array([0.05, 0.0, -0.01, 0.3]), method="DOP853", t_eval=t, rtol=1e-10,
                    atol=1e-12, max_step=2e-3, args=(p, sp, c, road.x0, road.dx))
    zs, vs, zu, vu = sol.y
    d, v = zs - zu, vs - vu
    energy = (0.5 * car["ms"] * vs ** 2 + 0.5 * car["mu"] * vu ** 2 + 0.5 * car["ks_l"] * d ** 2
              + 0.25 * car["ks_n"] * d ** 4 + 0.5 * car["kt"] * zu ** 2)
    power = damper_force(v, car) * v
    work = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * np.diff(t))])
    assert energy[0] - energy[-1] > 0.5 * energy[0]  # it does decay
    np.testing.assert_allclose(energy[0] - energy, work, rtol=0, atol=2e-5 * energy[0])


def test_speed_profile_distance_is_the_integral_of_speed() -> None:
    sp = SpeedProfile(8.0, 22.0, 30.0, 4.0, wobble=0.2, period=11.0, phase=0.7)
    t = np.linspace(-5, 90, 95001)
    v = sp.speed(t)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    x -= np.interp(0.0, t, x)
    np.testing.assert_allclose(sp.distance(t), x, atol=1e-5)
    assert float(sp.distance(0.0)) == 0.0
