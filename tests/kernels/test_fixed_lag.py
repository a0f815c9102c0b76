"""Fixed-lag SCKF (SckfParams.lag): the road-history augmentation, numpy vs numba, chunking, hostile input."""

from __future__ import annotations

import numpy as np
import pytest
from kernels_sim import simulate
from test_sckf import FIELDS, close, hostile

from roadstream.kernels.sckf import (
    FLAG_GAP,
    FLAG_INVALID,
    FLAG_REINIT,
    FLAG_UPDATED,
    NX,
    SckfOutputs,
    SckfParams,
    ckf_run_numpy,
    sckf_init,
    sckf_run_numpy,
)
from roadstream.kernels.sckf_numba import sckf_run, sckf_run_traced
from roadstream.kernels.smoother import srcks_smooth
from roadstream.physics.vehicle import VehicleParams

LAG_FIELDS = (*FIELDS, "zr_lag", "sigma_zr_lag")
LINEAR = VehicleParams(ks_n=0.0, cs_n=0.0, cs_a=0.0)


def close_lag(a: SckfOutputs, b: SckfOutputs, tol: float = 1e-9) -> None:
    close(a, b, tol)
    for k in ("zr_lag", "sigma_zr_lag"):
        u, v = getattr(a, k), getattr(b, k)
        np.testing.assert_allclose(u, v, rtol=0, atol=tol * max(1e-12, float(np.abs(v).max())), err_msg=k)


@pytest.mark.parametrize("estimate_bias", [True, False])
def test_dimensions_and_lag0_outputs(estimate_bias: bool) -> None:
    for lag in (0, 1, 3):
        p = SckfParams(estimate_bias=estimate_bias, lag=lag)
        assert p.nx == NX + 2 * estimate_bias + lag and p.initial_std().shape == (p.nx,)
        t = np.arange(50, dtype=np.int64) * 10_000_000
        _, o = sckf_run(sckf_init(p), t, np.zeros((50, 2)), 10.0, p)
        assert o.x.shape == (50, p.nx) and o.zr_lag.shape == (50,)
        if lag == 0:  # no history: zr_lag is zr itself
            assert np.array_equal(o.zr_lag, o.x[:, 4]) and np.array_equal(o.sigma_zr_lag, o.sigma_zr)
        else:
            assert np.array_equal(o.zr_lag, o.x[:, -1])
    with pytest.raises(ValueError):
        SckfParams(lag=-1)
    with pytest.raises(ValueError):
        SckfParams(lag=1, lag_points="bogus")


def test_history_is_a_shift_without_measurements() -> None:
    # predict only (every sample invalid): r_j at k is the predicted zr of sample k - j
    n, lag = 40, 3
    p = SckfParams(lag=lag, estimate_bias=False)
    x0 = np.zeros(p.nx)
    x0[4] = 0.01
    x0[0] = x0[2] = 0.01
    t = np.arange(n, dtype=np.int64) * 10_000_000
    z = np.full((n, 2), np.nan)
    for run in (sckf_run, sckf_run_numpy):
        _, o = run(sckf_init(p, x0), t, z, 10.0, p)
        assert np.all(o.flags & FLAG_INVALID)
        for j in range(1, lag + 1):
            np.testing.assert_allclose(o.x[lag:, NX - 1 + j], o.x[lag - j:n - j, 4], rtol=0, atol=1e-15)


RULES = ["augmented", "core"]


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("estimate_bias", [True, False])
def test_numba_equals_numpy_lag(estimate_bias: bool, rule: str) -> None:
    t, z, v = hostile()
    p = SckfParams(estimate_bias=estimate_bias, q_model=(0, 1e-6, 0, 1e-6, 0), lag=2, lag_points=rule)
    sa, a = sckf_run_numpy(sckf_init(p), t, z, v, p)
    sb, b = sckf_run(sckf_init(p), t, z, v, p)
    close_lag(a, b)
    # numpy's LAPACK QR and the compiled Householder round differently; on this hostile input
    # with Eq. 3's +cs_a the two square roots part by 1.0e-8 relative at worst (9e-11 with -cs_a)
    np.testing.assert_allclose(sa.S, sb.S, rtol=1e-7, atol=1e-15)
    assert (sa.t_ns, sa.n_reinit, sa.n_since_init) == (sb.t_ns, sb.n_reinit, sb.n_since_init)


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("estimate_bias", [True, False])
def test_sckf_equals_plain_ckf_lag(c_road_paper, estimate_bias: bool, rule: str) -> None:
    d, n = c_road_paper, 300
    p = SckfParams(estimate_bias=estimate_bias, lag=2, lag_points=rule)
    _, a = sckf_run_numpy(sckf_init(p), d.t_ns[:n], d.z[:n], d.speed, p)
    _, b = ckf_run_numpy(sckf_init(p), d.t_ns[:n], d.z[:n], d.speed, p)
    close_lag(a, b)


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("run", [sckf_run, sckf_run_numpy])
def test_chunked_equals_one_pass_bitwise_lag(run, rule: str) -> None:
    t, z, v = hostile()
    p = SckfParams(lag=2, lag_points=rule)
    s1, whole = run(sckf_init(p), t, z, v, p)
    st, parts = sckf_init(p), []
    for a, b in [(0, 1), (1, 77), (77, 301), (301, 302), (302, 451), (451, 600)]:
        st, o = run(st, t[a:b], z[a:b], v[a:b], p)
        parts.append(o)
    joined = SckfOutputs.concat(parts)
    for k in (*LAG_FIELDS, "flags"):
        assert np.array_equal(getattr(whole, k), getattr(joined, k)), k
    assert np.array_equal(s1.x, st.x) and np.array_equal(s1.S, st.S)


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("estimate_bias", [True, False])
def test_hostile_input_never_nan_lag(estimate_bias: bool, rule: str) -> None:
    t, z, v = hostile()
    p = SckfParams(lag=2, estimate_bias=estimate_bias, lag_points=rule)
    _, o = sckf_run(sckf_init(p), t, z, v, p)
    for k in LAG_FIELDS:
        assert np.all(np.isfinite(getattr(o, k))), k
    assert np.all(o.flags[[50, 51, 52, 80, 120, 134]] & FLAG_INVALID)
    assert np.all(o.flags[200:260] & FLAG_UPDATED)
    assert o.flags[300] & FLAG_REINIT and not o.flags[299] & FLAG_REINIT
    assert o.flags[400] & FLAG_GAP and not o.flags[400] & FLAG_REINIT
    assert np.median(o.nis[560:]) < 10
    # garbage
    n = 400
    rng = np.random.default_rng(1)
    zg = rng.standard_normal((n, 2)) * 40.0
    zg[::7] = 1e300
    zg[::11] = -1e-300
    tg = np.cumsum(rng.integers(0, 3, n)).astype(np.int64) * 10_000_000
    vg = rng.uniform(-100, 100, n)
    _, og = sckf_run(sckf_init(p), tg, zg, vg, p)
    for k in LAG_FIELDS:
        assert np.all(np.isfinite(getattr(og, k))), k


def test_linear_model_augmentation_is_exact() -> None:
    # linear car: the cubature filter is the Kalman filter, so the augmentation must leave the
    # car + road marginal unchanged, and the history can only become more certain
    d = simulate(10.0, 10.0, "C", 0.001, seed=7, vehicle=LINEAR)
    p0 = SckfParams(vehicle=LINEAR, estimate_bias=False)
    _, a = sckf_run(sckf_init(p0), d.t_ns, d.z, d.speed, p0)
    for lag in (1, 3):
        p = SckfParams(vehicle=LINEAR, estimate_bias=False, lag=lag)
        _, b = sckf_run(sckf_init(p), d.t_ns, d.z, d.speed, p)
        np.testing.assert_allclose(b.x[:, :NX], a.x[:, :NX], rtol=0, atol=1e-9 * np.abs(a.x[:, :NX]).max())
        np.testing.assert_allclose(b.sigma_zr, a.sigma_zr, rtol=1e-7)
        # std of zr_{k-L} given z_1..k <= given z_1..k-L
        assert np.all(b.sigma_zr_lag[lag:] <= a.sigma_zr[:-lag] * (1 + 1e-9))


@pytest.mark.parametrize("estimate_bias", [True, False])
def test_core_rule_leaves_the_filter_unchanged(estimate_bias: bool) -> None:
    # lag_points="core": the car + road + bias estimate is the L = 0 filter's, bit for bit, on
    # hostile input too; only the history is added
    t, z, v = hostile()
    p0 = SckfParams(estimate_bias=estimate_bias, q_model=(0, 1e-6, 0, 1e-6, 0))
    _, a = sckf_run(sckf_init(p0), t, z, v, p0)
    p = SckfParams(estimate_bias=estimate_bias, q_model=(0, 1e-6, 0, 1e-6, 0), lag=3, lag_points="core")
    _, b = sckf_run(sckf_init(p), t, z, v, p)
    assert np.array_equal(b.x[:, : p.n_core], a.x) and np.array_equal(b.flags, a.flags)
    assert np.array_equal(b.sigma_zr, a.sigma_zr) and np.array_equal(b.nis, a.nis)


def test_smoother_runs_on_a_lagged_trace() -> None:
    d = simulate(4.0, 10.0, "C", 0.001, seed=8)
    p = SckfParams(lag=2)
    _, out, tr = sckf_run_traced(sckf_init(p), d.t_ns, d.z, d.speed, p)
    sm = srcks_smooth(tr, p)
    assert sm.x.shape == out.x.shape and np.all(np.isfinite(sm.x))
    # the smoothed history is the smoothed road two steps earlier
    np.testing.assert_allclose(sm.x[100:, -1], sm.x[98:-2, 4], rtol=0, atol=2e-4)
