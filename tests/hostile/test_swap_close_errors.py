"""Issue 13 item 3 (faults): a hot swap whose swapped-out stage fails to flush or close.

Before: ``Runtime._commit_swap`` closed the old stages under ``contextlib.suppress(Exception)``, so a
sink that could not close (disk full, a lost connection) vanished without a word, and a flush error
of a stage replaced fresh dropped its buffered samples unreported. Now each error is recorded in the
runtime's errors (status and summary), listed in ``SwapResult.errors`` and logged; the swap completes.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from roadstream.core.graph import GraphPlan, compile_graph, parse_graph
from roadstream.core.runtime import Runtime

BAD = '''
from roadstream.testing.stages import Iir

class BadClose(Iir):
    """The IIR filter of roadstream.testing, whose close fails (as a sink's on a full disk)."""
    def _close(self):
        raise OSError(28, "No space left on device")

class BadFlush(Iir):
    """The IIR filter, whose flush fails."""
    def _flush(self):
        raise OSError(5, "Input/output error")
'''


def plan(tmp_path: Path, mid: str, alpha: float = 0.1) -> GraphPlan:
    f = tmp_path / "bad.py"
    f.write_text(BAD)
    plugin = f"{f}:{mid}" if mid in ("BadClose", "BadFlush") else mid
    data = {"version": 1, "clock": "fast", "vehicle": {"id": "car1"}, "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": 1000, "batch": 10}},
        {"id": "mid", "plugin": plugin, "params": {"alpha": alpha}, "inputs": {"in": "src.out"}},
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "mid.out"}}]}
    return compile_graph(parse_graph(data, tmp_path, allow_local_plugins=True))


def swap_once(tmp_path: Path, old: str, caplog) -> tuple[Runtime, object, object]:
    rt = Runtime(plan(tmp_path, old))
    fut = rt.request_swap(plan(tmp_path, "testing.iir", alpha=0.2))  # served at the first batch boundary
    with caplog.at_level(logging.ERROR, logger="roadstream.runtime"):
        summary = rt.run()
    return rt, fut.result(timeout=5), summary


def test_a_close_error_of_the_swapped_out_stage_is_recorded_and_the_swap_completes(tmp_path, caplog):
    rt, result, summary = swap_once(tmp_path, "BadClose", caplog)
    assert result.ok, result.message
    assert type(rt.stage("mid")).__name__ == "Iir"  # the new stage is in
    assert summary.ok and summary.reason == "end_of_stream"
    assert len(rt.stage("sink").result()["y"]) == 1000  # nothing lost by the swap
    assert len(result.errors) == 1 and "close" in result.errors[0] and "No space left" in result.errors[0]
    assert result.as_dict()["errors"] == list(result.errors)
    assert rt.status()["errors"] == 1
    (err,) = summary.errors
    assert err["stage"] == "mid" and "close" in err["action"] and "No space left" in err["message"]
    assert any("No space left" in r.getMessage() and "mid" in r.getMessage() for r in caplog.records)
    assert summary.swaps[0]["errors"] == list(result.errors)


def test_a_flush_error_of_a_stage_replaced_fresh_is_recorded(tmp_path, caplog):
    rt = Runtime(plan(tmp_path, "BadFlush"))
    other = compile_graph(parse_graph({"version": 1, "clock": "fast", "vehicle": {"id": "car1"}, "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": 1000, "batch": 10}},
        {"id": "mid", "plugin": "testing.running_sum", "inputs": {"in": "src.out"}},  # another state kind: fresh
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "mid.out"}}]}, tmp_path))
    fut = rt.request_swap(other)
    with caplog.at_level(logging.ERROR, logger="roadstream.runtime"):
        summary = rt.run()
    result = fut.result(timeout=5)
    assert result.ok and result.fresh == ("mid",), result
    assert summary.ok and any("flush" in e for e in result.errors), result.errors
    assert any(e["stage"] == "mid" and "flush" in e["action"] for e in summary.errors)


def test_a_clean_swap_reports_no_errors(tmp_path, caplog):
    rt, result, summary = swap_once(tmp_path, "testing.iir", caplog)
    assert result.ok and result.errors == () and summary.errors == [] and rt.status()["errors"] == 0
    y = rt.stage("sink").result()["y"]
    assert len(y) == 1000 and np.all(np.isfinite(y))
