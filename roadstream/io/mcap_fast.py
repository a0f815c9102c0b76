"""Compiled MCAP record framing: the per-message work of reading and writing chunks, in bulk.

Python's ``mcap`` library builds one record object per message (11-20 us each, the replay's
ceiling before this module). The records inside a chunk have a fixed layout::

    opcode u8 | length u64 | channel_id u16 | sequence u32 | log_time u64 | publish_time u64 | data

so a chunk's records can be walked, and written, by one compiled loop each. This module holds
those loops and the JSON helpers that decode a chunk's payloads of one topic in one call; the
file-level records (header, schemas, channels, chunk and summary records) stay with the
``mcap`` library's record classes (:mod:`roadstream.io.mcap_io` writes, :mod:`roadstream.io.mcap_source`
reads).

>>> cid = np.array([1, 2], np.uint16); t = np.array([10, 20], np.int64)
>>> records, offsets = pack_messages(cid, np.zeros(2, np.uint32), t, [b'{"a":1}', b'{"a":2.5}'])
>>> scan = scan_records(records)
>>> scan.channel_id.tolist(), scan.log_time.tolist(), [bytes(p) for p in scan.payloads()]
([1, 2], [10, 20], [b'{"a":1}', b'{"a":2.5}'])
>>> float_column(json_rows(scan.raw, scan.data_start, scan.data_len), "a").tolist()
[1.0, 2.5]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numba as nb
import numpy as np

from .jsoncodec import loads

__all__ = ["MAGIC", "MESSAGE_OPCODE", "MESSAGE_HEADER", "RecordScan", "scan_records", "pack_messages", "pack_records",
           "json_rows", "float_column", "nullable_float_column", "Field", "float_field", "token_field",
           "json_objects", "Packed", "interleave"]

MAGIC = b"\x89MCAP0\r\n"  # the file's first and last 8 bytes
MESSAGE_OPCODE = 0x05
MESSAGE_HEADER = 31  # opcode 1 + length 8 + channel 2 + sequence 4 + log_time 8 + publish_time 8


@nb.njit(cache=True, nogil=True)
def _u64(buf, p):  # pragma: no cover - compiled
    v = np.int64(0)
    for k in range(8):
        v |= np.int64(buf[p + k]) << (8 * k)
    return v


@nb.njit(cache=True, nogil=True)
def _scan(buf):  # pragma: no cover - compiled
    n = buf.shape[0]
    count = 0
    pos = 0
    end = 0  # bytes of complete records
    while pos + 9 <= n:
        length = _u64(buf, pos + 1)
        # length is a u64 read as int64: >= 2**63 is negative; compare without adding (no overflow)
        if length < 0 or length > n - pos - 9:
            break
        count += 1
        pos += 9 + length
        end = pos
    op = np.empty(count, np.uint8)
    start = np.empty(count, np.int64)
    rec_len = np.empty(count, np.int64)
    cid = np.full(count, -1, np.int32)
    log_time = np.zeros(count, np.int64)
    pos = 0
    for i in range(count):
        length = _u64(buf, pos + 1)
        op[i] = buf[pos]
        start[i] = pos
        rec_len[i] = length
        if buf[pos] == 0x05 and length >= 22:
            cid[i] = np.int32(buf[pos + 9]) | (np.int32(buf[pos + 10]) << 8)
            log_time[i] = _u64(buf, pos + 15)
        pos += 9 + length
    return op, start, rec_len, cid, log_time, end


@dataclass(frozen=True)
class RecordScan:
    """The records of one chunk's uncompressed data. ``channel_id``/``log_time``/``data_start``/``data_len``
    are the Message records only (file order); ``other`` lists (opcode, start, length) of the rest
    (schemas, channels); ``complete`` is False when the data ends inside a record (or a record's
    length runs past the data: the scan stops there, at byte ``end``). ``log_time`` is the u64 field
    read as int64: a value >= 2**63 comes back negative, which the reader rejects per chunk."""

    raw: np.ndarray
    channel_id: np.ndarray
    log_time: np.ndarray
    data_start: np.ndarray
    data_len: np.ndarray
    other: list[tuple[int, int, int]]
    complete: bool
    end: int = -1  # bytes of complete records (the offset of the record that does not fit, if any)

    def __len__(self) -> int:
        return int(self.channel_id.size)

    def select(self, keep: np.ndarray) -> RecordScan:
        """The same scan with only the Message records where ``keep`` is True."""
        return RecordScan(self.raw, self.channel_id[keep], self.log_time[keep], self.data_start[keep],
                          self.data_len[keep], self.other, self.complete, self.end)

    def payloads(self, index: np.ndarray | None = None) -> list[memoryview]:
        mv = memoryview(self.raw)
        idx = range(len(self)) if index is None else index.tolist()
        s, n = self.data_start, self.data_len
        return [mv[s[i]:s[i] + n[i]] for i in idx]


def scan_records(data: bytes | bytearray | memoryview | np.ndarray) -> RecordScan:
    """Walk a chunk's records (one compiled pass); Message records come back as arrays."""
    raw = data if isinstance(data, np.ndarray) else np.frombuffer(data, np.uint8)
    op, start, rec_len, cid, log_time, end = _scan(raw)
    msg = (op == MESSAGE_OPCODE) & (cid >= 0)
    other = [(int(o), int(s), int(n)) for o, s, n in zip(op[~msg], start[~msg], rec_len[~msg], strict=True)]
    return RecordScan(raw, cid[msg].astype(np.uint16), log_time[msg], start[msg] + MESSAGE_HEADER,
                      rec_len[msg] - (MESSAGE_HEADER - 9), other, bool(end == raw.shape[0]), int(end))


@nb.njit(cache=True, nogil=True)
def _pack(cid, seq, log_time, pub_time, data, data_off, data_len, out, rec_off):  # pragma: no cover - compiled
    pos = 0
    for i in range(cid.shape[0]):
        rec_off[i] = pos
        length = np.int64(22) + data_len[i]
        out[pos] = 0x05
        for k in range(8):
            out[pos + 1 + k] = (length >> (8 * k)) & 0xFF
        c = np.int64(cid[i])
        out[pos + 9] = c & 0xFF
        out[pos + 10] = (c >> 8) & 0xFF
        s = np.int64(seq[i])
        for k in range(4):
            out[pos + 11 + k] = (s >> (8 * k)) & 0xFF
        t = log_time[i]
        p = pub_time[i]
        for k in range(8):
            out[pos + 15 + k] = (t >> (8 * k)) & 0xFF
            out[pos + 23 + k] = (p >> (8 * k)) & 0xFF
        pos += 31
        o = data_off[i]
        for k in range(data_len[i]):
            out[pos + k] = data[o + k]
        pos += data_len[i]


def pack_messages(channel_id: np.ndarray, sequence: np.ndarray, log_time: np.ndarray,
                  payloads: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Message records for ``payloads`` (in the given order, publish_time = log_time) as one uint8 array, and
    each record's offset in it (:func:`pack_records` on the payloads joined)."""
    n = len(payloads)
    lens = np.fromiter(map(len, payloads), np.int64, count=n)
    offs = np.zeros(n, np.int64)
    if n > 1:
        np.cumsum(lens[:-1], out=offs[1:])
    return pack_records(channel_id, sequence, log_time, np.frombuffer(b"".join(payloads), np.uint8), offs, lens)


# byte classes for the payload check: 1 quote, 2 backslash, 3 opening bracket, 4 closing bracket
_JSON_CLASS = np.zeros(256, np.uint8)
_JSON_CLASS[0x22], _JSON_CLASS[0x5C] = 1, 2
_JSON_CLASS[[0x7B, 0x5B]] = 3
_JSON_CLASS[[0x7D, 0x5D]] = 4


@nb.njit(cache=True, nogil=True)
def _join(buf, start, length, out, cls):  # pragma: no cover - compiled
    # "[p0,p1,...]"; False unless every payload is self-contained: outside any string at its end,
    # its brackets never closing more than it opened and all closed at its end (see json_rows)
    pos = 1
    out[0] = 0x5B  # [
    for i in range(start.shape[0]):
        if i:
            out[pos] = 0x2C  # ,
            pos += 1
        s = start[i]
        n = length[i]
        if s < 0 or n < 0 or s + n > buf.shape[0]:
            raise ValueError("json_rows: a payload lies outside the data")
        for q in range(n):  # not a slice assignment: its shape check compiles numba's string formatting (seconds)
            out[pos + q] = buf[s + q]
        pos += n
        depth = 0
        in_str = False
        k = s
        e = s + n
        while k < e:
            c = cls[buf[k]]
            if c != 0:
                if in_str:
                    if c == 2:  # an escape: skip the next byte
                        k += 1
                    elif c == 1:
                        in_str = False
                elif c == 1:
                    in_str = True
                elif c == 3:
                    depth += 1
                elif c == 4:
                    depth -= 1
                    if depth < 0:
                        return False
            k += 1
        if in_str or depth != 0:
            return False
    out[pos] = 0x5D  # ]
    return True


def json_rows(raw: np.ndarray, start: np.ndarray, length: np.ndarray) -> list[Any] | None:
    """The JSON payloads at ``raw[start:start+length]`` decoded in one call (as one JSON array);
    None unless each payload is, on its own, one valid strict JSON value (the caller then decodes
    them one by one and names the bad ones).

    Joining alone is not enough: ``{"a":1},{"a":2`` and ``"x":3}`` are both invalid, yet join into a
    valid two-element array. So the join also checks, per payload and in the same compiled pass,
    that it ends outside any string with all its brackets closed and none closed that it did not
    open. Then every comma the join inserts sits at the array's top level, each payload holds at
    least one top-level value (an empty one makes the array invalid) and the element count equals
    the payload count only if each holds exactly one."""
    n = int(start.size)
    if n == 0:
        return []
    out = np.empty(int(length.sum()) + n + 1, np.uint8)
    if not _join(raw, np.asarray(start, np.int64), np.asarray(length, np.int64), out, _JSON_CLASS):
        return None
    try:
        rows = loads(out.tobytes())
    except (ValueError, RecursionError):
        return None
    return rows if isinstance(rows, list) and len(rows) == n else None


_NUMERIC = {float, int}


def float_column(rows: list[Any], key: str) -> np.ndarray | None:
    """``[row[key] for row in rows]`` as float64, or None unless every row is a dict holding a plain
    number (not bool, not null) at ``key`` (the caller then takes the checked path)."""
    try:
        vals = [r[key] for r in rows]
    except (KeyError, TypeError, IndexError):
        return None
    if not set(map(type, vals)) <= _NUMERIC:
        return None
    try:
        return np.array(vals, np.float64)
    except OverflowError:
        return None


def nullable_float_column(rows: list[Any], key: str) -> np.ndarray:
    """As :func:`float_column`, with null, missing or non-numbers -> NaN (for optional data such as truth)."""
    col = float_column(rows, key)
    if col is not None:
        return col
    out = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        v = r.get(key) if isinstance(r, dict) else None
        if type(v) in _NUMERIC:
            out[i] = v
    return out


# -- columnar JSON encoding ---------------------------------------------------------------------
@nb.njit(cache=True, nogil=True)
def _split_flat(buf, off, length):  # pragma: no cover - compiled
    # buf = "[a,b,c]" of numbers/null (no strings, no nesting): element i -> buf[off[i]:off[i]+length[i]]
    n = off.shape[0]
    i = 0
    start = 1
    for p in range(1, buf.shape[0]):
        c = buf[p]
        if c == 0x2C or c == 0x5D:  # , ]
            if i < n:
                off[i] = start
                length[i] = p - start
            i += 1
            start = p + 1
    return i


@dataclass(frozen=True)
class Field:
    """One JSON value per row: the bytes ``buf[off[i]:off[i] + length[i]]``."""

    buf: np.ndarray
    off: np.ndarray
    length: np.ndarray


def float_field(values: np.ndarray) -> Field:
    """Numbers as JSON (shortest round-trip repr, as orjson writes a float; NaN and inf -> null)."""
    import orjson

    x = np.ascontiguousarray(values, np.float64)
    buf = np.frombuffer(orjson.dumps(x, option=orjson.OPT_SERIALIZE_NUMPY), np.uint8)
    off = np.empty(x.size, np.int64)
    length = np.empty(x.size, np.int64)
    if x.size and _split_flat(buf, off, length) != x.size:  # pragma: no cover - orjson wrote something else
        raise ValueError("float_field: unexpected JSON from orjson")
    return Field(buf, off, length)


def token_field(tokens: Sequence[bytes], index: np.ndarray) -> Field:
    """Row i is ``tokens[index[i]]`` (pre-encoded JSON such as b'"A"', b'true', b'null')."""
    buf = np.frombuffer(b"".join(tokens), np.uint8)
    lens = np.array([len(t) for t in tokens], np.int64)
    offs = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    idx = np.asarray(index, np.int64)
    return Field(buf, offs[idx], lens[idx])


@nb.njit(cache=True, nogil=True)
def _assemble(consts, c_off, c_len, bufs, f_off, f_len, out, m_off, m_len):  # pragma: no cover - compiled
    # row i = const[0] field[0][i] const[1] field[1][i] ... const[P]
    n_fields = f_off.shape[0]
    pos = 0
    for i in range(f_off.shape[1]):
        m_off[i] = pos
        for p in range(n_fields + 1):
            s = c_off[p]
            for k in range(c_len[p]):
                out[pos + k] = consts[s + k]
            pos += c_len[p]
            if p < n_fields:
                s = f_off[p, i]
                for k in range(f_len[p, i]):
                    out[pos + k] = bufs[s + k]
                pos += f_len[p, i]
        m_len[i] = pos - m_off[i]


def json_objects(keys: Sequence[str], fields: Sequence[Field]) -> Field:
    """``{"k0":v0,"k1":v1,...}`` per row, byte for byte what ``orjson.dumps(dict)`` writes for the same values."""
    import orjson

    n = int(fields[0].off.size) if fields else 0
    consts = [b"{" + orjson.dumps(keys[0]) + b":"] + [b"," + orjson.dumps(k) + b":" for k in keys[1:]] + [b"}"]
    c = np.frombuffer(b"".join(consts), np.uint8)
    c_len = np.array([len(x) for x in consts], np.int64)
    c_off = np.concatenate([[0], np.cumsum(c_len)[:-1]]).astype(np.int64)
    bases = np.cumsum([0] + [f.buf.size for f in fields[:-1]]).astype(np.int64)
    bufs = np.concatenate([f.buf for f in fields]) if fields else np.empty(0, np.uint8)
    f_off = np.empty((len(fields), n), np.int64)
    f_len = np.empty((len(fields), n), np.int64)
    for p, f in enumerate(fields):
        f_off[p] = f.off + bases[p]
        f_len[p] = f.length
    total = int(c_len.sum()) * n + int(f_len.sum())
    out = np.empty(total, np.uint8)
    m_off = np.empty(n, np.int64)
    m_len = np.empty(n, np.int64)
    _assemble(c, c_off, c_len, bufs, f_off, f_len, out, m_off, m_len)
    return Field(out, m_off, m_len)


@dataclass(frozen=True)
class Packed:
    """Encoded messages in write order: ``topics[topic[i]]``, ``t_ns[i]``, payload ``buf[off[i]:off[i]+length[i]]``."""

    topics: tuple[str, ...]
    topic: np.ndarray
    t_ns: np.ndarray
    buf: np.ndarray
    off: np.ndarray
    length: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.size)

    def payloads(self) -> list[bytes]:
        b = self.buf.tobytes()
        return [b[o:o + n] for o, n in zip(self.off.tolist(), self.length.tolist(), strict=True)]


def interleave(topics: Sequence[str], t_ns: np.ndarray, per_topic: Sequence[Field]) -> Packed:
    """Row i of every topic, then row i + 1 ... (the order a per-row encoder writes them in)."""
    k = len(per_topic)
    n = int(np.asarray(t_ns).size)
    bases = np.cumsum([0] + [f.buf.size for f in per_topic[:-1]]).astype(np.int64)
    buf = np.concatenate([f.buf for f in per_topic]) if per_topic else np.empty(0, np.uint8)
    off = (np.stack([f.off + b for f, b in zip(per_topic, bases, strict=True)], axis=1).reshape(-1) if k
           else np.empty(0, np.int64))
    length = np.stack([f.length for f in per_topic], axis=1).reshape(-1) if k else np.empty(0, np.int64)
    return Packed(tuple(topics), np.tile(np.arange(k, dtype=np.int64), n), np.repeat(np.asarray(t_ns, np.int64), k),
                  buf, off, length)


def pack_records(channel_id: np.ndarray, sequence: np.ndarray, log_time: np.ndarray, data: np.ndarray,
                 off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Message records (publish_time = log_time) as one uint8 array, payload i being
    ``data[off[i]:off[i] + length[i]]``, and each record's offset in it."""
    n = int(length.size)
    out = np.empty(int(length.sum()) + MESSAGE_HEADER * n, np.uint8)
    rec_off = np.empty(n, np.int64)
    t = np.asarray(log_time, np.int64)
    _pack(np.asarray(channel_id, np.int64), np.asarray(sequence, np.int64), t, t, data,
          np.asarray(off, np.int64), np.asarray(length, np.int64), out, rec_off)
    return out, rec_off


def warm_up() -> None:
    """Call every compiled function here once on tiny inputs (loads their cached code at open, not mid-stream)."""
    cid = np.array([1], np.uint16)
    t = np.array([0], np.int64)
    records, _ = pack_messages(cid, np.zeros(1, np.uint32), t, [b'{"x":1.0}'])
    scan = scan_records(records)
    json_rows(scan.raw, scan.data_start, scan.data_len)
    json_objects(["x"], [float_field(np.array([1.0]))])
