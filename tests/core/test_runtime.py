from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from core_helpers import chain, plan_of

from roadstream.core.batch import Batch
from roadstream.core.clock import Clock, RealtimeClock
from roadstream.core.graph import InputSpec
from roadstream.core.runtime import Edge, Runtime


class LateClock(Clock):
    """A realtime clock that is always far behind: every batch is due, sources catch up."""

    realtime = True

    def now_ns(self) -> int:
        return 10**18

    def due(self, t_ns: int) -> bool:
        return True


def sink_x(rt: Runtime, sid: str = "sink", col: str = "x") -> np.ndarray:
    return rt.stage(sid).result()[col]


def test_chain_runs_to_end_of_stream_in_order():
    rt = Runtime(plan_of(chain(n=1000, batch=7)))
    s = rt.run()
    assert s.ok and s.reason == "end_of_stream"
    out = rt.stage("sink").result()
    assert np.array_equal(out["sum"], np.cumsum(np.arange(1000.0)))
    assert np.array_equal(out.t_ns, np.arange(1000) * 10_000_000)
    assert s.stages["src"]["samples_out"] == 1000 and s.stages["sink"]["samples_in"] == 1000
    assert s.drops == 0 and rt.stage("sink").flushed and rt.stage("sink").closed


def test_fan_out_and_fan_in():
    g = {"version": 1, "clock": "fast", "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": 300, "batch": 13}},
        {"id": "g2", "plugin": "testing.gain", "params": {"gain": 2}, "inputs": {"in": "src.out"}},
        {"id": "g3", "plugin": "testing.gain", "params": {"gain": 3}, "inputs": {"in": "src.out"}},
        {"id": "m", "plugin": "testing.merge", "inputs": {"a": "g2.out", "b": "g3.out"}},
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "m.out"}},
        {"id": "raw", "plugin": "testing.collect", "inputs": {"in": "src.out"}},
    ]}
    rt = Runtime(plan_of(g))
    assert rt.run().ok
    assert np.array_equal(sink_x(rt), 5 * np.arange(300.0))
    assert np.array_equal(sink_x(rt, "raw"), np.arange(300.0))


def test_edge_policies():
    e = Edge(InputSpec("in", "a", "out", queue_size=2, policy="block"), "b")
    e.push(Batch(np.array([0]), {}))
    assert not e.blocks()
    e.push(Batch(np.array([1]), {}))
    assert e.blocks() and e.dropped_batches == 0
    d = Edge(InputSpec("in", "a", "out", queue_size=2, policy="drop_oldest"), "b")
    for i in range(5):
        d.push(Batch(np.array([i, i]), {}))
    assert not d.blocks() and d.dropped_batches == 3 and d.dropped_samples == 6
    assert [int(b.t_ns[0]) for b in d.queue] == [3, 4]


@pytest.mark.parametrize("policy", ["block", "drop_oldest"])
def test_late_realtime_source_block_holds_back_drop_oldest_sheds(policy):
    g = chain(n=2000, batch=10, clock="realtime")
    g["stages"][1]["inputs"] = {"in": {"from": "src.out", "queue_size": 4, "policy": policy}}
    rt = Runtime(plan_of(g), clock=LateClock())
    s = rt.run()
    got = rt.stage("sink").result().t_ns
    assert np.all(np.diff(got) > 0)  # never reordered, never duplicated
    if policy == "block":
        assert s.drops == 0 and len(got) == 2000
    else:
        assert s.drops > 0 and len(got) + s.drops == 2000
        assert s.stages["mid"]["drops"] == s.drops


def test_realtime_pacing_uses_the_clock():
    g = chain(n=30, batch=0, clock="realtime")  # 10 ms live batches of 1 sample at 100 Hz
    t0 = time.monotonic()
    rt = Runtime(plan_of(g), clock=RealtimeClock(speed=2.0))
    assert rt.run().ok
    wall = time.monotonic() - t0
    assert 0.12 <= wall < 1.5  # 29 sample periods of 10 ms at 2x speed = 0.145 s
    assert len(rt.stage("sink").result()) == 30


def test_duration_cuts_at_stream_time():
    rt = Runtime(plan_of(chain(n=0, batch=64)))  # endless counter
    s = rt.run(duration_s=2.5)
    assert s.reason == "duration" and len(rt.stage("sink").result()) == 250


def test_stop_from_another_thread_drains_flushes_and_closes():
    rt = Runtime(plan_of(chain(n=0, batch=1, clock="realtime")))
    threading.Timer(0.2, rt.stop, args=("signal",)).start()
    s = rt.run()
    assert s.reason == "signal" and s.ok
    src_out, sink_in = s.stages["src"]["samples_out"], s.stages["sink"]["samples_in"]
    assert src_out > 5 and src_out == sink_in  # drained: everything released reached the sink
    assert rt.stage("sink").flushed and all(st.closed for st in rt.stages.values())


def test_failing_stage_stops_the_graph_naming_it():
    g = chain(n=1000, batch=10, middle={"id": "boom", "plugin": "testing.fail", "params": {"fail_on": 500}})
    g["stages"][2]["inputs"] = {"in": "boom.out"}
    rt = Runtime(plan_of(g))
    t0 = time.monotonic()
    s = rt.run()
    assert time.monotonic() - t0 < 5
    assert not s.ok and s.reason == "error"
    assert s.errors[0]["stage"] == "boom" and "stage 'boom' (testing.fail)" in s.errors[0]["message"]
    assert "boom at x=500" in s.errors[0]["message"]
    assert len(rt.stage("sink").result()) == 500 and rt.stage("sink").flushed  # sinks still flushed


def test_failing_stage_restarts_from_its_last_snapshot():
    g = chain(n=1000, batch=10, on_stage_error="restart",
              middle={"id": "boom", "plugin": "testing.fail", "params": {"fail_on": 500}})
    g["stages"][2]["inputs"] = {"in": "boom.out"}
    rt = Runtime(plan_of(g))
    s = rt.run()
    assert s.ok and s.stages["boom"]["restarts"] == 1 and s.stages["boom"]["lost"] == 10
    x = sink_x(rt)
    assert len(x) == 990 and 500.0 not in x
    assert "restarted from last snapshot" in s.errors[0]["action"]


def test_restart_budget_then_stop():
    g = chain(n=1000, batch=10, on_stage_error="restart", max_restarts=0,
              middle={"id": "boom", "plugin": "testing.fail", "params": {"fail_on": 5}})
    g["stages"][2]["inputs"] = {"in": "boom.out"}
    s = Runtime(plan_of(g)).run()
    assert not s.ok and s.errors[0]["action"] == "stopped the graph"


def test_status_dict_and_line():
    rt = Runtime(plan_of(chain(n=100)))
    rt.run()
    st = rt.status()
    assert st["vehicle"] == "car1" and st["state"] == "done"
    assert set(st["stages"]["mid"]) >= {"samples_in", "samples_out", "drops", "queue_depth", "ns_per_sample"}
    assert st["stream_time_s"] == pytest.approx(0.99)
    assert "mid 100" in rt.status_line(st)


def test_status_stream_and_listener():
    import io

    buf = io.StringIO()
    seen = []
    rt = Runtime(plan_of(chain(n=100)), status_stream=buf, status_interval_s=0.0)
    rt.status_listeners.append(seen.append)
    rt.run()
    assert seen and seen[-1]["state"] == "done"
    assert "car1 t=" in buf.getvalue()


def test_stage_that_fails_to_open_closes_the_others():
    g = chain(n=10, middle={"id": "mid", "plugin": "testing.iir"})
    rt = Runtime(plan_of(g))
    from roadstream.testing.stages import Iir

    def bad_open(self):
        raise OSError("device busy")

    orig = Iir._open
    Iir._open = bad_open
    try:
        from roadstream.core.errors import StageError

        with pytest.raises(StageError, match=r"stage 'mid' \(testing.iir\): open failed: OSError: device busy"):
            rt.run()
    finally:
        Iir._open = orig
    assert rt.stage("src").closed
