import math

import numpy as np
from scipy.integrate import quad_vec
from scipy.linalg import expm
from scipy.signal import welch

from roadstream.kernels.road_model import (
    ROAD_CLASS_GQ,
    continuous_jacobian,
    ou_coefficients,
    process_noise_table,
    simulate_ou_road,
    stationary_std,
    van_loan,
)
from roadstream.physics.vehicle import VehicleParams


def test_road_psd_matches_class():
    gq = ROAD_CLASS_GQ["C"]
    z = simulate_ou_road(400_000, 0.05, gq, np.random.default_rng(0))
    f, P = welch(z, fs=20.0, nperseg=8192)
    band = (f > 0.05) & (f < 2.0)
    ratio = P[band] / (gq * (0.1 / f[band]) ** 2)
    assert abs(np.median(ratio) - 1.0) < 0.1  # one-sided PSD = Gq (n/n0)^-2, not 2 Gq
    assert abs(np.std(z) / stationary_std(gq) - 1.0) < 0.15


def test_van_loan_equals_integral():
    veh = VehicleParams()
    A = continuous_jacobian(veh, 10.0)
    _, b = ou_coefficients(1.0)
    Qc = np.zeros((5, 5))
    Qc[4, 4] = b * b * 10.0
    F, Q = van_loan(A, Qc, 0.01)
    Qi, _ = quad_vec(lambda s: expm(A * s) @ Qc @ expm(A * s).T, 0.0, 0.01, epsabs=1e-16, epsrel=1e-10)
    np.testing.assert_allclose(F, expm(A * 0.01), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(Q, Qi, rtol=1e-7, atol=1e-14 * np.abs(Qi).max())
    assert abs(Q[3, 4]) > 0.5 * math.sqrt(Q[3, 3] * Q[4, 4])  # the road pushes the wheel within the step


def test_table_factor():
    tab = process_noise_table(VehicleParams(), v_max=20.0, dv=1.0)
    for i in (0, 5, 20):
        np.testing.assert_allclose(tab.SQ_unit[i] @ tab.SQ_unit[i].T, tab.Q_unit[i],
                                   atol=1e-12 * max(tab.Q_unit[i].max(), 1e-30))
    assert tab.index(7.4) == 7 and tab.index(1e3) == 20
