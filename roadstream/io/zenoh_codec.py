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
              "stream": "a1b2c3",            # optional: the sender's stream id (epoch), chosen anew at each
                                             # stream start; a receiver ignores end frames of another stream
              "eos": false,                  # true on the last frame: the sender's stream ended
              "reason": "",                  # why it ended (eos frames only)
              "ports": [{"port": "estimate", "rows": 1000,
                         "columns": [["acc_sprung", "<f8", []], ...],   # name, numpy dtype, extra dims
                         "meta": {}}]}       # the batch's meta, when it is JSON

For each port in header order the body holds ``t_ns`` (``rows`` little-endian int64), then
each column in the listed order (little-endian, C order, shape ``(rows, *dims)``). One frame
is one step of the sender (every port it got at once), so the receiver keeps the grouping.

:func:`decode_frame` accepts only well-formed frames and raises :class:`FrameError` (and
nothing else) for anything else, whatever the bytes: a header over ``MAX_HEADER_BYTES``,
nested too deep, not an object; ``seq`` not an int64; ``eos`` not a bool; ``stream`` not
1-64 characters of ``[A-Za-z0-9_.:-]``; a port, column name, dtype (numeric: b, i, u, f;
no zero-size, structured or sub-array dtypes) or dim of the wrong type; a negative row
count or dim; a body shorter or longer than the header says. A decoded frame's arrays are
views into its bytes, so decoding never allocates more than the frame's size.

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
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.batch import Batch

__all__ = [
    "FRAME_MAGIC",
    "FRAME_SCHEMA",
    "MAX_HEADER_BYTES",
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
MAX_HEADER_BYTES = 1 << 20  # a longer header is refused before it is parsed
_ALIGN = 8
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
_STREAM_RE = re.compile(r"[A-Za-z0-9_.:-]{1,64}")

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
    stream: str = ""  # the sender's stream id ("" when the sender gives none)


def _pad(n: int) -> int:
    return (-n) % _ALIGN


def _meta_json(meta: Mapping[str, object]) -> dict[str, Any]:
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError):
        return {}  # the link carries the columns; meta that is not JSON stays on the sender's side
    return dict(meta)


def encode_frame(seq: int, batches: Mapping[str, Batch], *, eos: bool = False, reason: str = "",
                 stream: str = "") -> bytes:
    """One link frame: ``seq``, every ``{port: Batch}`` of one sender step, an end-of-stream flag.

    ``stream``: the sender's stream id (epoch), e.g. ``secrets.token_hex(8)`` chosen when its stream
    starts; written right after ``seq`` when given (no key when empty, so the bytes stay as before).
    """
    if stream and not _STREAM_RE.fullmatch(stream):
        raise ValueError(f"encode_frame: stream id {stream!r}: 1-64 characters of A-Z a-z 0-9 _ . : -")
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
    head: dict[str, Any] = {"seq": int(seq)}
    if stream:
        head["stream"] = stream
    head.update(eos=bool(eos), reason=reason, ports=ports)
    header = json.dumps(head, separators=(",", ":")).encode()
    head_len = len(FRAME_MAGIC) + 4 + len(header)
    parts = [FRAME_MAGIC, struct.pack("<I", len(header)), header, b"\0" * _pad(head_len)]
    for a in arrays:
        raw = a.tobytes()
        parts.append(raw)
        parts.append(b"\0" * _pad(len(raw)))
    return b"".join(parts)


def _int(v: Any, what: str, lo: int = _INT64_MIN) -> int:
    if type(v) is not int or not lo <= v <= _INT64_MAX:
        raise FrameError(f"link frame {what} = {_short(v)} is not an integer in [{lo}, 2^63)")
    return v


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _dtype(dt: Any, where: str) -> np.dtype:
    """A column's dtype from the header: numeric (b, i, u, f), plain, non-zero size; else FrameError."""
    try:
        if type(dt) is not str or len(dt) > 16:
            raise TypeError("not a dtype string")
        dtype = np.dtype(dt)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FrameError(f"link frame {where}: dtype {_short(dt)} is not valid: {exc}") from None
    if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None or dtype.itemsize == 0:
        raise FrameError(f"link frame {where}: dtype {_short(dt)} is not a plain numeric dtype")
    return dtype


def header_fields(header: Any) -> tuple[int, bool, str, str, list[Any]]:
    """``(seq, eos, reason, stream, ports)`` of a parsed header; FrameError naming the field if malformed."""
    if type(header) is not dict:
        raise FrameError(f"link frame header is not valid: a JSON {type(header).__name__}, expected an object")
    if "seq" not in header:
        raise FrameError("link frame header is not valid: 'seq'")
    seq = _int(header["seq"], "field 'seq'")
    eos = header.get("eos", False)
    if type(eos) is not bool:
        raise FrameError(f"link frame field 'eos' = {_short(eos)} is not a boolean")
    reason = header.get("reason", "")
    if type(reason) is not str:
        raise FrameError(f"link frame field 'reason' = {_short(reason)} is not a string")
    stream = header.get("stream", "")
    if type(stream) is not str or (stream and not _STREAM_RE.fullmatch(stream)):
        raise FrameError(f"link frame field 'stream' = {_short(stream)} is not 1-64 characters of "
                         "A-Z a-z 0-9 _ . : -")
    ports = header.get("ports", [])
    if type(ports) is not list:
        raise FrameError(f"link frame field 'ports' = {_short(ports)} is not a list")
    return seq, eos, reason, stream, ports


def port_fields(p: Any) -> tuple[str, int, list[tuple[str, np.dtype, tuple[int, ...]]], dict[str, Any]]:
    """``(port, rows, [(column, dtype, dims)], meta)`` of one header port; FrameError if malformed."""
    if type(p) is not dict:
        raise FrameError(f"link frame port {_short(p)}: not an object")
    port = p.get("port")
    if type(port) is not str:
        raise FrameError(f"link frame port {_short(port)}: field 'port' is not a string")
    if "rows" not in p:
        raise FrameError(f"link frame port {port!r}: 'rows'")
    rows = _int(p["rows"], f"port {port!r} field 'rows'", 0)
    columns = p.get("columns")
    if type(columns) is not list:
        raise FrameError(f"link frame port {port!r}: field 'columns' = {_short(columns)} is not a list")
    cols = []
    for c in columns:
        if type(c) is not list or len(c) != 3 or type(c[0]) is not str or type(c[2]) is not list or len(c[2]) > 8:
            raise FrameError(f"link frame port {port!r}: column {_short(c)} is not [name, dtype, dims (up to 8)]")
        where = f"port {port!r} column {c[0]!r}"
        dims = tuple(_int(d, f"{where} dim", 0) for d in c[2])
        cols.append((c[0], _dtype(c[1], where), dims))
    meta = p.get("meta")
    if meta is None:
        meta = {}
    if type(meta) is not dict:
        raise FrameError(f"link frame port {port!r}: field 'meta' = {_short(meta)} is not an object")
    return port, rows, cols, meta


def decode_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Parse a link frame; raises :class:`FrameError` (only) naming what is wrong."""
    buf = memoryview(bytes(data) if not isinstance(data, bytes) else data)
    if len(buf) < 8 or bytes(buf[:4]) != FRAME_MAGIC:
        raise FrameError(f"not a link frame: starts with {bytes(buf[:4])!r}, expected {FRAME_MAGIC!r}")
    (head_len,) = struct.unpack_from("<I", buf, 4)
    end = 8 + head_len
    if end > len(buf):
        raise FrameError(f"link frame header of {head_len} bytes overruns the {len(buf)}-byte frame")
    if head_len > MAX_HEADER_BYTES:
        raise FrameError(f"link frame header of {head_len} bytes is over the limit of {MAX_HEADER_BYTES}")
    try:
        header = json.loads(bytes(buf[8:end]))
    except (ValueError, RecursionError) as exc:  # RecursionError: nested too deep
        raise FrameError(f"link frame header is not valid: {type(exc).__name__}: {str(exc)[:200]}") from None
    seq, eos, reason, stream, ports = header_fields(header)
    off = end + _pad(end)
    batches: dict[str, Batch] = {}
    n = len(buf)

    def take(dtype: np.dtype, shape: tuple[int, ...], port: str) -> np.ndarray:
        nonlocal off
        count = math.prod(shape)  # Python ints: no overflow
        nbytes = dtype.itemsize * count
        if off + nbytes > n:
            raise FrameError(f"link frame body ends at byte {n}, port {port!r} needs {off + nbytes}")
        try:
            a = np.frombuffer(buf, dtype=dtype, count=count, offset=off).reshape(shape)
        except ValueError as exc:  # e.g. an empty column of an absurd shape
            raise FrameError(f"link frame port {port!r}: shape {shape}: {exc}") from None
        off += nbytes + _pad(nbytes)
        return a

    for p in ports:
        port, rows, columns, meta = port_fields(p)
        t = take(np.dtype("<i8"), (rows,), port).astype(np.int64)
        cols = {}
        for name, dtype, dims in columns:
            cols[name] = take(dtype, (rows, *dims), port)
        try:
            batches[port] = Batch(t, cols, meta)
        except (ValueError, TypeError) as exc:
            raise FrameError(f"link frame port {port!r}: {exc}") from None
    if off != n:
        raise FrameError(f"link frame has {n - off} trailing bytes")
    return Frame(seq, eos, reason, batches, stream)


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
