"""Link frames at fleet rates: decode with a cached layout, encode estimate frames with a cached header.

:func:`~roadstream.io.zenoh_codec.decode_frame` parses a frame's JSON header every time
(about 90 us a frame). The header of a sender's frames repeats frame after frame except for
``seq``: ``encode_frame`` writes ``{"seq":<int>,`` first, then the rest (ports, rows, columns,
meta), which is the same while the layout is. :class:`FrameDecoder` caches the *layout*
(every array's offset, dtype and shape, the flags and meta) keyed by the header bytes after
``seq`` (and the ``stream`` id right after it, when there is one: every sender's frames share
one layout) and the frame length, so a known frame costs a dict lookup and a few
``np.frombuffer`` views (:meth:`FrameDecoder.read` gives seq, stream id and layout). Frames it
has not seen, or that are not in ``encode_frame``'s canonical form, go through
``decode_frame`` itself, so the result, including the :class:`FrameError` of a bad frame, is
exactly ``decode_frame``'s (tests/fleet/test_ingest.py checks both).

:class:`EstimateEncoder` writes the frames :func:`encode_frame` would for one port of float64
columns (plus t_ns int64) from (rows, lanes) tables, with the header text cached per row count.

>>> import numpy as np
>>> from roadstream.core.batch import Batch
>>> from roadstream.io.zenoh_codec import encode_frame, decode_frame
>>> b = Batch(np.array([0, 10_000_000]), {"x": np.array([0.5, np.nan])})
>>> dec = FrameDecoder()
>>> f = dec.decode(encode_frame(3, {"out": b}))
>>> g = dec.decode(encode_frame(4, {"out": b}))   # the cached layout
>>> f.seq, g.seq, g.batches["out"].equals(decode_frame(encode_frame(4, {"out": b})).batches["out"])
(3, 4, True)
"""

from __future__ import annotations

import copy
import json
import math
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.batch import Batch
from .zenoh_codec import FRAME_MAGIC, Frame, FrameError, decode_frame, header_fields, port_fields

__all__ = ["EstimateEncoder", "FrameDecoder", "FrameLayout", "PortLayout"]

_ALIGN = 8
_PREFIX = b'{"seq":'
_P0 = 8 + len(_PREFIX)  # where seq's digits start in the frame
_INT = re.compile(rb"-?(?:0|[1-9][0-9]{0,18})")  # up to 19 digits: int() stays cheap; the range is checked
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
_STREAM_KEY = b',"stream":"'
_STREAM = re.compile(rb"[A-Za-z0-9_.:-]{1,64}")


def _pad(n: int) -> int:
    return (-n) % _ALIGN


@dataclass(frozen=True)
class PortLayout:
    """One port of a layout: ``rows``, t_ns at byte ``t_off``, ``columns`` = (name, dtype, shape, offset)."""

    port: str
    rows: int
    t_off: int
    columns: tuple[tuple[str, np.dtype, tuple[int, ...], int], ...]
    meta: Mapping[str, Any]
    names: tuple[str, ...]  # the batch's column names (dict order, duplicates collapsed)

    def batch(self, data: bytes) -> Batch:
        """The port's Batch from a frame of this layout (views into ``data``, as decode_frame makes)."""
        t = np.frombuffer(data, np.dtype("<i8"), self.rows, self.t_off).astype(np.int64)
        cols = {}
        for name, dt, shape, off in self.columns:
            cols[name] = np.frombuffer(data, dt, math.prod(shape), off).reshape(shape)
        return Batch(t, cols, copy.deepcopy(self.meta) if self.meta else {})


@dataclass(frozen=True)
class FrameLayout:
    """What a frame's header says, except ``seq``: flags, and every port's array offsets."""

    size: int
    eos: bool
    reason: str
    ports: tuple[PortLayout, ...]

    def port(self, name: str) -> PortLayout | None:
        p = None
        for q in self.ports:  # a repeated port name: the last one wins, as in decode_frame's dict
            if q.port == name:
                p = q
        return p

    def frame(self, seq: int, data: bytes, stream: str = "") -> Frame:
        return Frame(seq, self.eos, self.reason, {p.port: p.batch(data) for p in self.ports}, stream)


def _layout_of(header: dict[str, Any], end: int, size: int) -> FrameLayout:
    """The layout decode_frame walks for ``header`` (known to decode) in a frame of ``size`` bytes."""
    _, eos, reason, _, hports = header_fields(header)
    off = end + _pad(end)
    ports = []
    for p in hports:
        port, rows, columns, meta = port_fields(p)
        t_off = off
        off += rows * 8 + _pad(rows * 8)
        cols = []
        names: dict[str, None] = {}
        for name, dtype, dims in columns:
            shape = (rows, *dims)
            nbytes = dtype.itemsize * math.prod(shape)
            cols.append((name, dtype, shape, off))
            names[name] = None
            off += nbytes + _pad(nbytes)
        ports.append(PortLayout(port, rows, t_off, tuple(cols), meta, tuple(names)))
    if off != size:  # cannot happen for a frame decode_frame accepted
        raise FrameError(f"link frame layout ends at byte {off}, the frame has {size}")
    return FrameLayout(size, eos, reason, tuple(ports))


class FrameDecoder:
    """decode_frame with the header layout cached (see the module doc); ``hits``/``misses`` count lookups."""

    def __init__(self, max_layouts: int = 4096) -> None:
        self.max_layouts = int(max_layouts)
        self._cache: dict[tuple[bytes, int], FrameLayout] = {}
        self.hits = 0
        self.misses = 0

    def layout(self, data: bytes | bytearray | memoryview) -> tuple[int, FrameLayout, bytes]:
        """``(seq, layout, data as bytes)``; raises :class:`FrameError` exactly as decode_frame does."""
        seq, _, lay, data = self.read(data)
        return seq, lay, data

    def read(self, data: bytes | bytearray | memoryview) -> tuple[int, str, FrameLayout, bytes]:
        """``(seq, stream id, layout, data as bytes)``; raises :class:`FrameError` (only) as decode_frame does.

        The layout is shared by every frame whose header differs only in ``seq`` and ``stream``
        (written first, in encode_frame's order), so many senders of one layout cost one entry.
        """
        if type(data) is not bytes:
            data = bytes(data)
        n = len(data)
        if n >= _P0 and data[:4] == FRAME_MAGIC and data.startswith(_PREFIX, 8):
            end = 8 + int.from_bytes(data[4:8], "little")
            j = data.find(b",", _P0, end) if end <= n else -1
            if j > 0:
                k, stream = j, ""
                if data.startswith(_STREAM_KEY, j):
                    s0 = j + len(_STREAM_KEY)
                    k = data.find(b'"', s0, end) + 1
                    sid = data[s0:k - 1] if k > 0 else b""
                    stream = sid.decode("ascii") if _STREAM.fullmatch(sid) else None  # type: ignore[assignment]
                lay = self._cache.get((data[k:end], n)) if stream is not None and k > 0 else None
                if lay is not None:
                    digits = data[_P0:j]
                    if _INT.fullmatch(digits):
                        seq = int(digits)
                        if _INT64_MIN <= seq <= _INT64_MAX:
                            self.hits += 1
                            return seq, stream, lay, data
        return self._miss(data)

    def decode(self, data: bytes | bytearray | memoryview) -> Frame:
        """The :class:`Frame` decode_frame(data) gives (same batches, same errors)."""
        seq, stream, lay, data = self.read(data)
        return lay.frame(seq, data, stream)

    def _miss(self, data: bytes) -> tuple[int, str, FrameLayout, bytes]:
        self.misses += 1
        frame = decode_frame(data)  # the reference: raises FrameError on anything wrong
        n = len(data)
        end = 8 + struct.unpack_from("<I", data, 4)[0]
        header = json.loads(data[8:end])
        lay = _layout_of(header, end, n)
        if data.startswith(_PREFIX, 8):
            j = data.find(b",", _P0, end)
            if j > 0 and _INT.fullmatch(data[_P0:j]):
                k, sid = j, b""
                if data.startswith(_STREAM_KEY, j):
                    s0 = j + len(_STREAM_KEY)
                    k = data.find(b'"', s0, end) + 1
                    sid = data[s0:k - 1] if k > 0 else b""
                rest = data[k:end] if k > 0 else b""
                # cache only if seq and stream are where the fast path reads them and the rest never
                # overrides them (a repeated key): then they are the digits and the id read there
                same = k > 0 and (sid == b"" or _STREAM.fullmatch(sid) is not None)
                if same:
                    try:
                        for v, w in ((b"0", b"a"), (b"1", b"b")):
                            h = json.loads(_PREFIX + v + (_STREAM_KEY + w + b'"' if sid else b"") + rest)
                            same = same and h.get("seq") == int(v) and h.get("stream", "") == (w.decode() if sid
                                                                                              else "")
                    except (ValueError, RecursionError):
                        same = False
                if same:
                    if len(self._cache) >= self.max_layouts:
                        self._cache.clear()
                    self._cache[(rest, n)] = lay
        return frame.seq, frame.stream, lay, data


class EstimateEncoder:
    """encode_frame(seq, {port: Batch(t, cols)}) for float64 columns from (rows, lanes) tables, header cached.

    ``frames(seqs, lanes, n, t, cols)`` gives the frames of the lanes ``lanes`` (each with ``n``
    rows: ``t[:n, lane]`` and ``cols[name][:n, lane]`` in ``columns`` order), byte for byte what
    encode_frame gives; ``eos(seq, reason)`` an end frame.
    """

    def __init__(self, columns: Sequence[str], port: str = "estimate") -> None:
        self.columns = tuple(columns)
        self.port = port
        self._suffix: dict[int, bytes] = {}

    def _suf(self, n: int) -> bytes:
        s = self._suffix.get(n)
        if s is None:
            ports = [{"port": self.port, "rows": n, "columns": [[c, "<f8", []] for c in self.columns], "meta": {}}]
            h = json.dumps({"seq": 0, "eos": False, "reason": "", "ports": ports}, separators=(",", ":")).encode()
            assert h.startswith(_PREFIX + b"0,")
            s = self._suffix[n] = h[len(_PREFIX) + 1:]
        return s

    def frames(self, seqs: Sequence[int], lanes: np.ndarray, n: int, t: np.ndarray,
               cols: Mapping[str, np.ndarray]) -> list[bytes]:
        k = len(lanes)
        body = np.empty((k, 1 + len(self.columns), n), "<f8")
        body.view("<i8")[:, 0, :] = t[:n, lanes].T
        for j, c in enumerate(self.columns):
            body[:, j + 1, :] = cols[c][:n, lanes].T
        suf = self._suf(n)
        out = []
        for i in range(k):
            h = b"%s%d%s" % (_PREFIX, seqs[i], suf)
            hl = len(h)
            out.append(b"".join((FRAME_MAGIC, hl.to_bytes(4, "little"), h, b"\0" * _pad(8 + hl), body[i].tobytes())))
        return out

    @staticmethod
    def eos(seq: int, reason: str = "end_of_stream") -> bytes:
        from .zenoh_codec import encode_frame

        return encode_frame(seq, {}, eos=True, reason=reason)
