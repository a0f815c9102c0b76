from __future__ import annotations

import os
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

import roadstream.core.registry as registry
from roadstream.core.errors import PluginError
from roadstream.core.stage import Stage
from roadstream.stages import BUILTIN_PLUGINS

STAGE_FILE = """
import numpy as np
from roadstream.core.batch import Batch
from roadstream.core.stage import Stage

class Offset(Stage):
    '''Adds {offset} to every column.'''
    def _process_batch(self, b):
        return Batch(b.t_ns, {{k: v + {offset} for k, v in b.data.items()}})
"""


def test_builtin_names_are_planned_and_lazy():
    for name in ["synthetic", "resampler", "narx", "pasckf", "sckf", "arbiter", "segments", "mcap_source",
                 "mcap_sink", "zenoh_source", "zenoh_sink", "can_source", "csv_source"]:
        assert name in BUILTIN_PLUGINS
    assert registry.resolve("testing.gain").__name__ == "Gain"


def test_unknown_and_broken(monkeypatch):
    with pytest.raises(PluginError, match=r"unknown plugin 'zzz'; known: \[.*'testing.gain'"):
        registry.resolve("zzz")
    monkeypatch.setitem(BUILTIN_PLUGINS, "broken", "roadstream.stages.does_not_exist:Thing")
    with pytest.raises(PluginError,
                       match=r"plugin 'broken': module 'roadstream.stages.does_not_exist' failed to import"):
        registry.resolve("broken")
    monkeypatch.setitem(BUILTIN_PLUGINS, "notastage", "roadstream.testing.stages:COLLECTED")
    with pytest.raises(PluginError, match="is not a Stage subclass"):
        registry.resolve("notastage")
    rows = {r.name: r for r in registry.list_plugins()}
    assert rows["broken"].cls is None and "failed to import" in rows["broken"].error
    assert rows["testing.iir"].cls is not None


def test_entry_point(monkeypatch):
    ep = EntryPoint(name="third_party_gain", value="roadstream.testing.stages:Gain", group=registry.ENTRY_POINT_GROUP)
    bad = EntryPoint(name="third_party_bad", value="nowhere.mod:X", group=registry.ENTRY_POINT_GROUP)

    def fake_entry_points(group=None):
        return [ep, bad] if group == registry.ENTRY_POINT_GROUP else []

    monkeypatch.setattr(registry, "entry_points", fake_entry_points)
    assert registry.resolve("third_party_gain").__name__ == "Gain"
    with pytest.raises(PluginError, match="entry point 'nowhere.mod:X' failed to load"):
        registry.resolve("third_party_bad")
    rows = {r.name: r for r in registry.list_plugins()}
    assert rows["third_party_gain"].origin == "entry point" and rows["third_party_gain"].cls is not None
    assert rows["third_party_bad"].cls is None


def test_module_spec_needs_the_trusted_policy():
    with pytest.raises(PluginError, match="'module:Class' plugins are refused"):
        registry.resolve("roadstream.testing.stages:Iir")
    assert registry.resolve("roadstream.testing.stages:Iir", policy=registry.TRUSTED).__name__ == "Iir"


def test_local_file_plugin_and_reload_on_change(tmp_path):
    f = tmp_path / "my_stage.py"
    f.write_text(STAGE_FILE.format(offset=1))
    with pytest.raises(PluginError, match="local-file plugins .* are refused"):
        registry.resolve("my_stage.py:Offset", tmp_path)
    resolve = lambda name, base=None: registry.resolve(name, base, registry.TRUSTED)  # noqa: E731
    cls1 = resolve("my_stage.py:Offset", tmp_path)
    assert issubclass(cls1, Stage) and cls1.__doc__ == "Adds 1 to every column."
    assert resolve(f"{f}:Offset") is cls1  # same file, unchanged: cached
    f.write_text(STAGE_FILE.format(offset=22))
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    cls2 = resolve("my_stage.py:Offset", tmp_path)
    assert cls2 is not cls1 and cls2.__doc__ == "Adds 22 to every column."
    assert cls2.state_kind() == cls1.state_kind()  # a reloaded class resumes its old state
    with pytest.raises(PluginError, match="has no class 'Nope'"):
        resolve("my_stage.py:Nope", tmp_path)
    with pytest.raises(PluginError, match="does not exist"):
        resolve("missing.py:X", tmp_path)
    (tmp_path / "syntax.py").write_text("def (:\n")
    with pytest.raises(PluginError, match="failed to import: SyntaxError"):
        resolve("syntax.py:X", tmp_path)


def test_the_builtin_table_and_the_entry_points_agree() -> None:
    """pyproject.toml registers every built-in through the roadstream.plugins group, the way a third party does."""
    import tomllib

    from roadstream.stages import BUILTIN_PLUGINS

    declared = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
    assert declared["project"]["entry-points"]["roadstream.plugins"] == BUILTIN_PLUGINS


def test_testing_stages_are_not_builtins() -> None:
    import roadstream.testing as testing
    from roadstream.stages import BUILTIN_PLUGINS

    assert not any(name.startswith("testing.") for name in BUILTIN_PLUGINS)
    try:
        testing.enable(False)
        with pytest.raises(PluginError, match="unknown plugin 'testing.counter'"):
            registry.resolve("testing.counter")
    finally:
        testing.enable()
    assert registry.resolve("testing.counter").__name__ == "CounterSource"
