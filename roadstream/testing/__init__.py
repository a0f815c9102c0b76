"""A kit for testing stages: the conformance checks and small deterministic stages.

:func:`check_stage` runs the conformance suite on one Stage class (river's ``check_estimator``):
a third-party plugin author calls it from their own tests. It runs I/O stages too, against the fakes of
:mod:`roadstream.testing.fakes` (an in-process Zenoh session, a small drive to write as a recording;
CAN sources use python-can's virtual bus). The ``testing.*`` stages
(:mod:`roadstream.testing.stages`: a counter source, a gain, stateful sums and filters, a
merge, a collector, a stage that fails on purpose) are for tests and examples; they are not
built-ins and resolve by name only after :func:`enable` (or with ``ROADSTREAM_TESTING_STAGES=1``
in the environment, for a test's subprocesses).
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["TESTING_STAGES", "check_stage", "enable", "enabled"]

TESTING_STAGES: dict[str, str] = {
    "testing.counter": "roadstream.testing.stages:CounterSource",
    "testing.gain": "roadstream.testing.stages:Gain",
    "testing.running_sum": "roadstream.testing.stages:RunningSum",
    "testing.iir": "roadstream.testing.stages:Iir",
    "testing.merge": "roadstream.testing.stages:Merge",
    "testing.collect": "roadstream.testing.stages:Collect",
    "testing.fail": "roadstream.testing.stages:FailAfter",
}

ENV_VAR = "ROADSTREAM_TESTING_STAGES"
_enabled = False


def enable(on: bool = True) -> None:
    """Let the ``testing.*`` names resolve in this process (and, through the environment, its children)."""
    global _enabled
    _enabled = on
    if on:
        os.environ[ENV_VAR] = "1"
    else:
        os.environ.pop(ENV_VAR, None)


def enabled() -> bool:
    return _enabled or os.environ.get(ENV_VAR) == "1"


def check_stage(cls: type, **kwargs: Any) -> None:
    """Run the conformance suite on ``cls`` (see :mod:`roadstream.testing.conformance`); raises on failure."""
    from .conformance import check_stage as _check

    _check(cls, **kwargs)
