"""Cold-start compile work (issue 14 item 5): the shapes that keep it small must not change a bit of output.

The force law (kernels/force_law.py) is inlined into its callers' IR by numba (inline="always"), and a
copy is type-inferred and lowered at every call site; the cold compile of the SCKF and of the simulator
was dominated by those copies. So the RK4 stages of the SCKF's f and of the truth simulator run as a
loop around one call of the law, and the curves' interpolation is a plain call. These tests hold the
compiled loops equal, bit for bit, to the unrolled RK4 written out in plain Python (IEEE double,
operation by operation, as the kernels were before), and check that the live path's kernels are
compiled for one signature whatever array types the callers pass.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from roadstream.kernels import force_law
from roadstream.kernels.sckf import SckfParams, sckf_init
from roadstream.kernels.sckf_numba import _f_point, sckf_kernel, sckf_run
from roadstream.physics.road import generate_route
from roadstream.physics.simulate import integrate
from roadstream.physics.vehicle import VehicleParams

DYNO = {"rebound": [[0.05, 220], [0.1, 420], [0.3, 700], [0.6, 1000], [1.2, 1500]],
        "compression": [[0.05, 80], [0.1, 150], [0.3, 250], [0.6, 350], [1.2, 520]]}
VEHICLES = [VehicleParams(), VehicleParams(cs_a=-700.0, ks_n=5e5),
            VehicleParams.from_mapping({"damper_curve": DYNO, "spring_curve": [[-0.1, -1700], [0.0, 0.0],
                                                                               [0.05, 700], [0.1, 1600]]})]
_acc = force_law.accel.py_func  # the law in plain Python (its spring/damper/interp are plain Python too)


def _f_point_unrolled(p: np.ndarray, x: np.ndarray, a_t: float, h: float, n_sub: int) -> list[float]:
    """sckf_numba._f_point's car + road part as it was: four calls of the law, written out."""
    s0, s1, s2, s3, s4 = (float(v) for v in x[:5])
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n_sub):
        a1s, a1u = _acc(p, s0, s1, s2, s3, s4)
        k10, k11, k12, k13, k14 = s1, a1s, s3, a1u, -a_t * s4
        t0, t1, t2, t3, t4 = s0 + hh * k10, s1 + hh * k11, s2 + hh * k12, s3 + hh * k13, s4 + hh * k14
        a2s, a2u = _acc(p, t0, t1, t2, t3, t4)
        k20, k21, k22, k23, k24 = t1, a2s, t3, a2u, -a_t * t4
        t0, t1, t2, t3, t4 = s0 + hh * k20, s1 + hh * k21, s2 + hh * k22, s3 + hh * k23, s4 + hh * k24
        a3s, a3u = _acc(p, t0, t1, t2, t3, t4)
        k30, k31, k32, k33, k34 = t1, a3s, t3, a3u, -a_t * t4
        t0, t1, t2, t3, t4 = s0 + h * k30, s1 + h * k31, s2 + h * k32, s3 + h * k33, s4 + h * k34
        a4s, a4u = _acc(p, t0, t1, t2, t3, t4)
        k40, k41, k42, k43, k44 = t1, a4s, t3, a4u, -a_t * t4
        s0 = s0 + h6 * (k10 + 2.0 * k20 + 2.0 * k30 + k40)
        s1 = s1 + h6 * (k11 + 2.0 * k21 + 2.0 * k31 + k41)
        s2 = s2 + h6 * (k12 + 2.0 * k22 + 2.0 * k32 + k42)
        s3 = s3 + h6 * (k13 + 2.0 * k23 + 2.0 * k33 + k43)
        s4 = s4 + h6 * (k14 + 2.0 * k24 + 2.0 * k34 + k44)
    return [s0, s1, s2, s3, s4]


@pytest.mark.parametrize("vehicle", VEHICLES)
@pytest.mark.parametrize("n_sub", [1, 3])
def test_sckf_rk4_loop_equals_the_unrolled_stages_bit_for_bit(vehicle: VehicleParams, n_sub: int) -> None:
    p = vehicle.as_array()
    rng = np.random.default_rng(5)
    nx, n_core = 9, 7  # car + road, two biases, two road-history rows
    X = np.ascontiguousarray(rng.normal(0.0, [[0.02], [0.3], [0.01], [0.5], [0.01], [0.1], [0.1], [0.01], [0.01]],
                                        (nx, 12)))
    Y = np.zeros_like(X)
    a_t, h = 0.7, 0.01 / n_sub
    for col in range(X.shape[1]):
        _f_point(p, X, col, a_t, h, n_sub, Y, n_core)
        want = _f_point_unrolled(p, X[:, col], a_t, h, n_sub)
        assert Y[:5, col].tolist() == want, col  # exact: the same IEEE operations in the same order
        assert Y[5:7, col].tolist() == X[5:7, col].tolist()  # biases constant
        assert Y[7:, col].tolist() == [X[4, col], X[7, col]]  # road history shifted


def _rk4_unrolled(p: np.ndarray, h: float, n: int, dx: float, z: np.ndarray, ends: np.ndarray, speeds: np.ndarray,
                  ramp: float, x0: np.ndarray, s0: float) -> tuple[np.ndarray, np.ndarray]:
    """simulate._rk4_loop as it was (four calls of the law per step), in plain Python."""
    road_at, speed_at = _rk4_loop_helpers()
    zs, vs, zu, vu = (float(v) for v in x0)
    s = s0
    state = np.empty((n, 4))
    acc = np.empty((n, 2))
    for k in range(n):
        v = speed_at(s, ends, speeds, ramp)
        a1s, a1u = _acc(p, zs, vs, zu, vu, road_at(s, dx, z))
        state[k] = zs, vs, zu, vu
        acc[k] = a1s, a1u
        if k == n - 1:
            break
        vm = speed_at(s + 0.5 * h * v, ends, speeds, ramp)
        s_next = s + h * vm
        zr_half = road_at(s + 0.5 * h * vm, dx, z)
        zr1 = road_at(s_next, dx, z)
        k1 = (vs, a1s, vu, a1u)
        a2s, a2u = _acc(p, zs + 0.5 * h * k1[0], vs + 0.5 * h * k1[1], zu + 0.5 * h * k1[2], vu + 0.5 * h * k1[3],
                        zr_half)
        k2 = (vs + 0.5 * h * k1[1], a2s, vu + 0.5 * h * k1[3], a2u)
        a3s, a3u = _acc(p, zs + 0.5 * h * k2[0], vs + 0.5 * h * k2[1], zu + 0.5 * h * k2[2], vu + 0.5 * h * k2[3],
                        zr_half)
        k3 = (vs + 0.5 * h * k2[1], a3s, vu + 0.5 * h * k2[3], a3u)
        a4s, a4u = _acc(p, zs + h * k3[0], vs + h * k3[1], zu + h * k3[2], vu + h * k3[3], zr1)
        k4 = (vs + h * k3[1], a4s, vu + h * k3[3], a4u)
        zs += h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        vs += h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        zu += h / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        vu += h / 6.0 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
        s = s_next
    return state, acc


def _rk4_loop_helpers():  # type: ignore[no-untyped-def]
    from roadstream.physics import simulate

    return simulate._road_at.py_func, simulate._speed_at.py_func


@pytest.mark.parametrize("vehicle", VEHICLES)
def test_simulator_rk4_loop_equals_the_unrolled_stages_bit_for_bit(vehicle: VehicleParams) -> None:
    road = generate_route("C:40", seed=2, lead_in_m=5.0)
    sim = integrate(vehicle, road, speeds=(8.0, 12.0), segment_ends=(20.0, 45.0), duration_s=0.4)
    x0 = np.array([float(road.at(np.array([0.0]))[0]), 0.0, float(road.at(np.array([0.0]))[0]), 0.0])
    state, acc = _rk4_unrolled(vehicle.as_array(), 1e-3, sim.t.size, road.dx, road.elevation,
                               np.array([20.0, 45.0]), np.array([8.0, 12.0]), 10.0, x0, 0.0)
    np.testing.assert_array_equal(sim.state, state)
    np.testing.assert_array_equal(sim.acc, acc)
    assert np.all(np.isfinite(sim.acc)) and np.abs(sim.acc).max() > 0.0


def test_the_law_in_python_and_compiled_agree_exactly() -> None:
    """What the two tests above rely on: force_law.accel compiled == accel.py_func, bit for bit."""
    rng = np.random.default_rng(3)
    for vehicle in VEHICLES:
        p = vehicle.as_array()
        for zs, vs, zu, vu, zr in rng.normal(0.0, [0.05, 0.8, 0.02, 1.2, 0.02], (200, 5)):
            assert force_law.accel(p, zs, vs, zu, vu, zr) == _acc(p, zs, vs, zu, vu, zr)
    assert math.isfinite(_acc(VEHICLES[0].as_array(), 0.0, 0.0, 0.0, 0.0, 0.01)[1])


def test_the_sckf_kernel_has_one_specialisation_whatever_the_callers_pass() -> None:
    p = SckfParams(lag=2)
    n = 30
    t64 = np.arange(n, dtype=np.int64) * 10_000_000
    z = np.random.default_rng(1).normal(0.0, 0.2, (n, 2))
    ro_t, ro_z = t64.copy(), z.copy()
    ro_t.flags.writeable = ro_z.flags.writeable = False  # read-only inputs (np.frombuffer, broadcast views)
    outs = [sckf_run(sckf_init(p), t64, z, 10.0, p)[1],
            sckf_run(sckf_init(p), t64.astype(np.int32) * 1, z.astype(np.float32), 10, p)[1],
            sckf_run(sckf_init(p), t64[::-1][::-1], np.asfortranarray(z), np.full(n, 10.0, np.float32), p)[1],
            sckf_run(sckf_init(p), ro_t, ro_z, np.full(n, 10.0), p, np.full(n, 512e-6))[1]]
    assert len(sckf_kernel.signatures) == 1, sckf_kernel.signatures
    np.testing.assert_array_equal(outs[0].x, outs[2].x)
    assert outs[1].x.shape == outs[0].x.shape
