"""The one force law (Eq. 3-5 and measured curves): compiled == numpy, curves == the law they sample."""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from roadstream.kernels import force_law
from roadstream.physics.road import generate_route
from roadstream.physics.simulate import integrate
from roadstream.physics.vehicle import VehicleParams, VehicleParamsError

DYNO = {"rebound": [[0.05, 220], [0.1, 420], [0.3, 700], [0.6, 1000], [1.2, 1500]],
        "compression": [[0.05, 80], [0.1, 150], [0.3, 250], [0.6, 350], [1.2, 520]]}


@nb.njit(cache=True)
def _compiled(p: np.ndarray, d: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.empty((d.size, 4))
    for i in range(d.size):
        out[i, 0] = force_law.spring_force(p, d[i])
        out[i, 1] = force_law.damper_force(p, v[i])
        out[i, 2], out[i, 3] = force_law.accel(p, 0.01 + d[i], v[i], 0.01, 0.0, 0.012)
    return out


def test_eq3_as_printed_rebound_is_stiffer() -> None:
    p = VehicleParams()  # Table 2: cs_l 1780, cs_a +1000 -> 2780 rebound, 780 compression (+ the sqrt term)
    v = 0.1
    sq = p.cs_n * np.sqrt(v)
    assert p.damper(v) == pytest.approx(2780 * v + sq)
    assert p.damper(-v) == pytest.approx(-(780 * v + sq))
    old = VehicleParams(cs_a=-1000.0)  # roadstream's law before 2026-12
    assert old.damper(v) == pytest.approx(780 * v + sq)


@pytest.mark.parametrize("vehicle", [VehicleParams(), VehicleParams(cs_a=-700.0, ks_n=5e5),
                                     VehicleParams.from_mapping({"damper_curve": DYNO,
                                                                 "spring_curve": [[-0.1, -1700], [0.0, 0.0],
                                                                                  [0.05, 700], [0.1, 1600]]})])
def test_compiled_equals_numpy(vehicle: VehicleParams) -> None:
    rng = np.random.default_rng(1)
    d = rng.uniform(-0.15, 0.15, 500)  # beyond the curves' ends too (linear extrapolation)
    v = rng.uniform(-1.5, 1.5, 500)
    p = vehicle.as_array()
    got = _compiled(p, d, v)
    np.testing.assert_allclose(got[:, 0], vehicle.spring(d), rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(got[:, 1], vehicle.damper(v), rtol=1e-14, atol=1e-12)
    a_s, a_u = force_law.accelerations_np(p, 0.01 + d, v, 0.01, 0.0, 0.012)
    np.testing.assert_allclose(got[:, 2], a_s, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(got[:, 3], a_u, rtol=1e-14, atol=1e-12)


def test_dyno_sheet_is_read_as_a_signed_table() -> None:
    p = VehicleParams.from_mapping({"damper_curve": DYNO})
    assert p.damper(0.0) == 0.0
    assert p.damper(0.1) == pytest.approx(420.0) and p.damper(-0.1) == pytest.approx(-150.0)
    assert p.damper(0.2) == pytest.approx(560.0)  # halfway between 0.1 and 0.3
    assert p.damper(2.4) == pytest.approx(1500 + 500 / 0.6 * 1.2)  # extrapolated with the end slope
    assert VehicleParams.from_mapping(p.to_dict()) == p


def test_a_curve_sampled_from_the_law_drives_like_the_law() -> None:
    law = VehicleParams()
    v = np.concatenate([-np.geomspace(1.5, 1e-4, 120), [0.0], np.geomspace(1e-4, 1.5, 120)])
    d = np.linspace(-0.2, 0.2, 201)
    curve = VehicleParams(damper_curve=tuple(zip(v, law.damper(v), strict=True)),
                          spring_curve=tuple(zip(d, law.spring(d), strict=True)))
    road = generate_route("C:80", seed=2, lead_in_m=20.0)
    a = integrate(law, road, speeds=(10.0,), segment_ends=(100.0,), duration_s=5.0)
    b = integrate(curve, road, speeds=(10.0,), segment_ends=(100.0,), duration_s=5.0)
    rms = np.sqrt(np.mean(a.acc**2, axis=0))
    err = np.sqrt(np.mean((a.acc - b.acc) ** 2, axis=0))
    assert np.all(err < 0.01 * rms), (err, rms)


@pytest.mark.parametrize("bad", [
    {"damper_curve": {"rebound": [[0.1, 100]], "compression": [[0.1, 50], [0.2, 80]]}},  # one node
    {"damper_curve": {"rebound": [[0.1, 100], [0.05, 200]], "compression": [[0.1, 50], [0.2, 80]]}},
    {"damper_curve": {"rebound": [[0.1, 300], [0.2, 100]], "compression": [[0.1, 50], [0.2, 80]]}},
    {"damper_curve": {"rebound": [[0.1, float("nan")], [0.2, 100]], "compression": [[0.1, 50], [0.2, 80]]}},
    {"damper_curve": {"rebound": [[0.1, 100], [0.2, 200]]}},
    {"spring_curve": [[0.01, 10], [0.1, 100]]},  # does not span the ride height
    {"cs_a": 5000.0},  # the compression force would fall with |v|
])
def test_bad_curves_and_laws_are_refused(bad: dict) -> None:
    with pytest.raises(VehicleParamsError, match="vehicle parameter"):
        VehicleParams.from_mapping(bad)
