"""SCKF: cross-checks (plain CKF, filterpy UKF, numpy vs numba), chunking, hostile input, bias, accuracy."""

from __future__ import annotations

import numpy as np
import pytest
from kernels_sim import inband, simulate

from roadstream.kernels.sckf import (
    FLAG_GAP,
    FLAG_INVALID,
    FLAG_REINIT,
    FLAG_UPDATED,
    NX,
    SckfOutputs,
    SckfParams,
    _sq_total,
    ckf_run_numpy,
    f_numpy,
    h_numpy,
    sckf_init,
    sckf_run_numpy,
    tria_numpy,
)
from roadstream.kernels.sckf_numba import sckf_run, tria_nb

FIELDS = ("x", "sigma_zr", "z_pred", "z_post", "innov", "nis", "nis_ema")


def close(a: SckfOutputs, b: SckfOutputs, tol: float = 1e-9) -> None:
    for k in FIELDS:
        u, v = getattr(a, k), getattr(b, k)
        # agreement relative to the field's scale (values near zero carry absolute rounding)
        np.testing.assert_allclose(u, v, rtol=0, atol=tol * max(1e-12, float(np.abs(v).max())), err_msg=k)
    np.testing.assert_array_equal(a.flags, b.flags)


def hostile(n: int = 600, seed: int = 3):
    d = simulate(n / 100.0 + 0.5, 10.0, "C", 0.001, seed=seed)
    t = d.t_ns[:n].copy()
    z = d.z[:n].copy()
    z[50:53] = np.nan  # NaN samples
    z[80, 1] = np.inf
    z[120:125] = 50.0  # saturation
    z[130:135] = -50.0
    z[200:260] = 0.0  # zeros
    t[300:] += 2_000_000_000  # a 2 s gap
    t[400:] += 300_000_000  # a 0.3 s gap: propagated
    t[450] = t[449]  # repeated time stamp
    v = np.full(n, 10.0)
    v[500:505] = np.nan
    return t, z, v


@pytest.mark.parametrize("estimate_bias", [True, False])
def test_tria(estimate_bias: bool) -> None:
    rng = np.random.default_rng(0)
    A = rng.standard_normal((7, 19))
    L = np.zeros((7, 7))
    tria_nb(A.copy(), 7, 19, L)
    np.testing.assert_allclose(L, tria_numpy(A), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(L @ L.T, A @ A.T, rtol=1e-12, atol=1e-12)
    assert np.all(np.diag(L) > 0) and np.allclose(np.triu(L, 1), 0)


@pytest.mark.parametrize("estimate_bias", [True, False])
def test_sckf_equals_plain_ckf(c_road_paper, estimate_bias: bool) -> None:
    d, n = c_road_paper, 300
    p = SckfParams(estimate_bias=estimate_bias)
    _, a = sckf_run_numpy(sckf_init(p), d.t_ns[:n], d.z[:n], d.speed, p)
    _, b = ckf_run_numpy(sckf_init(p), d.t_ns[:n], d.z[:n], d.speed, p)
    close(a, b)


@pytest.mark.parametrize("estimate_bias", [True, False])
def test_numba_equals_numpy(estimate_bias: bool) -> None:
    t, z, v = hostile()
    p = SckfParams(estimate_bias=estimate_bias, q_model=(0, 1e-6, 0, 1e-6, 0))
    sa, a = sckf_run_numpy(sckf_init(p), t, z, v, p)
    sb, b = sckf_run(sckf_init(p), t, z, v, p)
    close(a, b)
    np.testing.assert_allclose(sa.S, sb.S, rtol=1e-9, atol=1e-15)
    assert (sa.t_ns, sa.n_reinit, sa.n_since_init) == (sb.t_ns, sb.n_reinit, sb.n_since_init)


def test_sckf_equals_filterpy_ukf(c_road_paper) -> None:
    pytest.importorskip("filterpy")
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    d, n = c_road_paper, 200
    p = SckfParams()
    nx = p.nx
    v = d.speed
    SQ = _sq_total(p, v, p.gq_nominal)
    # alpha=1, beta=0, kappa=0: lambda = 0, so the centre point has weight 0 (Wm[0] = Wc[0] = 0) and
    # the 2n others 1/(2n) at x +- sqrt(n) chol(P) columns: the third-degree cubature rule.
    pts = MerweScaledSigmaPoints(nx, alpha=1.0, beta=0.0, kappa=0.0)
    assert pts.Wm[0] == 0.0 and pts.Wc[0] == 0.0 and np.allclose(pts.Wm[1:], 1.0 / (2 * nx))
    ukf = UnscentedKalmanFilter(
        dim_x=nx, dim_z=2, dt=p.dt, points=pts,
        fx=lambda x, dt: f_numpy(p.vehicle, x[:, None], v, p)[:, 0],
        hx=lambda x: h_numpy(p.vehicle, x[:, None])[:, 0],
    )
    st = sckf_init(p)
    ukf.x = st.x.copy()
    ukf.P = st.S @ st.S.T
    ukf.Q = SQ @ SQ.T
    ukf.R = p.R
    # filterpy's update() reuses sigmas_f, which are zeros until the first predict(): draw them
    # from the initial (x, P) for the first update, as the SCKF does.
    ukf.sigmas_f = pts.sigma_points(ukf.x, ukf.P)
    xs, Ps = [], []
    for k in range(n):
        if k > 0:
            ukf.predict()
        ukf.update(d.z[k])
        xs.append(ukf.x.copy())
        Ps.append(ukf.P.copy())
    _, out = sckf_run_numpy(st, d.t_ns[:n], d.z[:n], v, p)
    xs_a = np.array(xs)
    assert np.all(np.abs(out.x - xs_a) <= 1e-9 * np.abs(xs_a).max(axis=0))
    st2, _ = sckf_run_numpy(st, d.t_ns[:n], d.z[:n], v, p)
    np.testing.assert_allclose(st2.S @ st2.S.T, Ps[-1], rtol=1e-7, atol=1e-18)
    np.testing.assert_allclose(np.sqrt(np.array(Ps)[:, 4, 4]), out.sigma_zr, rtol=1e-7)


@pytest.mark.parametrize("run", [sckf_run, sckf_run_numpy])
def test_chunked_equals_one_pass_bitwise(run) -> None:
    t, z, v = hostile()
    p = SckfParams()
    s1, whole = run(sckf_init(p), t, z, v, p)
    st, parts = sckf_init(p), []
    for a, b in [(0, 1), (1, 77), (77, 301), (301, 302), (302, 451), (451, 600)]:
        st, o = run(st, t[a:b], z[a:b], v[a:b], p)
        parts.append(o)
    joined = SckfOutputs.concat(parts)
    for k in (*FIELDS, "flags"):
        assert np.array_equal(getattr(whole, k), getattr(joined, k)), k
    assert np.array_equal(s1.x, st.x) and np.array_equal(s1.S, st.S)
    assert (s1.t_ns, s1.nis_ema, s1.n_since_init, s1.n_reinit) == (st.t_ns, st.nis_ema, st.n_since_init, st.n_reinit)


def test_hostile_input_never_nan() -> None:
    t, z, v = hostile()
    p = SckfParams()
    _, o = sckf_run(sckf_init(p), t, z, v, p)
    for k in FIELDS:
        assert np.all(np.isfinite(getattr(o, k))), k
    assert np.all(o.flags[[50, 51, 52, 80, 120, 134]] & FLAG_INVALID)  # NaN, inf and +-50 skipped
    assert np.all(o.flags[200:260] & FLAG_UPDATED)  # zeros are measurements
    assert o.flags[300] & FLAG_REINIT and not o.flags[299] & FLAG_REINIT  # 2 s gap: re-init
    assert o.flags[400] & FLAG_GAP and not o.flags[400] & FLAG_REINIT  # 0.3 s gap: propagated
    assert o.flags[450] & FLAG_UPDATED
    # the filter recovers after the gap: innovations back to noise level
    assert np.median(o.nis[560:]) < 10


def test_garbage_input_reinitialises_without_nan() -> None:
    n = 400
    rng = np.random.default_rng(1)
    z = rng.standard_normal((n, 2)) * 40.0  # random, physically impossible accelerations
    z[::7] = 1e300
    z[::11] = -1e-300
    t = np.cumsum(rng.integers(0, 3, n)).astype(np.int64) * 10_000_000
    v = rng.uniform(-100, 100, n)
    p = SckfParams()
    _, o = sckf_run(sckf_init(p), t, z, v, p)
    for k in FIELDS:
        assert np.all(np.isfinite(getattr(o, k))), k


def test_sensor_bias_does_not_drift() -> None:
    a = simulate(60.0, 10.0, "C", 0.001, seed=5)
    b = simulate(60.0, 10.0, "C", 0.001, seed=5, bias=0.02)
    p = SckfParams()
    _, oa = sckf_run(sckf_init(p), a.t_ns, a.z, a.speed, p)
    _, ob = sckf_run(sckf_init(p), b.t_ns, b.z, b.speed, p)
    r2_same, _, _ = inband(ob.x[:, 4], oa.x[:, 4], 0.1, 500)
    assert r2_same > 0.999  # in-band: the biased run equals the bias-free one
    dx = np.abs(ob.x[:, :NX] - oa.x[:, :NX])
    assert dx[1000:, [0, 2, 4]].max() < 0.005 and dx[1000:, [1, 3]].max() < 0.01  # no metres, no drift
    assert dx[-1000:].max() <= dx[1000:2000].max() + 1e-3
    assert abs(ob.x[-1, 5] - 0.02) < 0.003  # the body bias is found (the wheel bias only slowly)
    r2_b, _, _ = inband(ob.x[:, 4], b.truth[:, 4], 0.1, 500)
    assert r2_b > 0.8


def test_accuracy_c_road(c_road_paper, c_road_realistic) -> None:
    for d, r2_min in ((c_road_paper, 0.75), (c_road_realistic, 0.55)):
        sig = 0.001 if d is c_road_paper else 0.03
        p = SckfParams(sigma_acc=(sig, sig))
        _, o = sckf_run(sckf_init(p), d.t_ns, d.z, d.speed, p)
        r2, rmse, rms = inband(o.x[:, 4], d.truth[:, 4], d.speed * d.dt, 500)
        assert r2 > r2_min, (sig, r2, rmse, rms)
        assert 1.0 < np.mean(o.nis[500:]) < 3.0  # consistent: NIS ~ chi2(2)
