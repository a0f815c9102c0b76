"""What travels on Zenoh besides the v1 output messages: link frames and raw input messages.

**Link frames** (``zenoh_link_out`` -> ``zenoh_link_in``, encoding
``application/octet-stream;roadstream.LinkFrame``) carry columnar batches losslessly, so the
two halves of a split graph see exactly the batches one process would. A frame is::

    b"RSL1"                  4 bytes  magic and wire version
    header_len               uint32, little-endian
    header                   header_len bytes of UTF-8 JSON (below)
    zero padding             to a multiple of 8 bytes from the frame start
    body                     the arrays, each padded to a multiple of 8 bytes

    header = {"seq": 17,                     # 0, 1, 2, ... per link; a jump means frames were lost
              "eos": false,                  # true on the last frame: the sender's stream ended
              "reason": "",                  # why it ended (eos frames only)
              "ports": [{"port": "estimate", "rows": 1000,
                         "columns": [["acc_sprung", "<f8", []], ...],   # name, numpy dtype, extra dims
                         "meta": {}}]}       # the batch's meta, when it is JSON

For each port in header order the body holds ``t_ns`` (``rows`` little-endian int64), then
each column in the listed order (little-endian, C order, shape ``(rows, *dims)``). One frame
is one step of the sender (every port it got at once), so the receiver keeps the grouping.

**Raw input messages** (``zenoh_source``): the JSON payloads of the v1 input contract on
``roadstream/@v1/vehicle/<id>/raw/{suspension,speed,gps}``; the sample time travels in the
Zenoh *attachment* as ASCII decimal integer nanoseconds (``b"1700000000010000000"``), the
same attachment the Zenoh sink puts on every message it publishes. A GPS fix without an
attachment may carry its time in ``timestamp {sec, nsec}`` instead.

>>> import numpy as np
>>> b = Batch(np.array([0, 10_000_000]), {"x": np.array([0.5, np.nan])})
>>> frame = encode_frame(3, {"out": b})
>>> f = decode_frame(frame)
>>> f.seq, f.eos, f.batches["out"].equals(b)
(3, False, True)
>>> decode_raw("speed", b'{"speed": 12.5}', b"20000000")
(20000000, {'speed': 12.5})
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.batch import Batch

__all__ = [
    "FRAME_MAGIC",
    "FRAME_SCHEMA",
    "RAW_KINDS",
    "RAW_SCHEMAS",
    "Frame",
    "FrameError",
    "RawError",
    "decode_frame",
    "decode_raw",
    "decode_time",
    "encode_frame",
    "encode_time",
    "raw_columns",
]

FRAME_MAGIC = b"RSL1"
FRAME_SCHEMA = "roadstream.LinkFrame"
_ALIGN = 8

RAW_SCHEMAS = {"suspension": "roadstream.Suspension", "speed": "roadstream.Speed", "gps": "foxglove.LocationFix"}
RAW_KINDS = tuple(RAW_SCHEMAS)

# Columns each raw port emits, as the synthetic source does (optional ones are NaN when absent).
_RAW_FIELDS: dict[str, tuple[tuple[str, bool], ...]] = {
    "suspension": (("acc_sprung", True), ("acc_unsprung", True), ("deflection", False)),
    "speed": (("speed", True),),
    "gps": (("latitude", True), ("longitude", True), ("altitude", False)),
}


class FrameError(ValueError):
    """A link frame is malformed (bad magic, header or body length)."""


class RawError(ValueError):
    """A raw input message is malformed; the message says why."""


@dataclass(frozen=True)
class Frame:
    """A decoded link frame: ``batches`` in the order they were sent."""

    seq: int
    eos: bool = False
    reason: str = ""
    batches: Mapping[str, Batch] = field(default_factory=dict)


def _pad(n: int) -> int:
    return (-n) % _ALIGN


def _meta_json(meta: Mapping[str, object]) -> dict[str, Any]:
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError):
        return {}  # the link carries the columns; meta that is not JSON stays on the sender's side
    return dict(meta)


def encode_frame(seq: int, batches: Mapping[str, Batch], *, eos: bool = False, reason: str = "") -> bytes:
    """One link frame: ``seq``, every ``{port: Batch}`` of one sender step, an end-of-stream flag."""
    ports = []
    arrays: list[np.ndarray] = []
    for port, b in batches.items():
        cols = []
        arrays.append(np.ascontiguousarray(b.t_ns, dtype="<i8"))
        for name, col in b.data.items():
            a = np.asarray(col)
            le = a.dtype if a.dtype.byteorder == "|" else a.dtype.newbyteorder("<")
            arrays.append(np.ascontiguousarray(a, dtype=le))
            cols.append([name, le.str, list(a.shape[1:])])
        ports.append({"port": port, "rows": len(b), "columns": cols, "meta": _meta_json(b.meta)})
    header = json.dumps({"seq": int(seq), "eos": bool(eos), "reason": reason, "ports": ports},
                        separators=(",", ":")).encode()
    head_len = len(FRAME_MAGIC) + 4 + len(header)
    parts = [FRAME_MAGIC, struct.pack("<I", len(header)), header, b"\0" * _pad(head_len)]
    for a in arrays:
        raw = a.tobytes()
        parts.append(raw)
        parts.append(b"\0" * _pad(len(raw)))
    return b"".join(parts)


def decode_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Parse a link frame; raises :class:`FrameError` naming what is wrong."""
    buf = memoryview(bytes(data) if not isinstance(data, bytes) else data)
    if len(buf) < 8 or bytes(buf[:4]) != FRAME_MAGIC:
        raise FrameError(f"not a link frame: starts with {bytes(buf[:4])!r}, expected {FRAME_MAGIC!r}")
    (head_len,) = struct.unpack_from("<I", buf, 4)
    end = 8 + head_len
    if end > len(buf):
        raise FrameError(f"link frame header of {head_len} bytes overruns the {len(buf)}-byte frame")
    try:
        header = json.loads(bytes(buf[8:end]))
        seq = int(header["seq"])
        ports = header.get("ports", [])
    except (ValueError, KeyError, TypeError) as exc:
        raise FrameError(f"link frame header is not valid: {exc}") from None
    off = end + _pad(end)
    batches: dict[str, Batch] = {}

    def take(dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
        nonlocal off
        nbytes = dtype.itemsize * int(np.prod(shape, dtype=np.int64))
        if off + nbytes > len(buf):
            raise FrameError(f"link frame body ends at byte {len(buf)}, port {p.get('port')!r} needs "
                             f"{off + nbytes}")
        a = np.frombuffer(buf, dtype=dtype, count=nbytes // dtype.itemsize if dtype.itemsize else 0,
                          offset=off).reshape(shape)
        off += nbytes + _pad(nbytes)
        return a

    for p in ports:
        try:
            rows = int(p["rows"])
            t = take(np.dtype("<i8"), (rows,)).astype(np.int64)
            cols = {}
            for name, dt, dims in p["columns"]:
                cols[str(name)] = take(np.dtype(dt), (rows, *map(int, dims)))
            batches[str(p["port"])] = Batch(t, cols, p.get("meta") or {})
        except FrameError:
            raise
        except (ValueError, KeyError, TypeError) as exc:
            raise FrameError(f"link frame port {p.get('port') if isinstance(p, dict) else p!r}: {exc}") from None
    if off != len(buf):
        raise FrameError(f"link frame has {len(buf) - off} trailing bytes")
    return Frame(seq, bool(header.get("eos", False)), str(header.get("reason", "")), batches)


# ---- raw v1 input messages ---------------------------------------------------------------------
def encode_time(t_ns: int) -> bytes:
    """The attachment that carries a sample time: ASCII decimal integer nanoseconds."""
    return str(int(t_ns)).encode("ascii")


def decode_time(attachment: bytes | None) -> int | None:
    """Sample time from an attachment (``None`` when there is none); raises :class:`RawError` if garbled."""
    if attachment is None or len(attachment) == 0:
        return None
    try:
        text = attachment.decode("ascii").strip()
        if not text.lstrip("-").isdigit():
            raise ValueError
        return int(text)
    except (UnicodeDecodeError, ValueError):
        raise RawError(f"attachment {attachment[:40]!r} is not a sample time (ASCII decimal int ns)") from None


def _number(msg: Mapping[str, Any], name: str, required: bool) -> float:
    v = msg.get(name)
    if v is None:
        if required:
            raise RawError(f"field {name!r} is missing" if name not in msg else f"field {name!r} is null")
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RawError(f"field {name!r} = {v!r} is not a number")
    f = float(v)
    if not math.isfinite(f):
        raise RawError(f"field {name!r} = {v!r} is not finite")
    return f


def decode_raw(kind: str, payload: bytes, attachment: bytes | None) -> tuple[int, dict[str, float]]:
    """``(t_ns, {column: value})`` of one raw message of port ``kind``; raises :class:`RawError`.

    The payload must be the JSON of the v1 input schema of ``kind`` (``roadstream.Suspension``,
    ``roadstream.Speed``, ``foxglove.LocationFix``); unknown fields of a Suspension or Speed
    message are rejected, as their schemas do.
    """
    if kind not in _RAW_FIELDS:
        raise RawError(f"unknown raw stream {kind!r}; known: {list(RAW_KINDS)}")
    try:
        msg = json.loads(payload)
    except (UnicodeDecodeError, ValueError) as exc:
        raise RawError(f"payload is not JSON ({exc}): {bytes(payload[:40])!r}") from None
    if not isinstance(msg, dict):
        raise RawError(f"payload is a JSON {type(msg).__name__}, expected an object")
    fields = _RAW_FIELDS[kind]
    if kind != "gps":
        extra = sorted(set(msg) - {n for n, _ in fields})
        if extra:
            raise RawError(f"unknown fields {extra} for {RAW_SCHEMAS[kind]}")
    row = {name: _number(msg, name, required) for name, required in fields}
    t = decode_time(attachment)
    if t is None and kind == "gps" and isinstance(msg.get("timestamp"), dict):
        ts = msg["timestamp"]
        try:
            t = int(ts["sec"]) * 1_000_000_000 + int(ts["nsec"])
        except (KeyError, TypeError, ValueError):
            raise RawError(f"field 'timestamp' = {ts!r} is not {{sec, nsec}}") from None
    if t is None:
        raise RawError("no sample time: expected the attachment to hold int ns (ASCII decimal)")
    if t < 0:
        raise RawError(f"sample time {t} ns is negative")
    return t, row


def raw_columns(kind: str) -> tuple[str, ...]:
    """The columns a raw port's batches have (the synthetic source's)."""
    return tuple(n for n, _ in _RAW_FIELDS[kind])
