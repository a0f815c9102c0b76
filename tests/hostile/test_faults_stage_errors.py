"""A stage raising on one batch: the per-stage ``on_error`` policy (issue 13 item 3).

``stop`` (the default) ends the run naming the stage; ``skip`` drops that batch, counts its samples as
lost and goes on; ``restart`` re-creates the stage from its params (fresh state) and goes on. Each is
applied, counted in the runtime's status and logged with the stage id.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from roadstream.core.errors import GraphError
from roadstream.core.graph import GraphPlan, compile_graph, draw_graph, parse_graph
from roadstream.core.runtime import MAX_ERRORS_KEPT, MAX_SOURCE_SKIPS, Runtime

FLAKY = '''
import numpy as np
from roadstream.core.batch import Batch
from roadstream.core.stage import Stage

class FlakySum(Stage):
    """Running sum of x; raises on every batch holding x == 500 (always, with x == -1 never present)."""
    def _init(self, state):
        self.s = 0.0 if state is None else state
    def _process_batch(self, b):
        if 500.0 in b["x"] or ALWAYS:
            raise RuntimeError("flaky")
        out = self.s + np.cumsum(b["x"])
        self.s = float(out[-1])
        return Batch(b.t_ns, {"x": b["x"], "sum": out})
    def _snapshot(self):
        return self.s

POLLS = []

class FlakySource(Stage):
    """Counts 0..299 in batches of 10; its fifth poll raises once."""
    inputs = {}
    def _init(self, state):
        self.i = 0 if state is None else state
    def _poll(self):
        POLLS.append(1)
        if len(POLLS) == 5:
            raise OSError("bus hiccup")
        if self.i >= 300:
            return None
        x = np.arange(self.i, self.i + 10, dtype=float)
        self.i += 10
        return Batch((x * 1e7).astype(np.int64), {"x": x})
    def _snapshot(self):
        return self.i

class BadSource(Stage):
    """Fails every poll."""
    inputs = {}
    def _poll(self):
        raise OSError("device gone")
'''


def plugin(tmp_path: Path, cls: str, always: bool = False) -> str:
    f = tmp_path / ("always.py" if always else "flaky.py")
    f.write_text(f"ALWAYS = {always}\n" + FLAKY)
    return f"{f}:{cls}"


def graph(mid: dict[str, Any], n: int = 1000, batch: int = 10, **top: Any) -> dict[str, Any]:
    return {"version": 1, "clock": "fast", "vehicle": {"id": "car1"}, **top, "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": n, "batch": batch}},
        {"id": "boom", **mid, "inputs": {"in": "src.out"}},
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "boom.out"}}]}


def plan(data: dict[str, Any], base: Path | None = None) -> GraphPlan:
    return compile_graph(parse_graph(data, base or Path.cwd(), allow_local_plugins=True))


def fail_at_500(on_error: str | None) -> dict[str, Any]:
    mid: dict[str, Any] = {"plugin": "testing.fail", "params": {"fail_on": 500.0}}
    if on_error is not None:
        mid["on_error"] = on_error
    return mid


def test_default_is_stop_as_before():
    rt = Runtime(plan(graph(fail_at_500(None))))
    s = rt.run()
    assert not s.ok and s.reason == "error" and s.errors[0]["action"] == "stopped the graph"
    assert s.stages["boom"]["on_error"] == "stop" and s.stages["boom"]["failures"] == 1
    assert len(rt.stage("sink").result()) == 500


def test_skip_drops_the_batch_counts_it_and_goes_on(caplog):
    rt = Runtime(plan(graph(fail_at_500("skip"))))
    with caplog.at_level(logging.WARNING, logger="roadstream.runtime"):
        s = rt.run()
    assert s.ok and s.reason == "end_of_stream"
    x = rt.stage("sink").result()["x"]
    assert len(x) == 990 and 500.0 not in x and 499.0 in x and 510.0 in x  # that one batch (x 500..509) only
    st = rt.status()
    c = st["stages"]["boom"]
    assert c["on_error"] == "skip" and c["skipped_batches"] == 1 and c["lost"] == 10 and c["failures"] == 1
    assert c["restarts"] == 0 and st["lost"] == 10 and st["errors"] == 1
    assert s.errors[0]["stage"] == "boom" and s.errors[0]["action"] == "skipped the batch, 10 samples lost"
    assert s.stages["src"]["samples_out"] == len(x) + c["lost"]  # in = out + lost: nothing unaccounted
    logged = [r.getMessage() for r in caplog.records if "on_error skip" in r.getMessage()]
    assert logged and "stage 'boom'" in logged[0] and "10 samples lost" in logged[0]
    assert "lost 10 samples" in s.format() and "skipped_batches 1" in s.format()


@pytest.mark.parametrize("policy", ["restart", "skip"])
def test_restart_is_fresh_from_params_skip_keeps_the_state(tmp_path, policy):
    g = graph({"plugin": plugin(tmp_path, "FlakySum"), "on_error": policy})
    rt = Runtime(plan(g, tmp_path))
    s = rt.run()
    assert s.ok and s.stages["boom"]["lost"] == 10 and s.stages["boom"]["failures"] == 1
    out = rt.stage("sink").result()
    x, total = out["x"], out["sum"]
    assert len(x) == 990 and 500.0 not in x
    i = int(np.flatnonzero(x == 510.0)[0])
    before = float(np.sum(np.arange(500.0)))
    assert total[i - 1] == before
    if policy == "restart":  # fresh state: the sum starts again after the failing batch
        assert total[i] == 510.0
        assert s.stages["boom"]["restarts"] == 1
        assert s.errors[0]["action"] == "restarted fresh from its params (1/3), 10 samples lost"
    else:  # skip: the state goes on, the failing batch left out
        assert total[i] == before + 510.0
        assert s.stages["boom"]["restarts"] == 0


def test_restart_budget_exhausted_stops_the_graph(tmp_path):
    g = graph({"plugin": plugin(tmp_path, "FlakySum", always=True), "on_error": "restart"}, max_restarts=2)
    rt = Runtime(plan(g, tmp_path))
    s = rt.run()
    assert not s.ok and s.stages["boom"]["restarts"] == 2 and s.stages["boom"]["failures"] == 3
    assert s.errors[-1] == {"stage": "boom", "message": s.errors[-1]["message"], "action": "stopped the graph"}
    assert "stage 'boom'" in s.errors[-1]["message"]


def test_graph_level_restart_still_resumes_from_the_snapshot(tmp_path):
    g = graph({"plugin": plugin(tmp_path, "FlakySum")}, on_stage_error="restart")
    rt = Runtime(plan(g, tmp_path))
    s = rt.run()
    out = rt.stage("sink").result()
    i = int(np.flatnonzero(out["x"] == 510.0)[0])
    assert s.ok and out["sum"][i] == float(np.sum(np.arange(500.0))) + 510.0
    assert s.stages["boom"]["on_error"] == "snapshot" and "from last snapshot" in s.errors[0]["action"]


def test_every_batch_failing_with_skip_is_counted_and_the_kept_list_is_bounded(tmp_path):
    g = graph({"plugin": plugin(tmp_path, "FlakySum", always=True), "on_error": "skip"}, n=MAX_ERRORS_KEPT * 3,
              batch=1)
    rt = Runtime(plan(g, tmp_path))
    s = rt.run()
    assert s.ok and s.stages["boom"]["skipped_batches"] == MAX_ERRORS_KEPT * 3
    assert s.stages["boom"]["lost"] == MAX_ERRORS_KEPT * 3 and rt.status()["errors"] == MAX_ERRORS_KEPT * 3
    assert len(rt.errors) == MAX_ERRORS_KEPT
    assert len(rt.stage("sink").batches) == 0


def test_a_source_that_always_fails_with_skip_stops_after_a_bound(tmp_path):
    g = {"version": 1, "clock": "fast", "stages": [
        {"id": "src", "plugin": plugin(tmp_path, "BadSource"), "on_error": "skip"},
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "src.out"}}]}
    s = Runtime(plan(g, tmp_path)).run()
    assert not s.ok and s.stages["src"]["failures"] == MAX_SOURCE_SKIPS
    assert f"{MAX_SOURCE_SKIPS} failed polls in a row" in s.errors[-1]["message"]


def test_a_restarted_source_resumes_where_it_was(tmp_path):
    """restart on a source: rebuilt from its last snapshot, not from scratch (that would emit the stream again)."""
    g = {"version": 1, "clock": "fast", "stages": [
        {"id": "src", "plugin": plugin(tmp_path, "FlakySource"), "on_error": "restart"},
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "src.out"}}]}
    rt = Runtime(plan(g, tmp_path))
    s = rt.run()
    x = rt.stage("sink").result()["x"]
    assert s.ok and s.stages["src"]["restarts"] == 1 and "from last snapshot" in s.errors[0]["action"]
    assert np.array_equal(x, np.arange(300.0))  # nothing twice, nothing missing


def test_on_error_is_in_the_schema_and_drawn():
    spec = parse_graph(graph(fail_at_500("skip")), Path.cwd())
    assert spec.stage("boom").on_error == "skip" and spec.stage("src").on_error is None
    assert "on_error skip" in draw_graph(plan(graph(fail_at_500("skip"))))
    with pytest.raises(GraphError, match="on_error"):
        parse_graph(graph(fail_at_500("retry")), Path.cwd())
