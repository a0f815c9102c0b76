"""The docstring examples of the core modules run."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["roadstream.core.errors", "roadstream.core.clock", "roadstream.core.params", "roadstream.core.stage",
           "roadstream.core.registry", "roadstream.core.runtime", "roadstream.testing.stages",
           "roadstream.stages.passthrough", "roadstream.io.zenoh_session"]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
