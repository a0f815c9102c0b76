"""PASCKF: one gamma scales the correlated Q, eta guard, convergence detector, divergence re-init."""

from __future__ import annotations

import numpy as np
from kernels_sim import simulate

from roadstream.kernels.pasckf import PasckfParams, eta_of, gamma_of, pasckf_init, pasckf_run
from roadstream.kernels.road_model import ROAD_CLASS_GQ
from roadstream.kernels.sckf import FLAG_REINIT, SckfParams, sckf_init
from roadstream.kernels.sckf_numba import sckf_run


def test_gamma_is_the_class_ratio_and_scales_q_only() -> None:
    p = PasckfParams()
    assert [gamma_of(c, p) for c in "ABCDE"] == [1 / 16, 1 / 4, 1.0, 4.0, 16.0]
    d = simulate(5.0, 10.0, "D", 0.001, seed=2)
    _, a = pasckf_run(pasckf_init(p), d.t_ns, d.z, d.speed, "D", p)
    _, b = sckf_run(sckf_init(p.sckf), d.t_ns, d.z, d.speed, p.sckf, ROAD_CLASS_GQ["D"])
    assert np.array_equal(a.sckf.x, b.x)  # PASCKF = SCKF with Q scaled by gamma, nothing else
    assert not np.array_equal(a.sckf.x, sckf_run(sckf_init(p.sckf), d.t_ns, d.z, d.speed, p.sckf)[1].x)


def test_eta_guarded() -> None:
    z = np.array([[0.0, 0.0], [1e-12, 0.0], [1.0, 0.0], [np.nan, 0.0]])
    zp = np.array([[0.01, 0.0], [0.01, 0.0], [1.05, 0.0], [0.0, 0.0]])
    used = np.array([True, True, True, False])
    eta = eta_of(zp, z, used, 0.05)
    np.testing.assert_allclose(eta[:3], [0.2, 0.2, 0.05], rtol=1e-6)
    assert eta[3] == np.inf and not np.any(np.isnan(eta))


def test_convergence_detector(c_road_paper) -> None:
    d = c_road_paper
    p = PasckfParams()
    _, o = pasckf_run(pasckf_init(p), d.t_ns, d.z, d.speed, "C", p)
    assert not o.converged[:99].any()  # warm-up: one window
    assert o.converged[1000:].mean() > 0.9
    assert np.median(o.eta[500:]) < 0.1  # Eq. 28 below the paper's threshold when converged


def test_divergence_reinitialises_and_recovers() -> None:
    d = simulate(30.0, 10.0, "C", 0.001, seed=4)
    z = d.z.copy()
    rng = np.random.default_rng(0)
    z[1000:1300] = rng.standard_normal((300, 2)) * 30.0  # 3 s of garbage
    p = PasckfParams(SckfParams(div_nis=1e3))
    _, o = pasckf_run(pasckf_init(p), d.t_ns, z, d.speed, "C", p)
    assert np.all(np.isfinite(o.sckf.x)) and not np.any(np.isnan(o.eta))
    assert (o.sckf.flags[1000:1300] & FLAG_REINIT).any()
    assert o.converged[-500:].mean() > 0.9  # back to consistent after the garbage
