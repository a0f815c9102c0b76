"""The estimator chain's lane-first step functions: lanes == a loop over single lanes, whatever the counts per
lane and the chunking (hypothesis), for row alignment, the input high-pass, the arbiter (paper and fusion
mode: clock, source/sigma/precedence rules, paper high-pass, fusion blend) and the road-class fit."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roadstream.kernels.align import delay_column, delay_estimate, flush_column, held_init
from roadstream.kernels.arbiter import FUSED, NARX_WARMUP, PASCKF, load_fusion_table
from roadstream.kernels.arbiter_rules import (
    ArbiterLanes,
    arbiter_lanes_init,
    arbiter_lanes_take,
    arbiter_setup,
    arbiter_step,
)
from roadstream.kernels.input_hp import input_highpass_init, input_highpass_step, input_sos
from roadstream.kernels.road_class import (
    RoadClassLanes,
    RoadClassParams,
    road_class_init_state,
    road_class_lanes,
    road_class_lanes_init,
    road_class_run,
)
from roadstream.stages.arbiter import ArbiterStageParams

PAD = 1e6  # padding rows hold garbage: it must never reach a lane's rows
Step = Callable[[Any, dict[str, np.ndarray], np.ndarray], tuple[Any, dict[str, np.ndarray], np.ndarray]]


def schedules(max_lanes: int = 4, max_steps: int = 8, max_rows: int = 30) -> st.SearchStrategy:
    """counts (steps, lanes): rows each lane gets per step (0: none)."""
    return st.integers(1, max_lanes).flatmap(lambda a: st.lists(
        st.lists(st.integers(0, max_rows), min_size=a, max_size=a), min_size=1, max_size=max_steps)
    ).map(np.array)


def drive(step: Step, state: Any, streams: dict[str, np.ndarray],
          sched: np.ndarray) -> dict[str, list[np.ndarray]]:
    """Feed lane a the next sched[k, a] rows of streams[name][:, a] at step k; collect the rows out."""
    steps, A = sched.shape
    pos = np.zeros(A, np.int64)
    got: dict[str, list[list[np.ndarray]]] = {}
    for k in range(steps):
        cnt = sched[k]
        N = int(cnt.max())
        tab = {}
        for name, s in streams.items():
            t = np.full((N, A, *s.shape[2:]), PAD, s.dtype)
            for a in range(A):
                t[:cnt[a], a] = s[pos[a]:pos[a] + cnt[a], a]
            tab[name] = t
        state, out, n_out = step(state, tab, cnt)
        for name, v in out.items():
            lanes = got.setdefault(name, [[] for _ in range(A)])
            for a in range(A):
                lanes[a].append(v[:n_out[a], a])
        pos += cnt
    return {k: [np.concatenate(v) for v in lanes] for k, lanes in got.items()}


def assert_lanes_equal_single(make_state: Callable[[int], Any], step: Step, streams: dict[str, np.ndarray],
                              sched: np.ndarray) -> dict[str, list[np.ndarray]]:
    together = drive(step, make_state(sched.shape[1]), streams, sched)
    for a in range(sched.shape[1]):
        alone = drive(step, make_state(1), {k: v[:, a:a + 1] for k, v in streams.items()}, sched[:, a:a + 1])
        for name in together:
            np.testing.assert_array_equal(together[name][a], alone[name][0], err_msg=f"{name} lane {a}")
    return together


# ---- row alignment -----------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(schedules(), st.integers(0, 3), st.integers(0, 2**31))
def test_align_lanes_equal_single_and_rows_come_out_once(sched: np.ndarray, delay: int, seed: int) -> None:
    A = sched.shape[1]
    total = sched.sum(axis=0)
    L = int(total.max()) + 1
    x = np.random.default_rng(seed).normal(size=(L, A, 2))
    e = np.arange(L, dtype=float)[:, None] * np.ones(A)  # the estimate of stream row k - delay is k

    def step(s: tuple[np.ndarray, np.ndarray], tab: dict[str, np.ndarray], cnt: np.ndarray) -> Any:
        held, nh = s
        y, n_out, held2, nh2 = delay_column(held, nh, tab["x"], cnt, delay)
        return (held2, nh2), {"x": y, "e": delay_estimate(tab["e"], nh, cnt, delay)}, n_out

    def init(a: int) -> tuple[np.ndarray, np.ndarray]:
        return held_init(a, delay, (2,), float), np.zeros(a, np.int64)

    got = assert_lanes_equal_single(init, step, {"x": x, "e": e}, sched)
    # and what comes out is the stream in order, with the estimate made `delay` rows later
    state = init(A)
    drive(step, state, {"x": x, "e": e}, sched)  # (state is not modified by the pure kernel)
    assert np.array_equal(state[1], np.zeros(A, np.int64))
    for a in range(A):
        n = max(int(total[a]) - delay, 0)
        np.testing.assert_array_equal(got["x"][a], x[:n, a])
        np.testing.assert_array_equal(got["e"][a], np.arange(n, dtype=float) + delay)


def test_flush_returns_the_held_rows() -> None:
    held, nh = held_init(2, 3, (), float), np.zeros(2, np.int64)
    x = np.arange(10.0)[:, None] * np.array([1.0, -1.0])
    _, _, held, nh = delay_column(held, nh, x, np.array([10, 2]), 3)
    f = flush_column(held, nh)
    assert nh.tolist() == [3, 2]
    np.testing.assert_array_equal(f[:3, 0], [7.0, 8.0, 9.0])
    np.testing.assert_array_equal(f[:2, 1], [0.0, -1.0])


# ---- input high-pass ---------------------------------------------------------------------------------
@settings(max_examples=30, deadline=None)
@given(schedules(), st.integers(0, 2**31))
def test_input_highpass_lanes_equal_single(sched: np.ndarray, seed: int) -> None:
    A = sched.shape[1]
    L = int(sched.sum(axis=0).max()) + 1
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(L, A, 2))
    z[rng.random((L, A, 2)) < 0.05] = np.nan
    sos = input_sos("highpass", 0.02)

    def step(zi: np.ndarray, tab: dict[str, np.ndarray], cnt: np.ndarray) -> Any:
        zf, zi2 = input_highpass_step(sos, zi, tab["z"], cnt)
        return zi2, {"z": zf}, cnt

    got = assert_lanes_equal_single(lambda a: input_highpass_init(sos, a), step, {"z": z}, sched)
    for a in range(A):  # NaN in, NaN out; the rest filtered
        n = int(sched[:, a].sum())
        assert np.array_equal(np.isnan(got["z"][a]), np.isnan(z[:n, a]))


# ---- arbiter -----------------------------------------------------------------------------------------
def arbiter_streams(seed: int, L: int, A: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = (rng.integers(0, 10**9, A)[None, :] + np.arange(L)[:, None] * 10_000_000).astype(np.int64)
    road = 0.01 * np.sin(np.arange(L) / 30.0)[:, None] * np.ones(A)
    zp = road + 2.0 + np.cumsum(rng.normal(0, 2e-4, (L, A)), axis=0)
    zp[rng.random((L, A)) < 0.05] = np.nan
    zn = road * 0.95
    zn[rng.random((L, A)) < 0.02] = np.nan
    eta = np.abs(rng.normal(0.09, 0.05, (L, A)))
    cls = np.where(rng.random((L, A)) < 0.995, 2.0, 3.0)
    cls = np.maximum.accumulate(cls, axis=0)  # a class change somewhere
    return {"t_ns": t, "narx_elevation": zn, "narx_sigma": np.full((L, A), 2e-3), "narx_class": cls,
            "pasckf_elevation": zp, "pasckf_sigma": np.full((L, A), 1e-3), "eta": eta,
            "converged": (rng.random((L, A)) < 0.9).astype(float), "speed": rng.uniform(5, 25, (L, A)),
            "pasckf_sigma_acc": np.full((L, A), 0.01)}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(schedules(max_rows=120), st.sampled_from(["paper", "fusion"]), st.integers(0, 2**31))
def test_arbiter_lanes_equal_single(sched: np.ndarray, mode: str, seed: int) -> None:
    p = ArbiterStageParams(mode=mode, warmup_s=0.5, converge_timeout_s=1.0, settle_s=0.5)
    setup = arbiter_setup(p, load_fusion_table() if mode == "fusion" else None)
    A = sched.shape[1]
    streams = arbiter_streams(seed, int(sched.sum(axis=0).max()) + 1, A)

    def step(s: ArbiterLanes, tab: dict[str, np.ndarray], cnt: np.ndarray) -> Any:
        s2, out = arbiter_step(setup, s, tab, cnt)
        return s2, out, cnt

    got = assert_lanes_equal_single(arbiter_lanes_init, step, streams, sched)
    codes = np.concatenate(got["source_reason"])
    assert np.all(np.isin(codes, [NARX_WARMUP, PASCKF, 2, 3, 4, FUSED]))


def test_arbiter_step_does_not_modify_its_state_and_takes_lanes() -> None:
    setup = arbiter_setup(ArbiterStageParams(mode="paper", warmup_s=0.1), None)
    s0 = arbiter_lanes_init(3)
    copy = arbiter_lanes_take(s0, np.arange(3))
    tab = arbiter_streams(1, 50, 3)
    s1, out = arbiter_step(setup, s0, tab, np.array([50, 20, 0]))
    for f in ArbiterLanes.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(s0, f), getattr(copy, f), err_msg=f)
    assert s1.t0_ns[2] == -1 and s1.t0_ns[0] == tab["t_ns"][0, 0]
    assert bool(s1.hp_started[0]) and not bool(s1.hp_started[2])
    assert (out["source_reason"][:10, 0] == NARX_WARMUP).all()  # 0.1 s warm-up


# ---- road class --------------------------------------------------------------------------------------
RCP = RoadClassParams(window_s=1.0, update_every=25, band=(0.5, 5.0), dx=0.05, segment_m=4.0,
                      min_distance_m=4.0, hysteresis=0.0)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(schedules(max_lanes=3, max_steps=10, max_rows=60), st.integers(0, 2**31))
def test_road_class_lanes_equal_single_and_the_stage_kernel(sched: np.ndarray, seed: int) -> None:
    A = sched.shape[1]
    L = int(sched.sum(axis=0).max()) + 1
    rng = np.random.default_rng(seed)
    amp = np.exp(rng.uniform(-9, -3, (1, A))) * np.exp(np.cumsum(rng.normal(0, 0.05, (L, A)), axis=0))
    y = np.cumsum(rng.normal(size=(L, A)), axis=0) * amp * 0.05
    v = rng.uniform(8.0, 20.0, (L, A))
    phase = rng.integers(0, RCP.update_every, A)

    def init(ph: np.ndarray) -> RoadClassLanes:
        s = road_class_lanes_init(RCP, ph.size, RCP.window_samples + 60)
        return RoadClassLanes(s.y, s.ds, s.n, s.class_index, s.gd_fit, ph.astype(np.int64))

    def step(s: RoadClassLanes, tab: dict[str, np.ndarray], cnt: np.ndarray) -> Any:
        s2, cls, _ = road_class_lanes(RCP, s, tab["y"], tab["v"], cnt)
        return s2, {"cls": cls}, cnt

    together = drive(step, init(phase), {"y": y, "v": v}, sched)
    for a in range(A):
        alone = drive(step, init(phase[a:a + 1]), {"y": y[:, a:a + 1], "v": v[:, a:a + 1]}, sched[:, a:a + 1])
        np.testing.assert_array_equal(together["cls"][a], alone["cls"][0], err_msg=f"lane {a}")

    def step_inplace(s: RoadClassLanes, tab: dict[str, np.ndarray], cnt: np.ndarray) -> Any:
        s2, cls, _ = road_class_lanes(RCP, s, tab["y"], tab["v"], cnt, inplace=True)
        return s2, {"cls": cls}, cnt

    inplace = drive(step_inplace, init(phase), {"y": y, "v": v}, sched)
    for a in range(A):
        np.testing.assert_array_equal(inplace["cls"][a], together["cls"][a], err_msg=f"inplace lane {a}")
        pa = RoadClassParams(**{**RCP.__dict__, "phase": int(phase[a])})
        n = int(sched[:, a].sum())
        # the stage's 1-D kernel (road_class_run) on the same rows, one pass: the same classes
        _, ref = road_class_run(pa, road_class_init_state(pa), y[:n, a], v[:n, a])
        held = np.where(ref.class_index >= 0, ref.class_index, 2)
        np.testing.assert_array_equal(together["cls"][a], held, err_msg=f"lane {a}")
