from __future__ import annotations

import pickle

import numpy as np
import pytest

from roadstream.core.batch import Batch
from roadstream.core.errors import ParamError, StageError, StateError
from roadstream.core.stage import Stage, StageContext, StageSnapshot
from roadstream.testing.stages import Collect, CounterSource, FailAfter, Gain, Iir, Merge, RunningSum


def batch(n: int = 5, start: int = 0) -> Batch:
    i = np.arange(start, start + n)
    return Batch(i * 10_000_000, {"x": i.astype(float)})


def test_process_counts_and_returns_ports():
    g = Gain({"gain": 3.0})
    out = g.process({"in": batch()})
    assert list(out) == ["out"] and out["out"]["x"].tolist() == [0, 3, 6, 9, 12]
    assert g.counters.samples_in == 5 and g.counters.samples_out == 5 and g.counters.batches_in == 1


def test_inputs_become_read_only_so_a_mutating_stage_fails_naming_itself():
    class Mutator(Stage):
        """Writes into its input (forbidden)."""

        def _process_batch(self, b):
            b["x"][0] = 99.0
            return b

    b = batch()
    with pytest.raises(StageError, match=r"stage 'bad'.*process failed.*read-only") as info:
        Mutator(context=StageContext(stage_id="bad")).process({"in": b})
    assert info.value.stage_id == "bad"
    assert b["x"][0] == 0.0


def test_unknown_input_port_and_unknown_output_port_are_errors():
    with pytest.raises(StageError, match=r"no input port 'nope'"):
        Gain().process({"nope": batch()})

    class BadOut(Stage):
        """Returns an undeclared port."""

        def _process(self, inputs):
            return {"other": inputs["in"]}

    with pytest.raises(StageError, match=r"unknown output port 'other'"):
        BadOut().process({"in": batch()})


def test_close_is_safe_twice_and_blocks_later_use():
    closes = []

    class Res(Gain):
        def _close(self):
            closes.append(1)

    s = Res()
    s.open()
    s.close()
    s.close()
    assert closes == [1]
    with pytest.raises(StageError, match="after close"):
        s.process({"in": batch()})


def test_snapshot_resume_and_incompatible_state():
    a = Iir({"alpha": 0.3})
    a.process({"in": batch(10)})
    snap = pickle.loads(pickle.dumps(a.snapshot()))
    assert isinstance(snap, StageSnapshot) and snap.kind == "Iir" and snap.version == 1
    b = Iir({"alpha": 0.3}, resume_state=snap)
    assert b.process({"in": batch(5, 10)})["out"].equals(a.process({"in": batch(5, 10)})["out"])
    with pytest.raises(StateError, match=r"cannot resume from state 'Iir' v1; RunningSum resumes 'RunningSum'"):
        RunningSum(resume_state=snap)


def test_params_from_mapping_are_validated():
    with pytest.raises(ParamError, match=r"param 'alpha' = 1.5 is above max 1.0"):
        Iir({"alpha": 1.5})


def test_source_poll_end_of_stream_and_context_batch_size():
    from roadstream.core.clock import FastClock, RealtimeClock

    fast = CounterSource({"n": 2500}, context=StageContext(clock=FastClock(), batch_replay_samples=1000))
    assert len(fast.poll()["out"]) == 1000
    live = CounterSource({"n": 2500}, context=StageContext(clock=RealtimeClock(), batch_live_ms=10))
    assert len(live.poll()["out"]) == 1  # 10 ms at 100 Hz
    src = CounterSource({"n": 3, "batch": 2})
    assert src.poll()["out"]["x"].tolist() == [0.0, 1.0]
    assert src.poll()["out"]["x"].tolist() == [2.0]
    assert src.poll() is None


def test_merge_buffers_until_both_sides_arrive():
    m = Merge()
    assert m.process({"a": batch(3)}) == {}
    out = m.process({"b": batch(2)})
    assert out["out"]["x"].tolist() == [0.0, 2.0]
    snap = m.snapshot()
    m.process({"b": batch(5)})
    assert len(snap.state.a) == 1  # the snapshot did not follow the live buffer


def test_errors_wrap_with_plugin_name():
    f = FailAfter({"fail_on": 2.0}, context=StageContext(stage_id="f1", plugin="testing.fail"))
    with pytest.raises(StageError, match=r"stage 'f1' \(testing.fail\): process failed: RuntimeError: boom"):
        f.process({"in": batch()})
    assert f.counters.errors == 1


def test_sink_returns_nothing():
    c = Collect()
    assert c.process({"in": batch()}) == {}
    assert c.flush() == {}
    assert c.flushed and len(c.result()) == 5
