"""One exception tree for roadstream, python-can style (everything under ``RoadstreamError``).

::

    RoadstreamError
    ├── ConfigError          bad input from the user: the CLI exits with 2
    │   ├── GraphError       the graph file is invalid (schema, wiring, cycle, port types)
    │   │   └── ParamError   a stage parameter is unknown, mistyped or out of range
    │   └── PluginError      a plugin name cannot be resolved or its module fails to import
    ├── StageError           a stage failed while running (names the stage id): exit 1
    │   └── StateError       a resume state does not fit the stage class
    └── SwapError            a hot swap was refused; the old graph keeps running

>>> try:
...     raise ParamError("stage 'f': param 'alpha' = 2.0 is above max 1.0")
... except ConfigError as exc:
...     print(exc)
stage 'f': param 'alpha' = 2.0 is above max 1.0
"""

from __future__ import annotations

__all__ = [
    "RoadstreamError",
    "ConfigError",
    "GraphError",
    "ParamError",
    "PluginError",
    "StageError",
    "StateError",
    "SwapError",
]


class RoadstreamError(Exception):
    """Base of every error roadstream raises on purpose."""


class ConfigError(RoadstreamError):
    """The user's input (graph file, parameters, plugin names) is wrong; exit code 2."""


class GraphError(ConfigError):
    """The graph file is invalid. The message names the stage, the field and the value."""


class ParamError(GraphError):
    """A stage parameter is unknown, of the wrong type, or out of range."""


class PluginError(ConfigError):
    """A plugin cannot be found, or its module fails to import."""


class StageError(RoadstreamError):
    """A stage failed while running. ``stage_id`` names it."""

    def __init__(self, message: str, stage_id: str | None = None) -> None:
        super().__init__(message)
        self.stage_id = stage_id


class StateError(StageError):
    """A resume state was produced by another stage kind or state version."""


class SwapError(RoadstreamError):
    """A hot swap was refused or failed; the running graph is unchanged (rollback)."""
