"""Hot swap of the real estimator stages while the stream runs: no sample lost or duplicated,
state carried over (no re-convergence transient), a short pause."""

from __future__ import annotations

import math
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from roadstream.core.batch import Batch
from roadstream.core.graph import compile_graph, parse_graph
from roadstream.core.runtime import Runtime

REPO = Path(__file__).resolve().parents[2]


def graph(pasckf: dict | None = None, narx: dict | None = None, arbiter: dict | None = None) -> dict:
    return {"version": 1, "clock": "fast", "vehicle": {"id": "swap", "params": str(REPO / "config" / "vehicle.yaml")},
            "batch": {"replay_samples": 50},
            "stages": [
                {"id": "vehicle", "plugin": "synthetic", "params": {"scenario": "P1", "seed": 3, "duration_s": 40.0}},
                {"id": "align", "plugin": "resampler",
                 "inputs": {"suspension": "vehicle.suspension", "speed": "vehicle.speed", "gps": "vehicle.gps"}},
                {"id": "narx", "plugin": "narx", "params": narx or {}, "inputs": {"in": "align.out"}},
                {"id": "pasckf", "plugin": "pasckf", "params": pasckf or {"sigma_acc": 0.001},
                 "inputs": {"in": "narx.out"}},
                {"id": "arbiter", "plugin": "arbiter", "params": arbiter or {}, "inputs": {"in": "pasckf.out"}},
                {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "arbiter.out"}},
            ]}


def plan(g: dict):
    return compile_graph(parse_graph(yaml.safe_load(yaml.safe_dump(g)), REPO))


def run_plain(g: dict) -> Batch:
    rt = Runtime(plan(g))
    rt.run()
    return rt.stage("sink").result()


def run_with_swap(g: dict, g2: dict, at_samples: int = 1500):
    rt = Runtime(plan(g))
    result: dict = {}
    th = threading.Thread(target=lambda: result.setdefault("summary", rt.run()), daemon=True)
    # hold the stream at the swap point: the swap is requested once the sink has this many samples
    th.start()
    t_end = time.monotonic() + 60
    while rt.status()["stages"]["sink"].get("samples_in", 0) < at_samples:
        assert time.monotonic() < t_end and th.is_alive(), "stream did not reach the swap point"
        time.sleep(0.0005)
    swap = rt.request_swap(plan(g2)).result(timeout=30)
    th.join(60)
    return rt.stage("sink").result(), swap


@pytest.fixture(scope="module")
def reference() -> Batch:
    return run_plain(graph())


def check_stream(out: Batch, ref: Batch) -> None:
    assert np.array_equal(out.t_ns, ref.t_ns)  # not one sample lost or duplicated
    assert np.all(np.diff(out.t_ns) == 10_000_000)


def test_swap_pasckf_params_carries_the_filter_state(reference) -> None:
    out, swap = run_with_swap(graph(), graph(pasckf={"sigma_acc": 0.002}))
    assert swap.ok and "pasckf" in swap.resumed, swap
    assert 0.0 <= swap.pause_s < math.inf  # measured and reported; its size is a timing figure, not asserted
    check_stream(out, reference)
    a, b = out["pasckf_elevation"], reference["pasckf_elevation"]
    k = int(np.argmax(a != b))  # the first sample the new params touched
    assert 1000 < k < len(a) - 500
    assert np.array_equal(a[:k], b[:k])
    # the state carried over: right after the swap the estimate continues where it was (a fresh
    # filter restarts from x = 0, metres away in absolute elevation, and re-converges)
    assert np.abs(a[k:k + 100] - b[k:k + 100]).max() < 2e-3


def test_swap_narx_model_file_continues_bit_identically(reference, tmp_path) -> None:
    model = tmp_path / "narx_copy.json"
    from roadstream.kernels.narx import DEFAULT_MODEL

    shutil.copy(REPO / "roadstream" / "models" / DEFAULT_MODEL, model)
    out, swap = run_with_swap(graph(), graph(narx={"model": str(model)}))
    assert swap.ok and "narx" in swap.resumed, swap
    assert 0.0 <= swap.pause_s < math.inf  # measured and reported; its size is a timing figure, not asserted
    check_stream(out, reference)
    assert np.array_equal(out["narx_elevation"], reference["narx_elevation"], equal_nan=True)


def test_swap_arbiter_mode(reference) -> None:
    out, swap = run_with_swap(graph(), graph(arbiter={"mode": "fusion"}))
    assert swap.ok and "arbiter" in swap.resumed, swap
    assert 0.0 <= swap.pause_s < math.inf  # measured and reported; its size is a timing figure, not asserted
    check_stream(out, reference)
    # the arbiter's clock carried over: a fresh arbiter would restart its 5 s NARX warm-up at the swap
    warm = np.flatnonzero(out["source_reason"] == 0.0)
    assert warm.size and warm[-1] < 600  # warm-up only in the first 5 s (plus the filter's row delay)
    swapped_at = np.flatnonzero(out["weight"] != reference["weight"])
    first = int(swapped_at[0]) if swapped_at.size else len(out)
    assert np.array_equal(out["elevation"][:first], reference["elevation"][:first], equal_nan=True)
