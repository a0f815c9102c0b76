"""Every kind of bad graph fails before anything opens, with a message naming stage, field and value."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from core_helpers import chain, write_graph

from roadstream.core.errors import GraphError, ParamError
from roadstream.core.graph import compile_graph, draw_graph, load_graph, validate_graph_file


def check(tmp_path: Path, data, *patterns: str, exc=GraphError) -> str:
    path = write_graph(tmp_path / "g.yaml", data)
    with pytest.raises(exc) as info:
        validate_graph_file(path)
    msg = str(info.value)
    for p in patterns:
        assert p in msg, f"{p!r} not in {msg!r}"
    return msg


def test_valid_chain_and_short_and_long_input_forms(tmp_path):
    g = chain()
    g["stages"][2]["inputs"] = {"in": {"from": "mid.out", "queue_size": 4, "policy": "drop_oldest"}}
    plan = validate_graph_file(write_graph(tmp_path / "g.yaml", g))
    assert plan.order == ["src", "mid", "sink"]
    sink_in = plan.stages["sink"].spec.inputs[0]
    assert (sink_in.stage, sink_in.src_port, sink_in.queue_size, sink_in.policy) == ("mid", "out", 4, "drop_oldest")
    assert plan.stages["mid"].spec.inputs[0].policy == "block"
    text = draw_graph(plan)
    assert "[mid] testing.running_sum (operator, RunningSum)" in text and "in         <- mid.out" in text


def test_unknown_plugin(tmp_path):
    g = chain(middle={"id": "mid", "plugin": "no_such_plugin"})
    check(tmp_path, g, "stage 'mid'", "field 'plugin'", "'no_such_plugin'", "unknown plugin")


def test_listed_plugin_whose_module_fails_to_import(tmp_path, monkeypatch):
    import roadstream.stages as plugins

    monkeypatch.setitem(plugins.BUILTIN_PLUGINS, "broken", "roadstream.stages.no_such_module:Broken")
    g = chain(middle={"id": "mid", "plugin": "broken"})
    check(tmp_path, g, "stage 'mid'", "'broken'", "failed to import")


def test_every_builtin_plugin_imports():
    """A listed plugin whose module does not import is a packaging bug (sckf once pointed at a missing module)."""
    from roadstream.core.registry import list_plugins

    broken = {p.name: p.error for p in list_plugins() if p.cls is None}
    assert broken == {}


@pytest.mark.parametrize("params, patterns", [
    ({"alpha": 1.5}, ["stage 'mid'", "param 'alpha'", "1.5", "above max 1.0"]),
    ({"alpha": "fast"}, ["stage 'mid'", "param 'alpha'", "'fast'", "not a number"]),
    ({"alhpa": 0.2}, ["stage 'mid'", "unknown param 'alhpa'", "0.2", "known: ['alpha', 'column', 'label']"]),
    ({"alpha": True}, ["param 'alpha'", "True", "not a number"]),
])
def test_bad_params(tmp_path, params, patterns):
    g = chain(middle={"id": "mid", "plugin": "testing.iir", "params": params})
    check(tmp_path, g, *patterns, exc=ParamError)


def test_input_from_unknown_stage(tmp_path):
    g = chain()
    g["stages"][2]["inputs"] = {"in": "ghost.out"}
    check(tmp_path, g, "stage 'sink'", "field 'inputs.in'", "'ghost.out'", "unknown stage 'ghost'")


def test_input_from_unknown_port(tmp_path):
    g = chain()
    g["stages"][2]["inputs"] = {"in": "mid.bogus"}
    check(tmp_path, g, "stage 'sink'", "field 'inputs.in'", "'mid.bogus'", "no output port 'bogus'")


def test_input_to_unknown_port(tmp_path):
    g = chain()
    g["stages"][2]["inputs"] = {"wrong": "mid.out"}
    check(tmp_path, g, "stage 'sink'", "field 'inputs.wrong'", "no input port 'wrong'")


def test_cycle(tmp_path):
    g = {"version": 1, "stages": [
        {"id": "src", "plugin": "testing.counter"},
        {"id": "a", "plugin": "testing.merge", "inputs": {"a": "src.out", "b": "c.out"}},
        {"id": "b", "plugin": "testing.gain", "inputs": {"in": "a.out"}},
        {"id": "c", "plugin": "testing.gain", "inputs": {"in": "b.out"}},
    ]}
    msg = check(tmp_path, g, "cycle", "field 'inputs'")
    assert "a -> b -> c -> a" in msg or "b -> c -> a -> b" in msg or "c -> a -> b -> c" in msg


def test_port_type_mismatch(tmp_path):
    g = chain()
    g["stages"][0]["params"]["port_type"] = "suspension"
    g["stages"][1] = {"id": "mid", "plugin": "passthrough", "inputs": {"in": "src.out"}}
    g["stages"][2] = {"id": "sink", "plugin": "testing.collect", "params": {"accepts": "segments"},
                      "inputs": {"in": "src.out"}}
    check(tmp_path, g, "stage 'sink'", "field 'inputs.in'", "'src.out'", "port type mismatch",
          "'suspension'", "'segments'")


def test_schema_errors_name_stage_field_value(tmp_path):
    g = chain()
    g["stages"][2]["inputs"] = {"in": {"from": "mid.out", "policy": "drop_newest"}}
    check(tmp_path, g, "stage 'sink'", "inputs.in", "drop_newest")
    g = chain()
    g["stages"][1]["colour"] = "red"
    check(tmp_path, g, "stage 'mid'", "colour")
    g = chain()
    g["clock"] = "slow"
    check(tmp_path, g, "'clock'", "'slow'")
    g = chain()
    g["stages"][0]["params"]["queue"] = 3
    check(tmp_path, g, "stage 'src'", "unknown param 'queue'", exc=ParamError)


def test_duplicate_id_and_source_with_inputs_and_unconnected_operator(tmp_path):
    g = chain()
    g["stages"][2]["id"] = "mid"
    check(tmp_path, g, "stage 'mid'", "used twice")
    g = chain()
    g["stages"][0]["inputs"] = {"in": "mid.out"}
    check(tmp_path, g, "stage 'src'", "cycle src -> mid -> src")  # structure first: found before any import
    g = chain()
    g["stages"].insert(0, {"id": "src0", "plugin": "testing.counter"})
    g["stages"][1]["inputs"] = {"in": "src0.out"}
    check(tmp_path, g, "stage 'src'", "is a source")
    g = chain()
    del g["stages"][2]["inputs"]
    check(tmp_path, g, "stage 'sink'", "field 'inputs' is empty")


def test_yaml_is_loaded_safely(tmp_path):
    check(tmp_path, "version: 1\nstages: !!python/object/apply:os.system ['echo pwned']\n", "invalid YAML")


def test_unreadable_and_not_a_mapping(tmp_path):
    with pytest.raises(GraphError, match="cannot read graph file"):
        load_graph(tmp_path / "missing.yaml")
    check(tmp_path, "- just\n- a list\n", "top level must be a mapping")


def test_relative_paths_resolve_against_the_graph_folder(tmp_path):
    sub = tmp_path / "cfg"
    sub.mkdir()
    (sub / "car.yaml").write_text("ms: 400\n")
    (sub / "my_stage.py").write_text(
        "from dataclasses import dataclass, field\nfrom pathlib import Path\n"
        "from roadstream.core.stage import Stage\n"
        "@dataclass(frozen=True)\nclass P:\n    file: Path = field(default=Path('x.bin'), metadata={'doc': 'f'})\n"
        "class Echo(Stage):\n    '''Echo.'''\n    Params = P\n    def _process_batch(self, b):\n        return b\n")
    g = chain(middle={"id": "mid", "plugin": "my_stage.py:Echo", "params": {"file": "data/in.bin"}})
    g["vehicle"] = {"id": "car1", "params": "car.yaml"}
    plan = validate_graph_file(write_graph(sub / "g.yaml", g), allow_local_plugins=True)
    assert plan.spec.vehicle_params == (sub / "car.yaml").resolve()
    assert plan.stages["mid"].params.file == sub.resolve() / "data" / "in.bin"
    assert plan.stages["mid"].local_file == (sub / "my_stage.py").resolve()
    g["vehicle"]["params"] = "nope.yaml"
    path = write_graph(sub / "g.yaml", g)
    with pytest.raises(GraphError, match=r"vehicle.params.*nope.yaml.*does not exist"):
        validate_graph_file(path, allow_local_plugins=True)
    g["vehicle"]["params"] = "car.yaml"
    check(sub, g, "stage 'mid'", "local-file plugins", "--allow-local-plugins")  # refused by default


def test_overrides_fast_and_vehicle_id(tmp_path):
    path = write_graph(tmp_path / "g.yaml", chain(middle={"id": "mid", "plugin": "testing.iir"}, clock="realtime"))
    spec = load_graph(path, fast=True, vehicle_id="car9", overrides=["mid.alpha=0.5"])
    assert spec.clock == "fast" and spec.vehicle_id == "car9"
    assert compile_graph(spec).stages["mid"].params.alpha == 0.5
    with pytest.raises(GraphError, match="unknown stage 'nope'"):
        load_graph(path, overrides={"nope.alpha": 1})


def test_nothing_opens_when_the_graph_is_invalid(tmp_path, monkeypatch):
    from roadstream.testing import stages as testing

    opened = []
    monkeypatch.setattr(testing.Collect, "_open", lambda self: opened.append(self.stage_id))
    g = copy.deepcopy(chain())
    g["stages"][1]["params"] = {"bogus": 1}
    with pytest.raises(ParamError):
        validate_graph_file(write_graph(tmp_path / "g.yaml", g))
    assert opened == []
