"""The main job end to end: the demo graph for 30 s of drive, accuracy against the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roadstream.analysis.metrics import m2_inband
from roadstream.cli.commands import cmd_run
from roadstream.io.mcap_io import read_columns, topics_of

REPO = Path(__file__).resolve().parents[2]


def demo_graph(tmp_path: Path, duration_s: float = 30.0) -> Path:
    """The main job's graph with Zenoh on a free loopback port (tests/conftest.py)."""
    from graph_helpers import write_live_graph

    return write_live_graph(tmp_path, duration_s, tmp_path / "demo.mcap", zenoh=True)


def test_demo_graph_30_s_estimates_the_road(tmp_path: Path) -> None:
    assert cmd_run(demo_graph(tmp_path), status=False) == 0
    mcap = tmp_path / "demo.mcap"
    topics = topics_of(mcap)
    for t in ("/estimate/road", "/estimate/narx", "/estimate/pasckf", "/segments", "/truth/road",
              "/vehicle/suspension"):
        assert t in topics
    truth = read_columns(mcap, "/truth/road", ["elevation", "distance"])
    est = read_columns(mcap, "/estimate/road", ["elevation", "source", "distance"])
    assert np.array_equal(est["t_ns"], truth["t_ns"])  # one estimate per sample, none lost
    ok = np.isfinite(est["elevation"])
    assert ok.sum() >= truth["t_ns"].size - 2
    m = m2_inband(truth["distance"][ok], truth["elevation"][ok], est["elevation"][ok])
    assert m.r2 > 0.8, m
    narx = read_columns(mcap, "/estimate/narx", ["elevation"])
    okn = np.isfinite(narx["elevation"])
    assert m2_inband(truth["distance"][okn], truth["elevation"][okn], narx["elevation"][okn]).r2 > 0.9
    src = est["source"].tolist()
    assert set(src) <= {"narx", "pasckf", "fused", "none"}
    assert src.count("none") <= 2  # only the last samples, which no later data could estimate
    seg = read_columns(mcap, "/segments", ["start_distance", "iri", "road_class"])
    assert seg["start_distance"].tolist()[:2] == [0.0, 100.0]
    assert np.all(np.isfinite(seg["iri"][:2]))


def test_live_and_rerun_are_deterministic(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    assert cmd_run(demo_graph(a, 8.0), status=False) == 0
    assert cmd_run(demo_graph(b, 8.0), status=False) == 0
    ra = read_columns(a / "demo.mcap", "/estimate/road", ["elevation"])
    rb = read_columns(b / "demo.mcap", "/estimate/road", ["elevation"])
    assert np.array_equal(ra["elevation"], rb["elevation"], equal_nan=True)
