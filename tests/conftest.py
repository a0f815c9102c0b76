"""Shared fixtures (helpers in tests/graph_helpers.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest
from graph_helpers import write_live_graph

import roadstream.testing

roadstream.testing.enable()  # the testing.* stages resolve in the tests and in their subprocesses


@pytest.fixture
def live_graph() -> Callable[..., Path]:
    """``live_graph(directory, duration_s, mcap, zenoh=False)``: a test copy of config/live.yaml."""
    return write_live_graph
