"""Online identification off the tick and once per window: the memo gives a second caller (stage) the first
one's result without identifying again; with ``apply_delay_s`` the run is computed on the background worker
and applied n_delay samples later, at the same sample whatever the chunking, the thread timing or a resume
from a snapshot (where the kernel computes it itself); delay 0 is the synchronous kernel."""

from __future__ import annotations

import pickle
import threading
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

import roadstream.kernels.online_id as oid
from roadstream.kernels.online_id import OnlineIdParams, identify_memo, memo_clear, online_id_init, online_id_step
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate

P0 = OnlineIdParams(first_s=15.0, window_s=25.0, every_s=25.0)  # runs at 15 s and 40 s of a 50 s drive
PD = replace(P0, apply_delay_s=2.5)


@cache
def drive() -> tuple[np.ndarray, VehicleParams]:
    car = VehicleParams().scaled(ms=1.2)
    d = simulate(custom_scenario("C:520", 36.0, 0.03), seed=4, duration_s=50.0, truth_vehicle=car)
    return np.stack([d.suspension["acc_sprung"], d.suspension["acc_unsprung"]], axis=1), VehicleParams()


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Counts the identify calls (and the thread each ran on); the memo starts empty."""
    memo_clear()
    seen: list[str] = []
    real = oid.identify

    def counting(*args, **kwargs):
        seen.append(threading.current_thread().name)
        return real(*args, **kwargs)

    monkeypatch.setattr(oid, "identify", counting)
    yield seen
    memo_clear()


def run(params: OnlineIdParams, acc: np.ndarray, nominal: VehicleParams, cuts: list[int], state=None, start: int = 0):
    st = online_id_init(params) if state is None else state
    events = []
    bounds = [start, *cuts, acc.shape[0]]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        st, ev = online_id_step(params, st, acc[a:b, 0], acc[a:b, 1], nominal)
        events += [(a + off, res, ok) for off, res, ok in ev]
    return st, events


def coefs(events) -> list:
    return [(at, ok, None if res is None else res.coefficients) for at, res, ok in events]


def test_two_callers_of_one_window_identify_once(calls: list[str]) -> None:
    acc, nominal = drive()
    w = acc[:3000]
    a = identify_memo(w, 100.0, nominal, None, 40.0)
    b = identify_memo(w.copy(), 100.0, nominal, None, 40.0)  # equal bytes, another buffer
    assert len(calls) == 1 and b is a
    c = identify_memo(w, 100.0, nominal, 0.03, 40.0)  # other settings: identified again
    assert len(calls) == 2 and c is not a and c.sensors["sigma_used"] == 0.03
    w2 = w.copy()
    w2[1234, 0] += 1e-9  # one sample differs: another window
    identify_memo(w2, 100.0, nominal, None, 40.0)
    assert len(calls) == 3


def test_two_stages_on_the_same_data_share_each_run(calls: list[str]) -> None:
    acc, nominal = drive()
    st1, ev1 = run(P0, acc, nominal, [])
    n1 = len(calls)
    assert n1 == st1.runs == 2
    st2, ev2 = run(P0, acc, nominal, [1, 777, 2999, 3001, 4000])  # the second stage, batched otherwise
    assert len(calls) == n1  # no identification of its own
    assert [(a, ok) for a, _r, ok in ev2] == [(a, ok) for a, _r, ok in ev1]
    assert all(r2 is r1 for (_a, r1, _o), (_b, r2, _p) in zip(ev1, ev2, strict=True))


def test_delay_zero_is_the_synchronous_kernel_and_a_delay_shifts_it(calls: list[str]) -> None:
    acc, nominal = drive()
    _, ev0 = run(P0, acc, nominal, [])
    assert [a for a, _r, _o in ev0] == [P0.n_first, P0.n_first + P0.n_every]
    assert all(t == threading.current_thread().name for t in calls)  # delay 0: in the caller, as before
    memo_clear()
    calls.clear()
    st, evd = run(PD, acc, nominal, [])
    # the same windows, so the same results, each applied n_delay samples after it fell due
    assert coefs(evd) == [(a + PD.n_delay, ok, c) for a, ok, c in coefs(ev0)]
    assert st.runs == 2 and st.pending == ()
    assert len(calls) == 2 and all(t == "roadstream-online-id" for t in calls)  # on the background worker


def test_delayed_runs_are_chunk_and_resume_invariant(calls: list[str]) -> None:
    acc, nominal = drive()
    st_one, ev_one = run(PD, acc, nominal, [])
    st_many, ev_many = run(PD, acc, nominal, [1, 1499, 1500, 1501, 1620, 1749, 1750, 3999, 4001, 4249, 4251])
    assert coefs(ev_many) == coefs(ev_one)
    for cut in (1500, 1600, 4100):  # a run in flight at the snapshot: the resumed kernel computes it itself
        head_state, ev_head = run(PD, acc[:cut], nominal, [])
        assert len(head_state.pending) == 1
        memo_clear()  # a fresh process: no memo, no worker result
        before = len(calls)
        resumed = pickle.loads(pickle.dumps(head_state))
        st, ev_tail = run(PD, acc, nominal, [], state=resumed, start=cut)
        assert coefs(ev_head + ev_tail) == coefs(ev_one)
        assert st.current.coefficients == st_one.current.coefficients and st.runs == st_one.runs
        assert len(calls) > before  # identified again after the resume (the result is the same)


def test_a_window_that_cannot_be_identified_is_skipped_after_the_delay(calls: list[str]) -> None:
    acc, nominal = drive()
    bad = acc.copy()
    bad[::50, 1] = 1e300  # finite, but the FFT overflows: the fit fails on the worker
    with np.errstate(all="ignore"):
        st0, ev0 = run(replace(P0, every_s=0.0), bad[:2000], nominal, [])
        std, evd = run(replace(PD, every_s=0.0), bad[:2000], nominal, [])
    assert [(a, r, ok) for a, r, ok in ev0] == [(P0.n_first, None, False)]
    assert [(a, r, ok) for a, r, ok in evd] == [(P0.n_first + PD.n_delay, None, False)]
    assert st0.skipped == std.skipped == 1 and std.next_at == -1 and std.pending == ()


def test_apply_delay_is_validated() -> None:
    with pytest.raises(ValueError, match="apply_delay_s"):
        OnlineIdParams(apply_delay_s=-1.0)
    assert OnlineIdParams(apply_delay_s=2.5).n_delay == 250


def test_narx_pasckf_and_smoother_identify_each_window_once(calls: list[str], tmp_path) -> None:
    import yaml
    from graph_helpers import run_stage

    from roadstream.core.batch import Batch
    from roadstream.core.stage import StageContext
    from roadstream.stages.narx import Narx
    from roadstream.stages.pasckf import Pasckf
    from roadstream.stages.smoother import Smoother

    acc, _ = drive()
    vp = tmp_path / "vehicle.yaml"
    vp.write_text(yaml.safe_dump(VehicleParams().to_dict()))
    n = 4500
    b = Batch(np.arange(n, dtype=np.int64) * 10_000_000, {"acc_sprung": acc[:n, 0], "acc_unsprung": acc[:n, 1],
                                                          "speed": np.full(n, 10.0), "gap": np.zeros(n)})
    ident = {"identify_s": 15.0, "identify_every_s": 25.0, "identify_window_s": 25.0}

    def stage(cls, **params):
        st = cls({**ident, **params}, context=StageContext(stage_id=cls.__name__.lower(), vehicle_params_path=vp))
        st.open()
        return st

    narx = stage(Narx, identify_apply_delay_s=2.0)
    out = run_stage(narx, b, [1000, 1000, 2500])
    pasckf = stage(Pasckf, identify_apply_delay_s=2.0)
    res = run_stage(pasckf, out, [700, 3800])
    smoother = stage(Smoother, lag_s=3.0, block_s=2.0)  # its one fit: the first 15 s, pasckf's first window
    run_stage(smoother, b)
    assert narx.online.runs == pasckf.online.runs == 2  # at 15 s and 40 s
    assert len(calls) == 2  # one identification per window, for all three stages
    assert pasckf.identified is narx.online.current and smoother.identified is not None
    sync = stage(Pasckf, identify_apply_delay_s=0.0)
    res0 = run_stage(sync, out)
    assert len(calls) == 2 and sync.identified is pasckf.identified
    ev, ev0 = np.flatnonzero(res["id_event"] > 0), np.flatnonzero(res0["id_event"] > 0)
    assert ev0.size >= 1 and ev.tolist() == (ev0 + 200).tolist()  # taken into use 2 s after it fell due
    k = int(ev0[0])
    np.testing.assert_array_equal(res["pasckf_elevation"][:k], res0["pasckf_elevation"][:k])


def test_pasckf_resumed_with_a_run_in_flight_continues_bit_identically(calls: list[str], tmp_path) -> None:
    import yaml
    from graph_helpers import run_stage

    from roadstream.core.batch import Batch
    from roadstream.core.stage import StageContext
    from roadstream.stages.pasckf import Pasckf

    acc, _ = drive()
    vp = tmp_path / "vehicle.yaml"
    vp.write_text(yaml.safe_dump(VehicleParams().to_dict()))
    n = 2600
    b = Batch(np.arange(n, dtype=np.int64) * 10_000_000, {"acc_sprung": acc[:n, 0], "acc_unsprung": acc[:n, 1],
                                                          "speed": np.full(n, 10.0), "gap": np.zeros(n)})
    params = {"identify_s": 12.0, "identify_apply_delay_s": 3.0, "class_source": "fixed"}

    def stage(state=None):
        st = Pasckf(params, resume_state=state, context=StageContext(stage_id="pasckf", vehicle_params_path=vp))
        st.open()
        return st

    one = run_stage(stage(), b)
    assert np.flatnonzero(one["id_event"] > 0).tolist() == [1499]  # due at 1200, in use from 1500 (row 1499: the
    first = stage()  # sensors' one-sample delay)
    head = first.process({"in": b.slice(0, 1350)}).get("out")
    snap = first.snapshot()
    assert first.online.pending and first.online.pending[0][0] == 1500
    memo_clear()  # as in a fresh process
    rest = run_stage(stage(snap), b.slice(1350, n))
    for col in ("pasckf_elevation", "id_event", "id_cs_l_ms", "id_kt_mu"):
        np.testing.assert_array_equal(Batch.concat([head, rest])[col], one[col])
