"""Batched SCKF: equals V separate sckf_run calls, chunked == one pass, hostile lanes stay in their lane."""

from __future__ import annotations

import numpy as np
import pytest
from kernels_sim import simulate
from test_sckf import hostile

from roadstream.kernels.sckf import SckfOutputs, SckfParams, sckf_init
from roadstream.kernels.sckf_batched import SckfBatchState, batch_init, sckf_run_batched
from roadstream.kernels.sckf_numba import sckf_run

FIELDS = ("x", "sigma_zr", "z_pred", "z_post", "innov", "nis", "nis_ema", "zr_lag", "sigma_zr_lag")


def fleet(V: int = 5, n: int = 600):
    """V vehicles: clean drives at different speeds and classes, plus hostile lanes."""
    t_h, z_h, v_h = hostile(n)
    T = np.zeros((n, V), np.int64)
    Z = np.zeros((n, V, 2))
    S = np.zeros((n, V))
    for i in range(V):
        if i % 3 == 1:
            T[:, i], Z[:, i], S[:, i] = t_h, z_h, v_h
        else:
            d = simulate(n / 100.0 + 0.5, 8.0 + 2.0 * i, "BCD"[i % 3], 0.001, seed=30 + i)
            T[:, i], Z[:, i], S[:, i] = d.t_ns[:n] + 3_000_000 * i, d.z[:n], d.speed
    G = np.where(np.arange(V) % 2 == 0, 256e-6, 1024e-6)[None, :] * np.ones((n, 1))
    G[10:20, 0] = np.nan  # falls back to the nominal class
    return T, Z, S, G


def check_equal(ob: SckfOutputs, singles: list[SckfOutputs], tol: float = 1e-9) -> None:
    for i, o in enumerate(singles):
        for k in FIELDS:
            u, v = getattr(ob, k)[:, i], getattr(o, k)
            np.testing.assert_allclose(u, v, rtol=0, atol=tol * max(1e-12, float(np.abs(v).max())), err_msg=f"{k} {i}")
        np.testing.assert_array_equal(ob.flags[:, i], o.flags)


@pytest.mark.parametrize("cfg", [dict(), dict(estimate_bias=False), dict(lag=2), dict(lag=3, lag_points="core"),
                                 dict(q_model=(0, 1e-6, 0, 1e-6, 0), estimate_bias=False, lag=1)])
def test_batched_equals_separate_runs(cfg) -> None:
    T, Z, S, G = fleet()
    p = SckfParams(**cfg)
    V = Z.shape[1]
    sb, ob = sckf_run_batched(batch_init(p, V), T, Z, S, p, G, block=2)  # blocks of 2 lanes + a remainder
    singles = []
    for i in range(V):
        st, o = sckf_run(sckf_init(p), T[:, i], Z[:, i], S[:, i], p, G[:, i])
        singles.append(o)
        np.testing.assert_allclose(sb.x[i], st.x, rtol=0, atol=1e-9 * np.abs(st.x).max())
        assert (sb.t_ns[i], sb.n_reinit[i], sb.n_since_init[i]) == (st.t_ns, st.n_reinit, st.n_since_init)
    check_equal(ob, singles)
    assert all(np.all(np.isfinite(getattr(ob, k))) for k in FIELDS)


def test_shared_time_and_scalar_speed() -> None:
    d = simulate(6.0, 10.0, "C", 0.001, seed=3)
    V = 3
    Z = np.stack([d.z, d.z * 1.1, d.z * 0.9], axis=1)
    p = SckfParams()
    _, ob = sckf_run_batched([sckf_init(p)] * V, d.t_ns, Z, 10.0, p)
    singles = [sckf_run(sckf_init(p), d.t_ns, Z[:, i], 10.0, p)[1] for i in range(V)]
    check_equal(ob, singles)


@pytest.mark.parametrize("lag", [0, 2])
def test_batched_chunked_equals_one_pass_bitwise(lag: int) -> None:
    T, Z, S, G = fleet()
    p = SckfParams(lag=lag)
    V = Z.shape[1]
    s1, whole = sckf_run_batched(batch_init(p, V), T, Z, S, p, G)
    st, parts = batch_init(p, V), []
    for a, b in [(0, 1), (1, 77), (77, 301), (301, 302), (302, 451), (451, 600)]:
        st, o = sckf_run_batched(st, T[a:b], Z[a:b], S[a:b], p, G[a:b])
        parts.append(o)
    joined = SckfOutputs.concat(parts)
    for k in (*FIELDS, "flags"):
        assert np.array_equal(getattr(whole, k), getattr(joined, k)), k
    assert np.array_equal(s1.x, st.x) and np.array_equal(s1.S, st.S)
    assert np.array_equal(s1.nis_ema, st.nis_ema) and np.array_equal(s1.n_reinit, st.n_reinit)
    # round trip through per-vehicle states
    again = SckfBatchState.stack(st.unstack())
    assert np.array_equal(again.S, st.S) and np.array_equal(again.t_ns, st.t_ns)


def test_bad_shapes() -> None:
    p = SckfParams()
    with pytest.raises(ValueError):
        sckf_run_batched(batch_init(p, 2), np.arange(3), np.zeros((3, 2)), 10.0, p)
    with pytest.raises(ValueError):
        sckf_run_batched(batch_init(p, 3), np.arange(3), np.zeros((3, 2, 2)), 10.0, p)
