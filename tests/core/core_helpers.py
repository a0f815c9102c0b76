"""Helpers for the core tests: write graph files, build plans from dicts (imported as core_helpers)."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import pytest
import yaml

from roadstream.core.graph import GraphPlan, compile_graph, parse_graph
from roadstream.io.zenoh_session import free_loopback_port as free_port  # noqa: F401 - re-exported

REPO = Path(__file__).resolve().parents[2]
VEHICLE_YAML = REPO / "config" / "vehicle.yaml"


def chain(n: int = 1000, batch: int = 10, *, middle: dict[str, Any] | None = None, clock: str = "fast",
          **top: Any) -> dict[str, Any]:
    """counter -> middle (default running sum) -> collect."""
    mid = middle or {"id": "mid", "plugin": "testing.running_sum"}
    mid = {**mid, "inputs": {"in": "src.out"}}
    return {"version": 1, "clock": clock, "vehicle": {"id": "car1"}, **top, "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": n, "batch": batch}},
        mid,
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "mid.out"}},
    ]}


def plan_of(data: dict[str, Any], base_dir: Path | None = None) -> GraphPlan:
    return compile_graph(parse_graph(data, base_dir or REPO, allow_local_plugins=True))


def write_graph(path: Path, data: dict[str, Any] | str) -> Path:
    text = data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(textwrap.dedent(text))
    tmp.replace(path)  # atomic, as a careful editor does (the watcher also waits for files to settle)
    return path




@pytest.fixture
def graph_file(tmp_path: Path):
    def make(data: dict[str, Any] | str, name: str = "graph.yaml") -> Path:
        return write_graph(tmp_path / name, data)
    return make
