import numpy as np
import pytest

from roadstream.physics.road import RoadProfile
from roadstream.physics.simulate import integrate
from roadstream.physics.vehicle import VehicleParams, VehicleParamsError, accelerations, derivatives


def analytic_frequencies(p: VehicleParams) -> tuple[float, float]:
    # ms mu w^4 - (ms (ks + kt) + mu ks) w^2 + ks kt = 0
    a, b, c = p.ms * p.mu, -(p.ms * (p.ks_l + p.kt) + p.mu * p.ks_l), p.ks_l * p.kt
    disc = np.sqrt(b * b - 4 * a * c)
    w2 = sorted(((-b - disc) / (2 * a), (-b + disc) / (2 * a)))
    return tuple(float(np.sqrt(w) / (2 * np.pi)) for w in w2)  # type: ignore[return-value]


def test_linearised_car_natural_frequencies_match_analytic() -> None:
    p = VehicleParams(cs_l=1e-9, cs_n=0.0, cs_a=0.0, ks_n=0.0)
    # numerical Jacobian of the nonlinear derivatives at rest, undamped
    x0 = np.zeros(4)
    jac = np.empty((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-6
        jac[:, j] = (derivatives(p, x0 + e, 0.0) - derivatives(p, x0 - e, 0.0)) / 2e-6
    f = np.sort(np.abs(np.linalg.eigvals(jac).imag))[::2] / (2 * np.pi)
    body, hop = analytic_frequencies(p)
    assert f[0] == pytest.approx(body, rel=1e-6)
    assert f[1] == pytest.approx(hop, rel=1e-6)
    # Table 2 values: body ~1 Hz, wheel hop ~9 Hz
    assert 0.8 < body < 1.2 and 8 < hop < 10


def test_free_response_rings_at_the_body_frequency() -> None:
    p = VehicleParams(cs_l=50.0, cs_n=0.0, cs_a=0.0, ks_n=0.0)
    road = RoadProfile(np.array([0.0, 1e4]), np.zeros(2), np.zeros(2), np.array(["A", "A"]), 1e4)
    out = integrate(p, road, speeds=(10.0,), segment_ends=(1e4,), duration_s=60.0,
                    x0=np.array([0.01, 0.0, 0.0, 0.0]))
    zs = out.state[:, 0]
    spec = np.abs(np.fft.rfft(zs * np.hanning(zs.size)))
    freq = np.fft.rfftfreq(zs.size, 1e-3)
    assert freq[np.argmax(spec)] == pytest.approx(analytic_frequencies(p)[0], abs=0.03)


def test_rk4_converges_at_fourth_order() -> None:
    p = VehicleParams(cs_n=0.0, cs_a=0.0)  # the sqrt damper is not smooth at v = 0
    dx = 1e-4
    x = np.arange(0, 40.0, dx)
    z = 0.01 * np.sin(2 * np.pi * x / 3.0) + 0.005 * np.sin(2 * np.pi * x / 1.1)
    road = RoadProfile(x, z, np.zeros_like(x), np.full(x.size, "C"), dx)
    finals = []
    for fs in (250.0, 500.0, 1000.0, 2000.0):
        out = integrate(p, road, speeds=(10.0,), segment_ends=(40.0,), duration_s=2.0, fs_sim=fs)
        finals.append(out.state[-1])
    d1 = np.abs(finals[0] - finals[1]).max()
    d2 = np.abs(finals[1] - finals[2]).max()
    d3 = np.abs(finals[2] - finals[3]).max()
    # successive differences shrink by 2^p for a method of order p: observed order ~4
    # (finer steps than these hit the floor set by the linearly interpolated road)
    assert np.log2(d1 / d2) == pytest.approx(4.0, abs=0.75)
    assert np.log2(d2 / d3) == pytest.approx(4.0, abs=0.75)


def test_accelerations_vectorised_match_scalar() -> None:
    p = VehicleParams()
    rng = np.random.default_rng(0)
    s = rng.normal(size=(5, 50)) * 0.02
    a_s, a_u = accelerations(p, *s)
    for i in range(50):
        b_s, b_u = accelerations(p, *(float(v) for v in s[:, i]))
        assert a_s[i] == pytest.approx(b_s, rel=1e-12) and a_u[i] == pytest.approx(b_u, rel=1e-12)


def test_tyre_deflection_follows_from_accelerations() -> None:
    from roadstream.scenarios import get_scenario, simulate

    d = simulate(get_scenario("P1"), seed=3, duration_s=5.0)
    p = d.truth_vehicle
    tyre = d.truth["zu"] - d.truth["elevation"]
    est = -(p.ms * d.truth["acc_sprung"] + p.mu * d.truth["acc_unsprung"]) / p.kt
    assert np.abs(tyre - est).max() < 1e-4


def test_vehicle_params_validation_and_yaml(tmp_path) -> None:
    assert VehicleParams.from_yaml("config/vehicle.yaml") == VehicleParams()
    with pytest.raises(VehicleParamsError, match="'ms'.*-1"):
        VehicleParams(ms=-1)
    bad = tmp_path / "v.yaml"
    bad.write_text("ms: 400\nmass: 3\n")
    with pytest.raises(VehicleParamsError, match="mass"):
        VehicleParams.from_yaml(bad)
    assert VehicleParams().scaled(ms=1.2).ms == pytest.approx(480.0)
