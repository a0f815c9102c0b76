"""Arbiter: each rule of Sect. 4.2, precedence, fusion weights, chunked == one pass."""

from __future__ import annotations

import numpy as np
import pytest

from roadstream.kernels.arbiter import (
    FUSED,
    NARX_ETA,
    NARX_INVALID,
    NARX_UNCONVERGED,
    NARX_WARMUP,
    PASCKF,
    SOURCE_NAMES,
    ArbiterParams,
    arbiter_init_state,
    arbiter_run,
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


def test_increment_blend_equals_level_blend_while_w_holds_and_has_no_step() -> None:
    from scipy.signal import butter, sosfilt, sosfilt_zi

    from roadstream.kernels.arbiter import increment_blend, increment_blend_sos

    rng = np.random.default_rng(3)
    n = 6000
    d = np.cumsum(rng.normal(0, 1e-3, n)) + 0.02 * np.sin(np.arange(n) / 300.0)
    sos = increment_blend_sos(0.1)
    assert sos.shape == (1, 6)
    hp = butter(2, 0.1, btype="highpass", fs=100.0, output="sos")
    ref, _ = sosfilt(hp, d, zi=sosfilt_zi(hp) * d[0])  # level blend, started in the steady state of d
    y, _, _ = increment_blend(sos, np.full(n, 0.6), d, float("nan"), None)
    np.testing.assert_allclose(y, 0.6 * ref, atol=1e-12)
    # a step of w moves nothing at once (the level blend jumps by dw HP(d))
    w = np.where(np.arange(n) < 3000, 0.6, 0.0)
    y, _, _ = increment_blend(sos, w, d, float("nan"), None)
    assert abs(y[3000] - y[2999]) < 0.01 * abs(0.6 * ref[2999])
    # chunked == one pass, gaps (NaN) restart at the new level
    d[1000:1010] = np.nan
    d[1010:] += 0.05
    one, dp1, z1 = increment_blend(sos, w, d, float("nan"), None)
    assert np.all(np.isfinite(one)) and abs(one[1010] - one[1009]) < 1e-3  # not the 0.6 x 0.05 m jump
    parts, dp, z = [], float("nan"), None
    for a, b in ((0, 7), (7, 1005), (1005, 4321), (4321, n)):
        yy, dp, z = increment_blend(sos, w[a:b], d[a:b], dp, z)
        parts.append(yy)
    np.testing.assert_array_equal(np.concatenate(parts), one)
    assert (dp == dp1 or (np.isnan(dp) and np.isnan(dp1))) and np.array_equal(z, z1)
    # lanes: blend_increments over (N, lanes) with counts equals each lane alone
    from roadstream.kernels.arbiter import blend_increments

    dl = np.stack([d[:500], d[500:1000], d[1000:1500]], axis=1)
    counts = np.array([500, 320, 0])
    dl[320:, 1] = np.nan
    inc, prev = blend_increments(dl, np.array([0.0, np.nan, 7.0]), counts)
    for lane, p0 in enumerate((0.0, np.nan, 7.0)):
        ref_inc, ref_prev = blend_increments(dl[:counts[lane], lane], p0)
        np.testing.assert_array_equal(inc[:counts[lane], lane], ref_inc)
        assert prev[lane] == ref_prev or (np.isnan(prev[lane]) and np.isnan(ref_prev))


def test_fusion_lookup_paths_agree() -> None:
    import json
    from importlib import resources

    from roadstream.kernels.arbiter import FusionTable

    fusion_json = (resources.files("roadstream") / "models" / "fusion_v2.json").read_text()
    table = FusionTable.from_json(json.loads(fusion_json), "v2")
    rng = np.random.default_rng(9)
    n = 400
    ci = rng.integers(0, 8, n)
    v = rng.uniform(-2, 30, n)
    v[::17] = np.nan
    noise = rng.choice([0.001, 0.01, 0.03, 0.2, np.nan, 0.0, -1.0], n)
    w, s = table.lookup(ci, v, noise)  # mixed: the vectorised path
    one = [table.lookup(ci[i:i + 1], v[i:i + 1], noise[i:i + 1]) for i in range(n)]  # one row each: the fast path
    np.testing.assert_array_equal(w, np.concatenate([a for a, _b in one]))
    np.testing.assert_array_equal(s, np.concatenate([b for _a, b in one]))
    w2, _ = table.lookup(ci, v, np.full(n, 0.03))  # one noise, many classes
    np.testing.assert_array_equal(w2, np.concatenate([table.lookup(ci[i:i + 1], v[i:i + 1], np.array([0.03]))[0]
                                                      for i in range(n)]))
