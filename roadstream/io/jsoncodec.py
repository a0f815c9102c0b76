"""JSON encode/decode of the message hot path: orjson when installed, the standard library otherwise.

Both write floats as the shortest string that reads back to the same float64 (so a message
decodes to exactly the values that were encoded, whichever library wrote or reads it), and
neither writes NaN (the contract maps non-finite values to null before encoding).

>>> loads(dumps({"x": 0.1 + 0.2}))["x"] == 0.1 + 0.2
True
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["dumps", "loads", "loads_lenient", "BACKEND"]

try:
    import orjson

    def dumps(obj: Any) -> bytes:
        return orjson.dumps(obj)

    loads = orjson.loads
    BACKEND = "orjson"

    def loads_lenient(data: bytes | str) -> Any:
        """As loads, but what strict JSON rejects and Python's json reads (NaN, Infinity literals from
        other writers) is read too, so the input checks can name it instead of a decode error."""
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            return json.loads(data)
except ImportError:  # pragma: no cover - orjson is a declared dependency
    def dumps(obj: Any) -> bytes:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()

    loads = json.loads
    loads_lenient = json.loads
    BACKEND = "json"
