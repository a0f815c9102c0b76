"""The arbiter's one-lane fast path for small batches (kernels/arbiter_rules._fusion_one_lane) against the
general (N, A) path, bit for bit: the same rows in 1-4-row batches (fast path) and in one pass (general),
and as lane 0 of a two-lane call (general), on hostile values (NaN, inf, -0.0, class changes)."""

from __future__ import annotations

import numpy as np
import pytest

from roadstream.kernels import arbiter_rules as ar
from roadstream.kernels.arbiter import load_fusion_table
from roadstream.stages.arbiter import ArbiterStageParams

COLS = ("pasckf_elevation", "narx_elevation", "pasckf_sigma", "eta", "converged", "narx_sigma", "narx_class",
        "speed", "pasckf_sigma_acc")


def _rows(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = (np.arange(n) * 10_000_000 + 3_000_000_000).astype(np.int64)
    c = {"t_ns": t,
         "pasckf_elevation": rng.normal(0, 0.01, n), "narx_elevation": rng.normal(0, 0.01, n),
         "pasckf_sigma": np.abs(rng.normal(1e-3, 1e-4, n)), "eta": np.abs(rng.normal(0.05, 0.03, n)),
         "converged": (rng.random(n) > 0.1).astype(float), "narx_sigma": np.full(n, 2e-3),
         "narx_class": np.repeat(rng.integers(0, 8, n // 50 + 1), 50)[:n].astype(float),
         "speed": rng.uniform(3, 30, n), "pasckf_sigma_acc": np.full(n, 0.03)}
    for k in ("pasckf_elevation", "narx_elevation", "pasckf_sigma", "eta", "narx_class", "speed"):
        bad = rng.random(n)
        c[k][bad < 0.02] = np.nan
        c[k][(bad >= 0.02) & (bad < 0.025)] = np.inf
        c[k][(bad >= 0.025) & (bad < 0.03)] = -np.inf
        c[k][(bad >= 0.03) & (bad < 0.04)] = -0.0
    c["narx_class"][rng.random(n) < 0.01] = 9.5  # clipped to H
    c["speed"][rng.random(n) < 0.01] = -3.0
    return c


def _setup(settle_s: float = 10.0) -> ar.ArbiterSetup:
    p = ArbiterStageParams(mode="fusion", settle_s=settle_s, warmup_s=2.0, converge_timeout_s=4.0)
    return ar.arbiter_setup(p, load_fusion_table(None))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _run_chunks(setup: ar.ArbiterSetup, c: dict[str, np.ndarray], sizes: list[int]):
    state, outs, pos = ar.arbiter_lanes_init(1), [], 0
    n = c["t_ns"].size
    k = 0
    while pos < n:
        m = min(sizes[k % len(sizes)], n - pos)
        state, o = ar.arbiter_step(setup, state, {key: v[pos:pos + m, None] for key, v in c.items()},
                                   np.array([m], np.int64))
        outs.append(o)
        pos, k = pos + m, k + 1
    return state, {key: np.concatenate([o[key] for o in outs]) for key in ar.ARBITER_OUT}


@pytest.mark.parametrize("settle_s", [10.0, 0.0])
@pytest.mark.parametrize("sizes", [[1], [2], [1, 3, 4, 2]])
def test_small_batches_equal_one_pass(settle_s: float, sizes: list[int]) -> None:
    setup = _setup(settle_s)
    c = _rows(3000, 1)
    s_one, o_one = _run_chunks(setup, c, [3000])  # the general path
    s_small, o_small = _run_chunks(setup, c, sizes)  # the fast path
    for k in ar.ARBITER_OUT:
        assert _same(o_one[k], o_small[k]), k
    for f in ar.ArbiterLanes.__dataclass_fields__:
        assert _same(getattr(s_one, f), getattr(s_small, f)), f


def test_fast_path_equals_two_lane_call() -> None:
    setup = _setup()
    c = _rows(400, 2)
    other = _rows(400, 3)
    two = {k: np.stack([c[k], other[k]], axis=1) for k in c}
    s2, o2 = ar.arbiter_step(setup, ar.arbiter_lanes_init(2), two, np.array([400, 400], np.int64))
    s1, o1 = _run_chunks(setup, c, [2])
    for k in ar.ARBITER_OUT:
        assert _same(o2[k][:, :1], o1[k]), k
    assert _same(s2.blend_zi[:1], s1.blend_zi) and _same(s2.d_prev[:1], s1.d_prev)
    assert _same(s2.since_ns[:1], s1.since_ns) and _same(s2.last_class[:1], s1.last_class)


def test_fast_path_leaves_state_alone() -> None:
    setup = _setup()
    c = _rows(60, 4)
    state, _ = _run_chunks(setup, c, [60])
    before = {f: np.array(getattr(state, f), copy=True) for f in ar.ArbiterLanes.__dataclass_fields__}
    new, _ = ar.arbiter_step(setup, state, {k: v[:2, None] for k, v in c.items()}, np.array([2], np.int64))
    assert new is not state
    for f, v in before.items():
        assert _same(getattr(state, f), v), f
