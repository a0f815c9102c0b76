"""The shipped conformance suite (roadstream.testing.conformance) over every registered plugin that imports.

Each check runs as its own test per plugin, so a failure names the plugin and the check. A plugin
that declares ``conformance_skip`` is skipped with its reason (it opens a device or a session).
"""

from __future__ import annotations

import pytest
from core_helpers import VEHICLE_YAML

from roadstream.core.registry import list_plugins
from roadstream.core.stage import Stage
from roadstream.testing import check_stage
from roadstream.testing.conformance import CHECKS, StageSkipped, check_docs, maker

PLUGINS = list_plugins()
IDS = [p.name for p in PLUGINS]


def plugin_class(info) -> type[Stage]:
    if info.cls is None:
        pytest.skip(f"does not import: {info.error}")
    if info.cls.conformance_skip:
        pytest.skip(f"{info.name}: {info.cls.conformance_skip}")
    return info.cls


@pytest.mark.parametrize("info", PLUGINS, ids=IDS)
def test_docstrings(info):
    if info.cls is None:
        pytest.skip(f"does not import: {info.error}")
    check_docs(info.cls)


@pytest.mark.parametrize("check", sorted(CHECKS))
@pytest.mark.parametrize("info", PLUGINS, ids=IDS)
def test_conformance(info, check, tmp_path):
    cls = plugin_class(info)
    CHECKS[check](maker(cls, tmp_path, VEHICLE_YAML))


def test_the_suite_covers_the_testing_plugins():
    names = {p.name for p in PLUGINS if p.cls is not None}
    assert {"testing.counter", "testing.iir", "testing.merge", "testing.collect", "passthrough",
            "memory_sink"} <= names


def test_check_stage_catches_a_stage_that_breaks_the_contract(tmp_path):
    from roadstream.testing.stages import RunningSum

    class Forgetful(RunningSum):
        """A running sum whose resume forgets the total (a broken snapshot)."""

        def _init(self, state):
            super()._init(None)

    with pytest.raises(AssertionError, match="resumed stage"):
        check_stage(Forgetful, work_dir=tmp_path, checks=["resume"])
    check_stage(RunningSum, work_dir=tmp_path)  # the real one passes every check


def test_check_stage_reports_a_declared_skip(tmp_path):
    from roadstream.stages.zenoh_sink import ZenohSink

    with pytest.raises(StageSkipped, match="Zenoh"):
        check_stage(ZenohSink, work_dir=tmp_path)
