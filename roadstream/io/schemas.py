"""The published JSON Schemas of roadstream's message contract (roadstream/schemas/*.json).

Schema names are the file names without ``.json`` (``roadstream.Suspension``,
``foxglove.LocationFix``, ...). The graph sinks and ``simulate`` write them into MCAP
files with encoding ``jsonschema``; consumers in any language validate against them.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any

__all__ = ["schema_names", "load_schema", "schema_bytes", "validator"]


def schema_names() -> list[str]:
    root = resources.files("roadstream") / "schemas"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json") and p.name != "graph.schema.json")


@lru_cache(maxsize=None)
def schema_bytes(name: str) -> bytes:
    path = resources.files("roadstream") / "schemas" / f"{name}.json"
    if not path.is_file():
        raise KeyError(f"unknown schema {name!r}; known: {schema_names()}")
    return path.read_bytes()


def load_schema(name: str) -> dict[str, Any]:
    return json.loads(schema_bytes(name))


@lru_cache(maxsize=None)
def validator(name: str) -> Any:
    import jsonschema

    schema = load_schema(name)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)
