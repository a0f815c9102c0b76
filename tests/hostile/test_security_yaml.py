"""Issue 13: a 2.9 KB graph with YAML aliases expanded to 802 MB. Graph text (CLI and control) is loaded
without anchors/aliases, with size, depth and node limits."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from roadstream.cli import main
from roadstream.core.errors import GraphError
from roadstream.core.graph import MAX_GRAPH_BYTES, load_graph, load_yaml

REPO = Path(__file__).resolve().parents[2]


def laughs(levels: int = 9) -> str:
    text = "version: 1\nstages: []\nl0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
    for i in range(1, levels):
        text += f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]\n"
    return text


def test_billion_laughs_graph_file_is_refused_fast(tmp_path, capsys):
    path = tmp_path / "lol.yaml"
    path.write_text(laughs())
    assert path.stat().st_size < 3000
    t0 = time.perf_counter()
    assert main(["graph", str(path)]) == 2
    assert time.perf_counter() - t0 < 2.0
    assert "anchors (&name) are not allowed" in capsys.readouterr().err
    with pytest.raises(GraphError, match="anchors"):
        load_graph(path)


@pytest.mark.parametrize("text, match", [
    ("a: &x 1\nb: *x\n", "anchors"),
    ("a: *x\n", "alias"),
    ("base: &b {x: 1}\nother: {<<: *b}\n", "anchors"),
    ("a: " + "[" * 100 + "]" * 100 + "\n", "deeper"),
    ("a: !!python/object/apply:os.system ['true']\n", "invalid YAML"),
])
def test_strict_yaml(text, match):
    with pytest.raises(GraphError, match=match):
        load_yaml(text)


def test_size_and_node_limits(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_text("version: 1\n# " + "x" * MAX_GRAPH_BYTES + "\n")
    with pytest.raises(GraphError, match="more than the limit"):
        load_graph(big)
    with pytest.raises(GraphError, match="more than 100000 YAML nodes"):
        load_yaml("[" + ", ".join(["1"] * 100_001) + "]")
    with pytest.raises(GraphError, match="value is not valid YAML"):
        load_graph(REPO / "config" / "live.yaml", overrides=["narx.x=&a [1]"])


def test_every_shipped_graph_still_loads():
    for path in sorted((REPO / "config").glob("*.yaml")):
        if path.name.startswith("vehicle"):  # vehicle files, not graphs
            continue
        load_graph(path)
