"""What a vehicle's segment report must be before it is fused: decoding, keys, limits and field checks.

:func:`decode_segment` bounds and parses one message; :class:`PassLimits` holds every range a field is
checked against; the ``_number``/``_position`` helpers raise :class:`_Reject` with the counter code and
a reason naming the field and the value (the aggregator turns it into a rejected
:class:`~roadstream.fleet.aggregator.IngestResult`). A pass's identity is :func:`pass_digest`; its map
key is anchored (:func:`parse_segment_key`) or fixed to a road network (:func:`network_key`).
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

from .geo import _GH32

__all__ = ["PassLimits", "RawPass", "SegmentError", "decode_segment", "is_network_key", "network_key",
           "parse_segment_key", "pass_digest"]


def pass_digest(msg: Mapping[str, Any]) -> str:
    """A stable digest of a segment message (canonical JSON, SHA-1, 16 hex digits)."""
    text = json.dumps(msg, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def parse_segment_key(key: str) -> tuple[str, int]:
    """``'u281z7j5k-060'`` -> (geohash, heading); raises ValueError on another shape."""
    gh, sep, hd = key.rpartition("-")
    if not sep or not gh or not hd.isdigit() or any(c not in _GH32 for c in gh):
        raise ValueError(f"map key {key!r}: expected '<geohash>-<heading 000-359>'")
    return gh, int(hd)


_WAY_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


def network_key(way: str, direction: int, chainage_start: float) -> str:
    """``'ahornstrasse:+:300'``: the key of a map segment fixed to a road network."""
    return f"{way}:{'+' if direction > 0 else '-'}:{int(round(chainage_start))}"


def is_network_key(key: str) -> bool:
    """Whether a map key is ``<way>:<+|->:<metres>`` (else it is an anchored ``<geohash>-<heading>`` key)."""
    parts = key.split(":")
    return len(parts) == 3 and bool(_WAY_RE.fullmatch(parts[0])) and parts[1] in "+-" and len(parts[1]) == 1 \
        and parts[2].isdigit()


@dataclass(frozen=True)
class PassLimits:
    """What a segment message may hold to be fused, and how fast new map segments may appear."""

    max_iri: float = 50.0  # m/km (the roughest unpaved roads are about 20)
    max_iri_sigma: float = 50.0  # m/km
    min_length_m: float = 1.0  # start -> end
    max_length_m: float = 2_000.0
    max_distance_m: float = 1e8  # |start_distance|, |end_distance|
    max_samples: int = 100_000_000
    max_gq_n0: float = 1.0  # m^3 (class H is 0.004 and up)
    max_vehicle_id: int = 128  # characters
    max_new_cells_per_vehicle: int = 5_000  # per window (~ 500 km of new road an hour)
    max_new_cells_total: int = 50_000  # per window, all vehicles together
    new_cell_window_s: float = 3_600.0
    max_message_bytes: int = 1 << 20  # decode_segment


class SegmentError(ValueError):
    """A segment payload cannot be read (not JSON, nested too deep, too large, not an object)."""


def decode_segment(payload: bytes | bytearray | memoryview | str, max_bytes: int = PassLimits.max_message_bytes
                   ) -> dict[str, Any]:
    """A segment message (a JSON object) from its payload; raises :class:`SegmentError` (only).

    >>> decode_segment(b'{"iri": 2.0}')
    {'iri': 2.0}
    >>> decode_segment(b"[" * 100_000)
    Traceback (most recent call last):
    ...
    roadstream.fleet.aggregator.SegmentError: segment message is not JSON: RecursionError: ...
    """
    try:
        n = len(payload)
        if n > max_bytes:
            raise SegmentError(f"segment message of {n} bytes is over the limit of {max_bytes}")
        msg = json.loads(bytes(payload) if not isinstance(payload, (bytes, str)) else payload)
    except SegmentError:
        raise
    except (ValueError, TypeError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise SegmentError(f"segment message is not JSON: {type(exc).__name__}: {str(exc)[:120]}") from None
    if not isinstance(msg, dict):
        raise SegmentError(f"segment message is a JSON {type(msg).__name__}, expected an object")
    return msg


class RawPass(NamedTuple):
    """One fused pass as the vehicle reported it (before calibration): what a rebuild starts from."""

    vehicle: str
    digest: str
    t_ns: int
    start_distance: float
    key: str
    iri: float
    iri_sigma: float | None
    road_class: str  # letter or "?"
    confidence: float | None
    gq_n0: float | None


def _is_num(v: Any) -> bool:
    """int or float (numpy's too), not bool; the plain types first (isinstance on an ABC is slow)."""
    t = type(v)
    return t is float or t is int or (t is not bool and isinstance(v, numbers.Real))


def _is_map(v: Any) -> bool:
    return type(v) is dict or isinstance(v, Mapping)


def _finite(v: Any) -> bool:
    return _is_num(v) and math.isfinite(v)


class _Reject(Exception):
    def __init__(self, code: str, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


def _show(v: Any) -> str:
    try:
        r = repr(v)
    except Exception:  # noqa: BLE001 - a repr that fails (or recurses) is shown by its type
        r = f"<{type(v).__name__}>"
    return r if len(r) <= 80 else r[:77] + "..."


def _number(msg: Mapping[str, Any], name: str, lo: float, hi: float, code: str, unit: str = "",
            required: bool = False) -> float | None:
    """A numeric field in [lo, hi] (None when absent/null and not required); else _Reject naming it."""
    v = msg.get(name)
    if v is None:
        if required:
            raise _Reject(code, f"aggregator: field {name!r} is missing")
        return None
    if not _is_num(v):
        raise _Reject("malformed", f"aggregator: field {name!r} = {_show(v)} is not a number")
    f = float(v)
    if not lo <= f <= hi:  # NaN fails too
        raise _Reject(code, f"aggregator: field {name!r} = {_show(v)} is outside [{lo:g}, {hi:g}]{unit}")
    return f


def _position(msg: Mapping[str, Any], end: str) -> tuple[float, float]:
    p = msg.get(end)
    if p is None:
        raise _Reject("no_position", "no position")
    if not _is_map(p):
        raise _Reject("malformed", f"aggregator: field {end!r} = {_show(p)} is not an object")
    out = []
    for name, lim in (("latitude", 90.0), ("longitude", 180.0)):
        v = p.get(name)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            raise _Reject("no_position", "no position")
        if not _is_num(v):
            raise _Reject("malformed", f"aggregator: field '{end}.{name}' = {_show(v)} is not a number")
        if not -lim <= v <= lim:
            raise _Reject("position_range", f"aggregator: field '{end}.{name}' = {_show(v)} is outside "
                                            f"[{-lim:g}, {lim:g}]")
        out.append(float(v))
    return out[0], out[1]


def _num_or_none(v: Any) -> float | None:
    return float(v) if _finite(v) else None


def _show_flags(flags: Any) -> str:
    text = "flagged " + ",".join(flags or ["invalid"])
    return text if len(text) <= 120 else text[:117] + "..."
