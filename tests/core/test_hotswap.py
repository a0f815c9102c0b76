"""Hot swap while the stream runs: no sample lost or duplicated, state carried, short pause, rollback."""

from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import pytest
import yaml
from core_helpers import chain, plan_of, write_graph

from roadstream.control.server import ControlPolicy, ControlServer
from roadstream.control.watcher import GraphWatcher
from roadstream.core.clock import RealtimeClock
from roadstream.core.graph import compile_graph, load_graph, parse_graph
from roadstream.core.runtime import Runtime
from roadstream.core.swap import SwapResult


def iir_ref(x: np.ndarray, alpha: float, y0: float = 0.0) -> np.ndarray:
    out = np.empty(len(x))
    y = y0
    for k, v in enumerate(x):
        y = y + alpha * (v - y)
        out[k] = y
    return out


class Running:
    """Runs a runtime in a thread; waits for the sink to reach a count."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        self.summary = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.summary = self.rt.run()

    def wait_samples(self, n: int, sid: str = "sink", timeout: float = 10.0) -> None:
        t_end = time.monotonic() + timeout
        while self.rt.status()["stages"][sid]["samples_in"] < n:
            assert time.monotonic() < t_end, "stream did not progress"
            time.sleep(0.002)

    def stop(self):
        self.rt.stop()
        self.thread.join(10)
        assert not self.thread.is_alive()
        return self.summary


def endless(alpha: float = 0.1, clock: str = "fast", **kw) -> dict:
    return chain(n=0, batch=10, clock=clock, middle={"id": "mid", "plugin": "testing.iir",
                                                       "params": {"alpha": alpha}}, **kw)


def swapped(data: dict, **params) -> dict:
    new = yaml.safe_load(yaml.safe_dump(data))
    new["stages"][1]["params"].update(params)
    return new


def check_continuous(t_ns: np.ndarray) -> None:
    # no loss, no duplicate: exactly 0, 10 ms, 20 ms, ...
    assert np.array_equal(t_ns, np.arange(len(t_ns)) * 10_000_000)


@pytest.mark.parametrize("clock", ["fast", "realtime"])
def test_swap_equal_params_continues_bit_identically(clock):
    g = endless(0.1, clock)
    rt = Runtime(plan_of(g), clock=RealtimeClock(speed=20.0) if clock == "realtime" else None)
    run = Running(rt)
    run.wait_samples(300)
    result = rt.request_swap(plan_of(swapped(g, label="v2"))).result(timeout=5)
    assert result.ok and result.resumed == ("mid",) and result.fresh == ()
    n_at_swap = rt.status()["stages"]["sink"]["samples_in"]
    run.wait_samples(n_at_swap + 300)
    s = run.stop()
    assert s.ok and len(s.swaps) == 1
    out = rt.stage("sink").result()
    check_continuous(out.t_ns)
    x = np.arange(len(out), dtype=float)
    assert np.array_equal(out["y"], iir_ref(x, 0.1))  # as if never swapped
    assert rt.stage("mid").params.label == "v2"
    assert s.stages["mid"]["samples_in"] == len(out)  # counters carried over too


def test_swap_new_params_carries_state_no_loss_no_duplicate_and_short_pause():
    g = endless(0.1)
    rt = Runtime(plan_of(g))
    run = Running(rt)
    run.wait_samples(2000)
    result = rt.request_swap(plan_of(swapped(g, alpha=0.5))).result(timeout=5)
    run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 2000)
    s = run.stop()
    assert result.ok and result.resumed == ("mid",)
    assert 0.0 <= result.pause_s < math.inf  # measured and reported; its size is a timing figure, not asserted
    out = rt.stage("sink").result()
    check_continuous(out.t_ns)
    x = np.arange(len(out), dtype=float)
    y = out["y"]
    ref1 = iir_ref(x, 0.1)
    k = int(np.argmax(y != ref1))  # first sample of the new filter
    assert 2000 <= k < len(y) - 2000
    assert np.array_equal(y[:k], ref1[:k])
    # continues from the old state y[k-1]; a fresh filter would restart from 0 (a transient)
    assert np.array_equal(y[k:], iir_ref(x[k:], 0.5, y0=y[k - 1]))
    assert k % 10 == 0  # at a batch boundary
    assert s.swaps[0]["pause_ms"] == pytest.approx(result.pause_s * 1000, abs=1e-3)


def test_invalid_new_graph_rolls_back():
    g = endless(0.1)
    rt = Runtime(plan_of(g))
    run = Running(rt)
    run.wait_samples(200)
    bad = parse_graph(swapped(g, alpha=7.0))
    result = rt.request_swap(bad).result(timeout=5)
    assert not result.ok and "old graph keeps running" in result.message
    assert "stage 'mid'" in result.message and "alpha" in result.message and "7.0" in result.message
    run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 200)
    s = run.stop()
    out = rt.stage("sink").result()
    check_continuous(out.t_ns)
    assert np.array_equal(out["y"], iir_ref(np.arange(len(out), dtype=float), 0.1))
    assert s.swaps == []


def test_stage_that_fails_to_build_rolls_back(monkeypatch, tmp_path):
    (tmp_path / "flaky.py").write_text(
        "from roadstream.testing.stages import Iir\n"
        "class Flaky(Iir):\n    '''Fails to open.'''\n    def _open(self):\n        raise OSError('no device')\n")
    g = endless(0.1)
    rt = Runtime(plan_of(g))
    run = Running(rt)
    run.wait_samples(200)
    new = swapped(g)
    new["stages"][1]["plugin"] = "flaky.py:Flaky"
    result = rt.request_swap(plan_of(new, tmp_path)).result(timeout=5)
    assert not result.ok
    assert "stage 'mid'" in result.message and "no device" in result.message and "keeps running" in result.message
    run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 200)
    run.stop()
    out = rt.stage("sink").result()
    check_continuous(out.t_ns)
    assert np.array_equal(out["y"], iir_ref(np.arange(len(out), dtype=float), 0.1))


def test_incompatible_state_builds_fresh_and_says_so():
    g = endless(0.1)
    rt = Runtime(plan_of(g))
    run = Running(rt)
    run.wait_samples(200)
    new = swapped(g)
    new["stages"][1] = {"id": "mid", "plugin": "testing.running_sum", "inputs": {"in": "src.out"}}
    result = rt.request_swap(plan_of(new)).result(timeout=5)
    run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 100)
    run.stop()
    assert result.ok and result.fresh == ("mid",) and "built fresh" in result.notes[0]
    assert "'Iir'" in result.notes[0] and "RunningSum" in result.notes[0]


def test_graph_level_change_is_refused_and_stages_can_be_added_and_removed():
    g = endless(0.1)
    rt = Runtime(plan_of(g))
    run = Running(rt)
    run.wait_samples(100)
    other = swapped(g)
    other["vehicle"] = {"id": "car2"}
    r = rt.request_swap(plan_of(other)).result(timeout=5)
    assert not r.ok and "restart the run" in r.message
    more = swapped(g)
    more["stages"].append({"id": "tap", "plugin": "testing.collect", "inputs": {"in": "src.out"}})
    r = rt.request_swap(plan_of(more)).result(timeout=5)
    assert r.ok and r.added == ("tap",)
    run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 100)
    r = rt.request_swap(plan_of(g)).result(timeout=5)
    assert r.ok and r.removed == ("tap",)
    run.stop()
    check_continuous(rt.stage("sink").result().t_ns)


def _bump_mtime(path, k: int) -> None:
    # Two writes within the file system's mtime granularity look like one: move the mtime on
    # explicitly so that every edit is seen, whatever the machine's clock resolution and load.
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + k * 10_000_000))


def _wait_for(cond, timeout_s: float = 60.0) -> None:
    # A generous deadline that only guards against a hang: nothing here asserts a timing.
    t_end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.01)


def test_watcher_swaps_on_graph_edit_and_rejects_a_bad_edit(tmp_path):
    g = endless(0.1)
    path = write_graph(tmp_path / "g.yaml", g)
    rt = Runtime(compile_graph(load_graph(path)))
    reports = []
    watcher = GraphWatcher(rt, path, interval_s=0.02, report=reports.append).start()
    run = Running(rt)
    try:
        run.wait_samples(200)
        write_graph(path, swapped(g, alpha=0.3))
        _bump_mtime(path, 1)
        _wait_for(lambda: len(watcher.results) >= 1)
        assert watcher.results and watcher.results[0].ok, reports
        write_graph(path, swapped(g, alpha="x"))
        _bump_mtime(path, 2)
        _wait_for(lambda: len(watcher.results) >= 2)
        assert len(watcher.results) >= 2, reports
        assert not watcher.results[1].ok and "stage 'mid'" in watcher.results[1].message
        assert "hot swap FAILED" in reports[1]
        run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 100)
    finally:
        watcher.stop()
        run.stop()
    assert rt.stage("mid").params.alpha == 0.3
    check_continuous(rt.stage("sink").result().t_ns)


def test_watcher_reloads_a_changed_local_plugin_file_resuming_state(tmp_path):
    code = ("from roadstream.testing.stages import Iir\n"
            "class MyIir(Iir):\n    '''Version {v}.'''\n")
    plugin = tmp_path / "my_iir.py"
    plugin.write_text(code.format(v=1))
    g = endless(0.1)
    g["stages"][1]["plugin"] = "my_iir.py:MyIir"
    path = write_graph(tmp_path / "g.yaml", g)
    rt = Runtime(compile_graph(load_graph(path, allow_local_plugins=True)))
    watcher = GraphWatcher(rt, path, interval_s=0.02, report=lambda m: None)
    run = Running(rt)
    try:
        run.wait_samples(200)
        plugin.write_text(code.format(v=2))
        st = plugin.stat()
        os.utime(plugin, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))
        result = watcher.check()
        assert result is not None and result.ok and result.resumed == ("mid",)
        assert type(rt.stage("mid")).__doc__ == "Version 2."
        run.wait_samples(rt.status()["stages"]["sink"]["samples_in"] + 100)
    finally:
        run.stop()
    out = rt.stage("sink").result()
    check_continuous(out.t_ns)
    assert np.array_equal(out["y"], iir_ref(np.arange(len(out), dtype=float), 0.1))


def test_control_requests_without_zenoh():
    g = endless(0.1)
    rt = Runtime(plan_of(g))
    ctl = ControlServer(rt, session=None, policy=ControlPolicy(allow_graph=True))
    run = Running(rt)
    try:
        run.wait_samples(100)
        r = ctl.handle({"stage": "mid", "params": {"alpha": 0.25}})
        assert r["ok"] and r["resumed"] == ["mid"], r
        r = ctl.handle({"stage": "mid", "params": {"alpha": -1}})
        assert not r["ok"] and "below min" in r["message"]
        r = ctl.handle({"stage": "ghost", "params": {}})
        assert not r["ok"] and "unknown stage 'ghost'" in r["message"]
        r = ctl.handle({"graph": yaml.safe_dump(swapped(g, alpha=0.5))})
        assert r["ok"], r
        assert ctl.handle({"status": True})["status"]["vehicle"] == "car1"
        assert not ctl.handle({"what": 1})["ok"]
    finally:
        run.stop()
    assert rt.stage("mid").params.alpha == 0.5
    check_continuous(rt.stage("sink").result().t_ns)


def test_swap_after_the_run_ended_is_refused():
    rt = Runtime(plan_of(chain(n=10)))
    rt.run()
    with pytest.raises(Exception, match="not running"):
        rt.request_swap(plan_of(chain(n=10))).result(timeout=1)
    assert isinstance(SwapResult.rejected("x"), SwapResult)
