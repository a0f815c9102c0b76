"""load_yaml: a character YAML's reader refuses (a control character, checked when the loader is built) is a
GraphError, and the CLI exits 2. Before: yaml.reader.ReaderError escaped (exit 1, "internal failure").
Goes with graph_load_yaml_reader_error.diff (tests/hostile/test_graph_yaml_reader.py)."""

import pytest

from roadstream.core.errors import GraphError
from roadstream.core.graph import load_yaml


@pytest.mark.parametrize("text", ["version: 1\x1f", "\x00", "a: b\x7f", "x: \x85\x1b"])
def test_control_characters_are_a_graph_error(text):
    with pytest.raises(GraphError, match="invalid YAML"):
        load_yaml(text)


def test_the_cli_exits_2(tmp_path, capsys):
    from roadstream.cli import main

    f = tmp_path / "g.yaml"
    f.write_text("version: 1\x1f\n")
    assert main(["graph", str(f)]) == 2
    assert "invalid YAML" in capsys.readouterr().err
