"""The shipped conformance suite (roadstream.testing.conformance) over every registered plugin that imports.

Each check runs as its own test per plugin, so a failure names the plugin and the check. The I/O
stages run for real against fakes: files in the work directory (a recording written by the
stage's ``conformance_setup``), python-can's virtual bus, and an in-process Zenoh session
(roadstream.testing.fakes.FakeZenohSession). A plugin that declares ``conformance_skip`` is
skipped with its reason; no built-in does.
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
    make = maker(cls, tmp_path, VEHICLE_YAML)
    try:
        CHECKS[check](make)
    finally:
        make.close_all()


def test_no_built_in_stage_is_skipped():
    skipped = {p.name: p.cls.conformance_skip for p in PLUGINS if p.cls is not None and p.cls.conformance_skip}
    assert not skipped, f"built-in stages that the conformance suite does not run: {skipped}"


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
    from roadstream.testing.stages import RunningSum

    class OnADevice(RunningSum):
        """A running sum that would need a device no fake stands in for."""

        conformance_skip = "needs the test rig's sensor box"

    with pytest.raises(StageSkipped, match="sensor box"):
        check_stage(OnADevice, work_dir=tmp_path)


def test_check_stage_catches_a_recording_source_that_forgets_its_position(tmp_path):
    from roadstream.stages.recording_source import RecordingSource

    class Restarts(RecordingSource):
        """A recording source whose resume starts the file again."""

        def _init(self, state):
            super()._init(None)

    with pytest.raises(AssertionError, match="resumed source"):
        check_stage(Restarts, work_dir=tmp_path, checks=["resume"])


def test_check_stage_catches_a_live_source_whose_resume_differs_from_a_fresh_one(tmp_path):
    from roadstream.stages.zenoh_source import ZenohSource

    class Resumes(ZenohSource):
        """A Zenoh source that drops its first message after a resume."""

        def _init(self, state):
            super()._init(state)
            self._skip_one = state is not None

        def _poll(self):
            if self._skip_one:
                self._skip_one = False
                self._queue.get_nowait()
            return super()._poll()

    with pytest.raises(AssertionError, match="resumed live source"):
        check_stage(Resumes, work_dir=tmp_path, checks=["resume"])


def test_a_zenoh_sink_under_the_suite_publishes_on_the_fake_session(tmp_path):
    from roadstream.stages.zenoh_sink import ZenohSink
    from roadstream.testing.fakes import FakeZenohSession

    sessions: list[FakeZenohSession] = []

    def session() -> FakeZenohSession:
        sessions.append(FakeZenohSession())
        return sessions[-1]

    check_stage(ZenohSink, work_dir=tmp_path, zenoh_session=session)
    assert sessions and all(s.closed for s in sessions)
    keys = {k for s in sessions for k, _data, _att in s.published}
    assert "roadstream/@v1/vehicle/conformance/segments" in keys
    assert "roadstream/@v1/vehicle/conformance/estimate/road" in keys
