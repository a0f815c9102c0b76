"""Arbiter: each rule of Sect. 4.2, precedence, fusion weights, chunked == one pass."""

from __future__ import annotations

import numpy as np
import pytest

from roadstream.kernels.arbiter import (
    FUSED, NARX_ETA, NARX_INVALID, NARX_UNCONVERGED, NARX_WARMUP, PASCKF, SOURCE_NAMES, ArbiterParams,
    arbiter_init_state, arbiter_run,
)

DT_NS = 10_000_000


def inputs(n: int = 1500, t0: int = 123_000_000_000):
    t = t0 + np.arange(n, dtype=np.int64) * DT_NS
    narx = np.full(n, 1.0)
    pasckf = np.full(n, 2.0)
    sigma = np.full(n, 0.002)
    eta = np.full(n, 0.05)
    conv = np.ones(n, bool)
    return t, narx, pasckf, sigma, eta, conv


def run(p: ArbiterParams, *cols, **kw):
    return arbiter_run(p, arbiter_init_state(), *cols, **kw)[1]


def test_narx_for_the_first_5_s() -> None:
    t, *rest = inputs()
    out = run(ArbiterParams(), t, *rest)
    assert np.all(out.source[:500] == NARX_WARMUP) and np.all(out.estimate[:500] == 1.0)
    assert np.all(out.source[500:] == PASCKF) and np.all(out.estimate[500:] == 2.0)
    assert SOURCE_NAMES[out.source[0]] == "narx_warmup"


def test_pasckf_when_eta_below_threshold_and_narx_above() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    eta[600:700] = 0.2
    eta[700] = 0.1  # not < 0.1: NARX
    out = run(ArbiterParams(), t, narx, pasckf, sigma, eta, conv)
    assert np.all(out.source[600:701] == NARX_ETA) and np.all(out.estimate[600:701] == 1.0)
    assert out.source[701] == PASCKF and out.source[599] == PASCKF
    assert np.array_equal(out.weight, (out.source == PASCKF).astype(float))


def test_narx_when_not_converged_within_10_s() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    conv[:] = False
    conv[1300:] = True  # converges at 13 s
    out = run(ArbiterParams(), t, narx, pasckf, sigma, eta, conv)
    assert np.all(out.source[500:1000] == PASCKF)  # 5-10 s: judged by eta alone
    assert np.all(out.source[1000:1300] == NARX_UNCONVERGED)
    assert np.all(out.source[1300:] == PASCKF)


def test_thresholds_are_configurable() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    eta[:] = 0.2
    conv[:] = False
    p = ArbiterParams(warmup_s=1.0, eta_threshold=0.3, converge_timeout_s=12.0)
    out = run(p, t, narx, pasckf, sigma, eta, conv)
    assert np.all(out.source[:100] == NARX_WARMUP)
    assert np.all(out.source[100:1200] == PASCKF)
    assert np.all(out.source[1200:] == NARX_UNCONVERGED)


def test_invalid_pasckf_falls_back_to_narx() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    pasckf[800] = np.nan
    eta[900] = np.nan
    out = run(ArbiterParams(), t, narx, pasckf, sigma, eta, conv)
    assert out.source[800] == NARX_INVALID and out.source[900] == NARX_INVALID
    assert np.all(np.isfinite(out.estimate))


def test_fusion_is_inverse_variance() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    out = run(ArbiterParams(mode="fusion", narx_sigma_m=0.002), t, narx, pasckf, sigma, eta, conv)
    assert np.all(out.source[500:] == FUSED)
    np.testing.assert_allclose(out.estimate[500:], 1.5)
    np.testing.assert_allclose(out.weight[500:], 0.5)
    sigma[:] = 0.001  # PASCKF 4x the inverse variance of the NARX (per-sample NARX sigma given)
    out = run(ArbiterParams(mode="fusion"), t, narx, pasckf, sigma, eta, conv, narx_sigma=np.full(t.size, 0.002))
    np.testing.assert_allclose(out.weight[500:], 0.8)
    np.testing.assert_allclose(out.estimate[500:], 0.8 * 2 + 0.2 * 1)
    assert np.all(out.source[:500] == NARX_WARMUP)


def test_fusion_needs_a_narx_sigma() -> None:
    t, *rest = inputs()
    with pytest.raises(ValueError, match="NARX sigma"):
        run(ArbiterParams(mode="fusion"), t, *rest)


def test_chunked_equals_one_pass() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    rng = np.random.default_rng(1)
    eta = rng.uniform(0, 0.2, t.size)
    conv = rng.uniform(size=t.size) > 0.3
    for p in (ArbiterParams(), ArbiterParams(mode="fusion", narx_sigma_m=0.003)):
        full = run(p, t, narx, pasckf, sigma, eta, conv)
        s = arbiter_init_state()
        parts = []
        for lo in range(0, t.size, 137):
            sl = slice(lo, lo + 137)
            s, o = arbiter_run(p, s, t[sl], narx[sl], pasckf[sl], sigma[sl], eta[sl], conv[sl])
            parts.append(o)
        np.testing.assert_array_equal(np.concatenate([o.estimate for o in parts]), full.estimate)
        np.testing.assert_array_equal(np.concatenate([o.source for o in parts]), full.source)


def test_rejects_bad_inputs() -> None:
    t, narx, pasckf, sigma, eta, conv = inputs()
    with pytest.raises(ValueError, match="integer nanoseconds"):
        run(ArbiterParams(), t.astype(float), narx, pasckf, sigma, eta, conv)
    with pytest.raises(ValueError, match="shape"):
        run(ArbiterParams(), t, narx[:-1], pasckf, sigma, eta, conv)
    with pytest.raises(ValueError, match="mode"):
        ArbiterParams(mode="vote")
