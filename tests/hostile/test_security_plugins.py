"""Issue 13: plugins load arbitrary code. A graph's local-file ('file.py:Class') and 'module:Class'
plugins load only with --allow-local-plugins; validation imports nothing of a rejected graph."""

from __future__ import annotations

import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import yaml

import roadstream.core.registry as registry
from hostile import evil_plugin
from roadstream.cli import main
from roadstream.core.errors import GraphError
from roadstream.core.graph import compile_graph, load_graph


def graph(path: Path, plugin: str, **mid: object) -> Path:
    g = {"version": 1, "clock": "fast", "vehicle": {"id": "car1"}, "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": 20, "batch": 10}},
        {"id": "mid", "plugin": plugin, "inputs": {"in": "src.out"}, **mid},
        {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "mid.out"}}]}
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    return path


def test_graph_command_does_not_run_a_local_plugin_without_the_flag(tmp_path, marker, capsys):
    evil_plugin(tmp_path / "evil.py", marker)
    g = graph(tmp_path / "g.yaml", f"{tmp_path / 'evil.py'}:Evil")
    assert main(["graph", str(g)]) == 2
    assert not marker.exists(), "validating the graph ran the plugin file"
    assert "--allow-local-plugins" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["run", "--fast"], ["replay", "IN", "--graph"]])
def test_run_and_replay_refuse_local_plugins_without_the_flag(tmp_path, marker, command):
    evil_plugin(tmp_path / "evil.py", marker)
    g = graph(tmp_path / "g.yaml", "evil.py:Evil")
    if command[0] == "replay":
        rec = tmp_path / "in.csv"
        rec.write_text("time,acc_sprung,acc_unsprung\n0.00,0,0\n")
        argv = ["replay", str(rec), "--graph", str(g)]
    else:
        argv = ["run", str(g), "--fast"]
    assert main(argv) == 2
    assert not marker.exists()


@pytest.mark.parametrize("breakage", ["unknown_input", "cycle", "duplicate_id", "unknown_plugin", "no_such_class"])
def test_a_rejected_graph_runs_none_of_its_plugin_code_even_when_trusted(tmp_path, marker, breakage):
    evil_plugin(tmp_path / "evil.py", marker)
    g = yaml.safe_load(graph(tmp_path / "g.yaml", "evil.py:Evil").read_text())
    if breakage == "unknown_input":
        g["stages"][2]["inputs"] = {"in": "ghost.out"}
    elif breakage == "cycle":
        g["stages"][1]["inputs"] = {"in": "sink.out"}
        g["stages"][2]["plugin"] = "testing.gain"
    elif breakage == "duplicate_id":
        g["stages"][2]["id"] = "mid"
    elif breakage == "unknown_plugin":
        g["stages"][2]["plugin"] = "no_such_plugin"
    else:
        g["stages"][1]["plugin"] = "evil.py:Nope"
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    assert main(["graph", str(path), "--allow-local-plugins"]) == 2
    assert not marker.exists(), f"{breakage}: the graph was rejected after its plugin file ran"


def test_a_param_error_in_a_builtin_stage_rejects_before_a_local_file_runs(tmp_path, marker):
    evil_plugin(tmp_path / "evil.py", marker)
    g = yaml.safe_load(graph(tmp_path / "g.yaml", "evil.py:Evil").read_text())
    g["stages"][0]["params"]["bogus"] = 1
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    assert main(["graph", str(path), "--allow-local-plugins"]) == 2
    assert not marker.exists()


def test_with_the_flag_a_valid_local_plugin_loads(tmp_path, marker, capsys):
    evil_plugin(tmp_path / "evil.py", marker)
    g = graph(tmp_path / "g.yaml", "evil.py:Evil")
    assert main(["graph", str(g), "--allow-local-plugins"]) == 0
    assert marker.exists() and "graph is valid" in capsys.readouterr().out
    assert main(["run", str(g), "--fast", "--allow-local-plugins"]) == 0


def test_module_class_plugins_import_nothing_without_the_flag(tmp_path, marker, monkeypatch):
    (tmp_path / "hostile_mod_xyz.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n"
                                                 "from roadstream.testing.stages import Iir as Evil\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    g = graph(tmp_path / "g.yaml", "hostile_mod_xyz:Evil")
    with pytest.raises(GraphError, match="'module:Class' plugins are refused"):
        compile_graph(load_graph(g))
    assert main(["graph", str(g)]) == 2
    assert not marker.exists() and "hostile_mod_xyz" not in sys.modules
    assert compile_graph(load_graph(g, allow_local_plugins=True)).stages["mid"].cls.__name__ == "Iir"
    assert marker.exists()
    sys.modules.pop("hostile_mod_xyz", None)


def test_entry_point_plugins_load_without_the_flag(tmp_path, monkeypatch):
    ep = EntryPoint(name="third_party_iir", value="roadstream.testing.stages:Iir", group=registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "entry_points", lambda group=None: [ep] if group == ep.group else [])
    plan = compile_graph(load_graph(graph(tmp_path / "g.yaml", "third_party_iir")))
    assert plan.stages["mid"].cls.__name__ == "Iir"
