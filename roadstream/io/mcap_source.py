"""MCAP replay source: the v1 contract, or any recording through a topic/field mapping.

Messages are replayed in ``log_time`` order (a k-way merge over the chunks, which are
loaded one at a time, so big files stream in bounded memory). Decoders: JSON always;
``protobuf`` and ``ros2msg`` when the ``mcap-protobuf-support`` / ``mcap-ros2-support``
packages are installed.

A mapping names, per contract field, the topic, the field path in the message (dots,
list indices as numbers), and a linear conversion ``value * scale + offset``::

    {"acc_sprung": {"topic": "/imu/body", "field": "linear_acceleration.z", "offset": -9.80665},
     "acc_unsprung": {"topic": "/imu/wheel", "field": "linear_acceleration.z", "offset": -9.80665},
     "speed": {"topic": "/odom", "field": "twist.twist.linear.x"}}

Fields not named keep the v1 mapping; ``null`` drops one. A channel whose fields come from
several topics is joined on time (:class:`~roadstream.io.inputs.RowJoiner`).

Damage: the file is scanned record by record (headers only). A file that ends inside a
record (truncated) or holds garbage where a record should start is read up to there,
with a ``truncated`` / ``corrupt_data`` issue giving the byte offset and the log_time
span of what was read; a chunk with a bad CRC or that does not decompress is skipped
with its offset and log_time span; everything before and after is read. An encoding no
decoder reads on a mapped topic is an ``unknown_schema`` issue (each message counted).

>>> import tempfile, os, numpy as np
>>> from roadstream.io.mcap_io import McapJsonWriter
>>> path = os.path.join(tempfile.mkdtemp(), "x.mcap")
>>> with McapJsonWriter(path) as w:
...     w.write_columns("/vehicle/speed", "roadstream.Speed", np.array([0, 20_000_000]),
...                     {"speed": np.array([10.0, 10.5])})
>>> McapSource(path).read().speed["speed"].tolist()
[10.0, 10.5]
"""

from __future__ import annotations

import heapq
import io
import math
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from .checks import CheckConfig
from .fields import CHANNELS, FIELDS, InputError
from .issues import IssueKind, to_float
from .jsoncodec import loads_lenient as fast_loads
from .mcap_chunk import CHUNK_FIXED, MAX_CHUNK_BYTES, ChunkError, chunk_records
from .mcap_fast import MAGIC, RecordScan, float_column, json_rows, scan_records
from .streams import RowJoiner, SensorReader

if TYPE_CHECKING:
    from ..core.batch import Batch

__all__ = ["MAX_CHUNK_BYTES", "V1_MAPPING", "ChunkError", "FieldSource", "McapMapping", "McapSource",
           "available_decoders", "chunk_records"]

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_DATA_END = 0x0F
_MESSAGE_FIXED = 22  # channel_id u16, sequence u32, log_time u64, publish_time u64
_T_MAX = (1 << 63) - 1  # log_time is u64 in MCAP, int64 ns here: larger ones are rejected


@dataclass(frozen=True)
class FieldSource:
    """Where one contract field comes from: ``message[field] * scale + offset`` on ``topic``."""

    topic: str
    field: str
    scale: float = 1.0
    offset: float = 0.0

    def convert(self, x: float) -> float:
        if self.scale == 1.0 and self.offset == 0.0:
            return x
        return x * self.scale + self.offset


#: {topic: [(channel, field, source)]}: what the bulk path decodes from each topic
_BulkPlan = dict[str, list[tuple[str, str, FieldSource]]]
#: {channel: (message indices in the chunk, {field: column})}: what the bulk path decoded
_Columns = dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]


def _known_opcode(op: int) -> bool:
    """Opcodes 0x01-0x0F are MCAP's records, 0x80-0xFF private ones; 0x10-0x7F are reserved for future records,
    which the spec says readers skip; 0x00 is never a record."""
    return 0x01 <= op <= 0x0F or op >= 0x80


def _field_column(rows: list[Any], name: str, src: FieldSource) -> np.ndarray | None:
    """Field ``name`` of decoded JSON ``rows`` as a float column, converted; NaN where an optional field is absent
    from every row. None when the checked path must see it: a null, a string, a missing required field, or a
    finite value the conversion overflows (the checked path counts it)."""
    col = float_column(rows, src.field)
    if col is None:
        if FIELDS[name][2] or any(isinstance(r, dict) and src.field in r for r in rows):
            return None  # a null, a string, a missing required field: checked path
        return np.full(len(rows), np.nan)
    if src.scale != 1.0 or src.offset != 0.0:
        with np.errstate(over="ignore", invalid="ignore"):
            col = col * src.scale + src.offset
        if not np.isfinite(col).all():
            return None  # a finite value the conversion overflows: the checked path counts it
    return col


V1_MAPPING: dict[str, FieldSource] = {
    "acc_sprung": FieldSource("/vehicle/suspension", "acc_sprung"),
    "acc_unsprung": FieldSource("/vehicle/suspension", "acc_unsprung"),
    "deflection": FieldSource("/vehicle/suspension", "deflection"),
    "speed": FieldSource("/vehicle/speed", "speed"),
    "latitude": FieldSource("/vehicle/gps", "latitude"),
    "longitude": FieldSource("/vehicle/gps", "longitude"),
    "altitude": FieldSource("/vehicle/gps", "altitude"),
}


@dataclass(frozen=True)
class McapMapping:
    """Contract field -> :class:`FieldSource`. The default is the v1 contract.

    >>> m = McapMapping.from_dict({"acc_sprung": {"topic": "/imu/body", "field": "linear_acceleration.z",
    ...                                           "offset": -9.80665}, "deflection": None})
    >>> m.fields["acc_sprung"].offset, "deflection" in m.fields, m.fields["speed"].topic
    (-9.80665, False, '/vehicle/speed')
    """

    fields: Mapping[str, FieldSource] = field(default_factory=lambda: dict(V1_MAPPING))
    max_age_ns: int = 1_000_000_000  # for fields joined from another topic

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> McapMapping:
        fields = dict(V1_MAPPING)
        for name, spec in d.items():
            if name == "max_age_ns":
                continue
            if name not in FIELDS:
                raise InputError(f"MCAP mapping: unknown field {name!r}; fields: {list(FIELDS)}")
            if spec is None:
                fields.pop(name, None)
                continue
            if not isinstance(spec, Mapping) or "topic" not in spec or "field" not in spec:
                raise InputError(f"MCAP mapping: {name!r} = {spec!r}; expected {{'topic': ..., 'field': ...,"
                                 " 'scale': 1.0, 'offset': 0.0}")
            extra = set(spec) - {"topic", "field", "scale", "offset"}
            if extra:
                raise InputError(f"MCAP mapping: {name!r}: unknown keys {sorted(extra)}")
            try:
                fields[name] = FieldSource(str(spec["topic"]), str(spec["field"]), float(spec.get("scale", 1.0)),
                                           float(spec.get("offset", 0.0)))
            except (TypeError, ValueError) as exc:
                raise InputError(f"MCAP mapping: {name!r}: {exc}") from None
            if not (math.isfinite(fields[name].scale) and math.isfinite(fields[name].offset)):
                raise InputError(f"MCAP mapping: {name!r}: scale {fields[name].scale!r} / offset "
                                 f"{fields[name].offset!r}: both must be finite numbers")
        return cls(fields, int(d.get("max_age_ns", 1_000_000_000)))

    @property
    def topics(self) -> set[str]:
        return {f.topic for f in self.fields.values()}


def available_decoders() -> list[str]:
    """Message encodings this installation decodes (``json`` always)."""
    out = ["json"]
    for enc, mod in (("protobuf", "mcap_protobuf.decoder"), ("ros2msg", "mcap_ros2.decoder")):
        try:
            __import__(mod)
            out.append(enc)
        except ImportError:
            pass
    return out


def _factories() -> list[Any]:
    out: list[Any] = []
    try:
        from mcap_protobuf.decoder import DecoderFactory as PbFactory

        out.append(PbFactory())
    except ImportError:
        pass
    try:
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        out.append(Ros2Factory())
    except ImportError:
        pass
    return out


def _get_path(msg: Any, path: tuple[str, ...]) -> Any:
    """``msg.a.b`` / ``msg["a"]["b"]`` / list indices; raises KeyError when absent."""
    cur = msg
    for part in path:
        if isinstance(cur, Mapping):
            if part not in cur:
                raise KeyError(part)
            cur = cur[part]
        elif isinstance(cur, (list, tuple)) and part.lstrip("-").isdigit():
            cur = cur[int(part)]
        elif hasattr(cur, part):
            cur = getattr(cur, part)
        else:
            raise KeyError(part)
    return cur


class _Msg(NamedTuple):
    channel_id: int
    log_time: int
    data: bytes


def _disjoint(blocks: list[_Block]) -> bool:
    """Chunks (sorted by start) whose log_time spans do not overlap: file order is log_time order."""
    if not all(b.is_chunk for b in blocks):
        return False
    end = None
    for b in blocks:
        if end is not None and b.start < end:
            return False
        end = b.end if end is None else max(end, b.end)
    return True


@dataclass
class _Block:
    """A chunk (or a loose message) found by the scan: where it is and the log_time span it covers."""

    offset: int
    length: int
    start: int
    end: int
    is_chunk: bool


class McapSource(SensorReader):
    """MCAP file -> :class:`~roadstream.io.inputs.SensorStreams` chunks (``chunk_size`` mapped messages each)."""

    def __init__(self, path: str | Path, mapping: McapMapping | None = None, *, checks: CheckConfig | None = None,
                 chunk_size: int = 10_000, side_topics: tuple[str, ...] = (),
                 max_chunk_bytes: int = MAX_CHUNK_BYTES) -> None:
        self.path = Path(path)
        super().__init__(str(self.path), checks=checks)
        self.mapping = mapping or McapMapping()
        self.chunk_size = max(1, int(chunk_size))
        self.max_chunk_bytes = int(max_chunk_bytes)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such file")
        with open(self.path, "rb") as fh:
            head = fh.read(8)
        if head != MAGIC:
            raise InputError(f"{self.path}: not an MCAP file (starts with {head!r}, expected {MAGIC!r})")
        self._by_topic: dict[str, list[tuple[str, FieldSource, tuple[str, ...]]]] = {}
        for name, src in self.mapping.fields.items():
            self._by_topic.setdefault(src.topic, []).append((name, src, tuple(src.field.split("."))))
        self._schemas: dict[int, Any] = {}
        self._channels: dict[int, Any] = {}
        self._decoders: dict[int, Callable[[bytes], Any] | None] = {}
        self._factories = _factories()
        self.messages = 0
        #: JSON topics read alongside the mapped ones (e.g. /truth/road): decoded rows wait in
        #: ``side`` until :meth:`take_side`; undecodable ones are counted in ``side_skipped``
        self.side_topics = tuple(side_topics)
        self._side: dict[str, tuple[list[np.ndarray], list[Any]]] = {t: ([], []) for t in self.side_topics}
        self.side_skipped = 0
        self.fast_chunks = 0  # chunks decoded by the bulk path (the rest message by message)

    def take_side(self, topic: str) -> tuple[np.ndarray, list[Any]]:
        """(log_time_ns, decoded rows) of ``topic`` read since the last call (file order = log_time order)."""
        ts, rows = self._side[topic]
        self._side[topic] = ([], [])
        return (np.concatenate(ts) if ts else np.empty(0, np.int64)), rows

    # -- scan -------------------------------------------------------------------------------
    def _scan(self, fh: Any, size: int) -> list[_Block]:
        """The data blocks (chunks, and messages outside chunks) of the file, record headers only; schemas and
        channels are registered on the way. Damage ends the scan, reported unless in the summary section."""
        blocks: list[_Block] = []
        pos = 8
        in_summary = False
        while True:
            fh.seek(pos)
            hdr = fh.read(9)
            if self._scan_ends(hdr, pos, size, blocks, in_summary):
                return blocks
            op, length = hdr[0], struct.unpack("<Q", hdr[1:])[0]
            if not in_summary and _known_opcode(op):
                self._scan_data_record(fh, op, pos, length, blocks)
            if op in (_OP_SCHEMA, _OP_CHANNEL):
                self._scan_register(fh, op, pos, length)
            elif op == _OP_DATA_END:
                in_summary = True
            pos += 9 + length

    def _scan_ends(self, hdr: bytes, pos: int, size: int, blocks: list[_Block], in_summary: bool) -> bool:
        """Whether the scan stops at the record header ``hdr`` read at ``pos``: the footer, a header cut short,
        garbage, or a record longer than the rest of the file (the last three are damage, reported outside the
        summary section)."""
        if len(hdr) < 9:
            kind, what = IssueKind.TRUNCATED, f"file ends at byte {size} inside a record header at byte {pos}"
        else:
            op, length = hdr[0], struct.unpack("<Q", hdr[1:])[0]
            if op == _OP_FOOTER:
                return True
            if op == 0x00 or (not _known_opcode(op) and length > size - pos - 9):
                kind, what = IssueKind.CORRUPT, (f"garbage at byte {pos} (opcode 0x{op:02X} with a length of "
                                                 f"{length} bytes is not an MCAP record)")
            elif length > size - pos - 9:
                kind, what = IssueKind.TRUNCATED, (f"record (opcode 0x{op:02X}) at byte {pos} needs {length} bytes "
                                                   f"but the file ends at byte {size}")
            else:
                return False
        if not in_summary:
            self._damage(kind, pos, size, blocks, what)
        return True

    def _scan_data_record(self, fh: Any, op: int, pos: int, length: int, blocks: list[_Block]) -> None:
        """A Chunk or a Message record at ``pos`` (the file just after its header) as a block; one too short for
        its fixed fields is skipped with an issue. Other records are not data blocks."""
        if op == _OP_CHUNK:
            if length < CHUNK_FIXED:
                self._bad_record(pos, f"chunk record of {length} bytes is shorter than its fixed fields")
            else:
                start, end = struct.unpack("<QQ", fh.read(16))
                blocks.append(_Block(pos, length, start, end, True))
        elif op == _OP_MESSAGE:
            if length < _MESSAGE_FIXED:
                self._bad_record(pos, f"message record of {length} bytes is shorter than its {_MESSAGE_FIXED}-"
                                 "byte header")
            else:
                _cid, _seq, log_time = struct.unpack("<HIQ", fh.read(14))
                blocks.append(_Block(pos, length, log_time, log_time, False))

    def _scan_register(self, fh: Any, op: int, pos: int, length: int) -> None:
        """Register the Schema or Channel record at ``pos`` (one over the size limit is skipped with an issue)."""
        if length > self.max_chunk_bytes:
            self._bad_record(pos, f"schema/channel record of {length} bytes is over the "
                             f"{self.max_chunk_bytes}-byte limit")
        else:
            fh.seek(pos + 9)
            self._register_bytes(op, fh.read(length), f"at byte {pos}", pos)

    def _bad_record(self, pos: int, what: str) -> None:
        self.issues.add(IssueKind.CORRUPT, f"{self.path}: {what} (at byte {pos}): skipped, reading goes on after it",
                        where=f"byte {pos}")

    def _damage(self, kind: IssueKind, pos: int, size: int, blocks: list[_Block], what: str) -> None:
        if blocks:
            span = f"log_time {min(b.start for b in blocks)}..{max(b.end for b in blocks)} ns"
            last = f"; the last complete record ends at byte {pos}, data read covers {span}"
        else:
            last = "; no complete data record before it"
        self.issues.add(kind, f"{self.path}: {what}: read up to byte {pos} of {size}{last}", where=f"byte {pos}",
                        t_ns=max((b.end for b in blocks), default=None))

    def _register(self, rec: Any) -> None:
        from mcap.records import Channel, Schema

        if isinstance(rec, Schema):
            self._schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self._channels[rec.id] = rec

    # -- read blocks ------------------------------------------------------------------------
    def _load(self, fh: Any, block: _Block) -> list[Any]:
        """The Message records of one block (registering schemas/channels found in it); [] if damaged."""
        if block.is_chunk:
            data = self._chunk_data(fh, block)
            return [] if data is None else list(self._records_of(self._scan_chunk(data, block), None))
        if block.length > self.max_chunk_bytes:
            self._bad_record(block.offset, f"message record of {block.length} bytes is over the "
                             f"{self.max_chunk_bytes}-byte limit")
            return []
        fh.seek(block.offset + 9)
        body = fh.read(block.length)
        cid, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
        if log_time > _T_MAX:
            self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: message at byte {block.offset}: log_time "
                            f"{log_time} ns is beyond int64 ns (max {_T_MAX}): skipped", where=f"byte {block.offset}")
            return []
        return [_Msg(cid, log_time, body[_MESSAGE_FIXED:])]

    def _merge(self, fh: Any, blocks: list[_Block]) -> Iterator[Any]:
        """Message records of ``blocks`` (sorted by start) in log_time order (ties: file order)."""
        heap: list[tuple[int, int, int, Any]] = []
        nxt = 0
        while heap or nxt < len(blocks):
            while nxt < len(blocks) and (not heap or blocks[nxt].start <= heap[0][0]):
                for i, m in enumerate(self._load(fh, blocks[nxt])):
                    heapq.heappush(heap, (m.log_time, nxt, i, m))
                nxt += 1
            if heap:
                yield heapq.heappop(heap)[3]

    def _chunk_data(self, fh: Any, block: _Block) -> bytes | None:
        """A chunk's records, decompressed (bounded: :func:`chunk_records`) and CRC-checked; None (and an
        issue) when damaged."""
        try:
            if block.length > self.max_chunk_bytes + 4096:  # compressed data larger than the cap: not read
                raise ChunkError(f"chunk record of {block.length} bytes is over the {self.max_chunk_bytes}-byte limit")
            fh.seek(block.offset + 9)
            return chunk_records(fh.read(block.length), limit=self.max_chunk_bytes)
        except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
            self._damaged_chunk(block, exc)
            return None

    def _scan_chunk(self, data: bytes, block: _Block) -> RecordScan:
        """A chunk's records scanned (one compiled pass): schemas/channels registered; a record that runs
        past the chunk ends it (the records before it are kept); Message records too short for their
        header, or with a log_time beyond int64 ns, are counted and dropped (checks per chunk, vectorised)."""
        scan = scan_records(data)
        where = f"the chunk at byte {block.offset}"
        if not scan.complete:
            e = scan.end
            what = (f"record at byte {e} of its {len(data)} bytes claims {struct.unpack_from('<Q', data, e + 1)[0]}"
                    " bytes, past its end" if e + 9 <= len(data) else f"a record header is cut short at byte {e}")
            self.issues.add(IssueKind.CORRUPT, f"{self.path}: {where} (log_time {block.start}..{block.end} ns): "
                            f"{what}: the rest of the chunk is skipped, the {len(scan)} messages before it are read",
                            where=f"byte {block.offset}", t_ns=block.start)
        for op, start, length in scan.other:
            if op in (_OP_SCHEMA, _OP_CHANNEL):
                self._register_bytes(op, data[start + 9:start + 9 + length], f"in {where}", block.offset)
            elif op == _OP_MESSAGE:
                self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: message record of {length} bytes in "
                                f"{where} is shorter than its {_MESSAGE_FIXED}-byte header: skipped",
                                where=f"byte {block.offset}")
        bad = scan.log_time < 0  # u64 >= 2**63 read as int64
        if bad.any():
            first = int(scan.log_time[bad][0]) + (1 << 64)
            self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: {int(bad.sum())} messages in {where} have a "
                            f"log_time beyond int64 ns (first {first}, max {_T_MAX}): skipped",
                            where=f"byte {block.offset}", count=int(bad.sum()))
            scan = scan.select(~bad)
        return scan

    def _damaged_chunk(self, block: _Block, exc: Exception) -> None:
        self.issues.add(IssueKind.CORRUPT, f"{self.path}: chunk at byte {block.offset} (log_time {block.start}.."
                        f"{block.end} ns) is damaged ({type(exc).__name__}: {exc}): its messages are skipped, "
                        "reading goes on after it", where=f"byte {block.offset}", t_ns=block.start)

    # -- bulk path ----------------------------------------------------------------------------
    def _bulk_plan(self) -> _BulkPlan | None:
        """{topic: [(channel, field, source)]} when every channel's fields come from its row topic by
        plain keys (so no join is needed and a chunk's payloads decode as columns); else None."""
        plan: dict[str, list[tuple[str, str, FieldSource]]] = {}
        for ch, cols in CHANNELS.items():
            first = self.mapping.fields.get(cols[0])
            for name in cols:
                src = self.mapping.fields.get(name)
                if src is None:
                    continue
                if first is None or src.topic != first.topic or "." in src.field:
                    return None
                plan.setdefault(src.topic, []).append((ch, name, src))
        return plan

    def _bulk_chunks(self, fh: Any, blocks: list[_Block], plan: _BulkPlan,
                     seen: set[str]) -> Iterator[dict[str, Batch]]:
        for block in blocks:
            data = self._chunk_data(fh, block)
            if data is None:
                continue
            scan = self._scan_chunk(data, block)
            order = np.argsort(scan.log_time, kind="stable") if np.any(np.diff(scan.log_time) < 0) else None
            counts = self.messages, self.side_skipped
            cols = self._bulk_decode(scan, order, plan, seen)
            if cols is None:  # something a check must name: this chunk message by message, counted there only
                self.messages, self.side_skipped = counts
                yield from self._per_message(self._records_of(scan, order), seen)
                continue
            self.fast_chunks += 1
            yield from cols

    def _bulk_decode(self, scan: RecordScan, order: np.ndarray | None, plan: _BulkPlan,
                     seen: set[str]) -> list[dict[str, Batch]] | None:
        """A chunk's mapped topics decoded as columns, in batches of ``chunk_size`` mapped messages (log_time
        order); its side topics' rows stashed. None when some message needs the checked per-message path (which
        names what is wrong with it)."""
        cid = scan.channel_id if order is None else scan.channel_id[order]
        t = scan.log_time if order is None else scan.log_time[order]
        start = scan.data_start if order is None else scan.data_start[order]
        length = scan.data_len if order is None else scan.data_len[order]
        topic_of = self._chunk_topics(cid, plan)
        if topic_of is None:
            return None
        rows_of = self._topic_rows(scan.raw, cid, start, length, topic_of, plan)
        if rows_of is None:
            return None
        mapped = np.zeros(cid.size, bool)
        out_cols = self._decode_columns(rows_of, plan, mapped, seen)
        if out_cols is None:
            return None
        for topic in self._side:
            if topic in rows_of:
                idx, rows = rows_of[topic]
                self._side[topic][0].append(t[idx])
                self._side[topic][1].extend(rows)
        return self._column_batches(t, mapped, out_cols)

    def _chunk_topics(self, cid: np.ndarray, plan: _BulkPlan) -> dict[int, str] | None:
        """{channel id: topic} of a chunk's messages; None for an unknown channel, or a mapped topic that is not
        JSON (other decoders: the per-message path)."""
        topic_of = {}
        for c in np.unique(cid).tolist():
            ch = self._channels.get(c)
            if ch is None or (ch.topic in plan and ch.message_encoding != "json"):
                return None  # unknown channel / other decoders: the per-message path names it
            topic_of[c] = ch.topic
        return topic_of

    def _topic_rows(self, raw: np.ndarray, cid: np.ndarray, start: np.ndarray, length: np.ndarray,
                    topic_of: dict[int, str], plan: _BulkPlan) -> dict[str, tuple[np.ndarray, list[Any]]] | None:
        """{topic: (message indices, decoded rows)} of the mapped and side topics; None when a mapped topic's
        payloads do not decode in bulk (a side topic's are then decoded one by one, the bad ones counted)."""
        per_topic: dict[str, np.ndarray] = {}
        for c, topic in topic_of.items():
            if topic in plan or topic in self._side:
                sel = cid == c
                per_topic[topic] = sel if topic not in per_topic else (per_topic[topic] | sel)
        rows_of: dict[str, tuple[np.ndarray, list[Any]]] = {}
        for topic, sel in per_topic.items():
            idx = np.flatnonzero(sel)
            rows = json_rows(raw, start[idx], length[idx])
            if rows is None:
                if topic in plan:
                    return None
                rows = self._side_rows(raw, start[idx], length[idx])
            rows_of[topic] = (idx, rows)
        return rows_of

    def _decode_columns(self, rows_of: dict[str, tuple[np.ndarray, list[Any]]], plan: _BulkPlan,
                        mapped: np.ndarray, seen: set[str]) -> _Columns | None:
        """{channel: (message indices, {field: column})} of the mapped topics (marked in ``mapped``, added to
        ``seen``, counted in ``messages``); None when a field needs the checked path."""
        out_cols: _Columns = {}
        for topic, fields in plan.items():
            if topic not in rows_of:
                continue
            idx, rows = rows_of[topic]
            for ch, name, src in fields:
                col = _field_column(rows, name, src)
                if col is None:
                    return None
                out_cols.setdefault(ch, (idx, {}))[1][name] = col
            mapped[idx] = True
            seen.add(topic)
            self.messages += len(rows)
        return out_cols

    def _column_batches(self, t: np.ndarray, mapped: np.ndarray, out_cols: _Columns) -> list[dict[str, Batch]]:
        """Batches of ``chunk_size`` mapped messages, in log_time order; a channel's fields not mapped are NaN."""
        from ..core.batch import Batch

        pos = np.cumsum(mapped) - 1  # rank of each mapped message
        n_mapped = int(mapped.sum())
        pieces = []
        for a in range(0, max(n_mapped, 1), self.chunk_size):
            b = a + self.chunk_size
            raw: dict[str, Batch] = {}
            for ch, (idx, named) in out_cols.items():
                lo, hi = np.searchsorted(pos[idx], [a, b])
                names = CHANNELS[ch]
                raw[ch] = Batch(t[idx[lo:hi]], {c: (named[c][lo:hi] if c in named else np.full(hi - lo, np.nan))
                                                 for c in names})
            pieces.append(raw)
        return pieces

    def _side_row(self, data: bytes) -> Any:
        """One side-topic payload decoded; None (counted in side_skipped) when it does not decode."""
        try:
            return fast_loads(data)
        except Exception:  # noqa: BLE001 - side data is optional: counted, never stops the stream
            self.side_skipped += 1
            return None

    def _side_rows(self, raw: np.ndarray, start: np.ndarray, length: np.ndarray) -> list[Any]:
        mv = memoryview(raw)
        return [self._side_row(mv[s0:s0 + n0].tobytes())
                for s0, n0 in zip(start.tolist(), length.tolist(), strict=True)]

    def _records_of(self, scan: RecordScan, order: np.ndarray | None) -> Iterator[Any]:
        idx = range(len(scan)) if order is None else order.tolist()
        mv = memoryview(scan.raw)
        for i in idx:
            s0, n0 = int(scan.data_start[i]), int(scan.data_len[i])
            yield _Msg(int(scan.channel_id[i]), int(scan.log_time[i]), mv[s0:s0 + n0].tobytes())

    def _register_bytes(self, op: int, body: bytes, where: str, offset: int) -> None:
        """Register a Schema or Channel record's body; an unreadable one is a CORRUPT issue ``where`` it was."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        try:
            stream = ReadDataStream(io.BytesIO(body))
            self._register(Schema.read(stream) if op == _OP_SCHEMA else Channel.read(stream))
        except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
            self.issues.add(IssueKind.CORRUPT, f"{self.path}: unreadable schema/channel record {where}: {exc}",
                            where=f"byte {offset}")

    # -- decode -----------------------------------------------------------------------------
    def _decoder(self, channel_id: int) -> Callable[[bytes], Any] | None:
        if channel_id in self._decoders:
            return self._decoders[channel_id]
        ch = self._channels[channel_id]
        schema = self._schemas.get(ch.schema_id)
        dec: Callable[[bytes], Any] | None = None
        if ch.message_encoding == "json":
            dec = fast_loads
        else:
            for f in self._factories:
                try:
                    dec = f.decoder_for(ch.message_encoding, schema)
                except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
                    self.issues.add(IssueKind.UNKNOWN_SCHEMA, f"{self.path}: topic {ch.topic!r}: schema "
                                    f"{getattr(schema, 'name', None)!r} cannot be loaded: {exc}")
                    dec = None
                if dec is not None:
                    break
        if dec is None:
            sname = getattr(schema, "name", None)
            senc = getattr(schema, "encoding", None)
            self.issues.add(IssueKind.UNKNOWN_SCHEMA, f"{self.path}: topic {ch.topic!r} has message encoding "
                            f"{ch.message_encoding!r}, schema {sname!r} ({senc!r}): no decoder; decodable: "
                            f"{available_decoders()}; its messages are counted and skipped")
        self._decoders[channel_id] = dec
        return dec

    def _per_message(self, messages: Iterator[Any], seen_topics: set[str]) -> Iterator[dict[str, Batch]]:
        """The checked path: message by message through the row joiner (names every bad value)."""
        joiner = RowJoiner({n: s.topic for n, s in self.mapping.fields.items()}, self.issues,
                           max_age_ns=self.mapping.max_age_ns)
        n = 0
        for m in messages:
            ch = self._channels.get(m.channel_id)
            if ch is None:
                self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: message at log_time {m.log_time} on "
                                f"channel id {m.channel_id}, which no channel record defines: skipped",
                                t_ns=m.log_time)
                continue
            targets = self._by_topic.get(ch.topic)
            if not targets:
                if ch.topic in self._side:
                    self._side[ch.topic][0].append(np.array([m.log_time], np.int64))
                    self._side[ch.topic][1].append(self._side_row(m.data))
                continue
            seen_topics.add(ch.topic)
            dec = self._decoder(m.channel_id)
            if dec is None:
                self.issues.add(IssueKind.UNKNOWN_SCHEMA, f"{ch.topic}: message at log_time {m.log_time} skipped "
                                "(no decoder)", t_ns=m.log_time, count=1)
                continue
            try:
                msg = dec(m.data)
            except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
                self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: {ch.topic} message at log_time "
                                f"{m.log_time} does not decode ({type(exc).__name__}: {exc}): skipped",
                                t_ns=m.log_time)
                continue
            self.messages += 1
            values: dict[str, float] = {}
            for name, src, path in targets:
                channel, _unit, required = FIELDS[name]
                what = f"{ch.topic} log_time {m.log_time}: {src.field}"
                try:
                    raw = _get_path(msg, path)
                except (KeyError, IndexError, TypeError):
                    if required:
                        self.issues.add(IssueKind.MISSING_VALUE, f"{what}: no such field", channel=channel,
                                        t_ns=m.log_time)
                    values[name] = math.nan
                    continue
                x = to_float(raw, self.issues, what, t_ns=m.log_time, channel=channel)
                y = src.convert(x)
                if math.isfinite(x) and not math.isfinite(y):
                    self.issues.add(IssueKind.NON_FINITE, f"{what}: {x!r} x {src.scale!r} + {src.offset!r} is beyond "
                                    "float64", t_ns=m.log_time, channel=channel)
                    y = math.nan
                values[name] = y
            joiner.push(int(m.log_time), ch.topic, values)
            n += 1
            if n % self.chunk_size == 0:
                yield joiner.take()
        yield joiner.take(final=True)

    # -- raw access (report, batch replay): the same bounded, checked reading, without a mapping ----------
    def raw_messages(self, topics: set[str] | None = None) -> Iterator[tuple[Any, int, bytes]]:
        """(channel record, log_time, payload) of every message (of ``topics``) in log_time order; damage is
        counted in ``issues`` (and logged) as for :meth:`chunks`. Needs no summary section."""
        with open(self.path, "rb") as fh:
            size = fh.seek(0, io.SEEK_END)
            blocks = sorted(self._scan(fh, size), key=lambda b: (b.start, b.offset))
            for m in self._merge(fh, blocks):
                ch = self._channels.get(m.channel_id)
                if ch is None:
                    self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: message at log_time {m.log_time} on "
                                    f"channel id {m.channel_id}, which no channel record defines: skipped",
                                    t_ns=m.log_time)
                elif topics is None or ch.topic in topics:
                    yield ch, int(m.log_time), m.data

    def channels(self) -> dict[int, Any]:
        """Every channel record of the file, in its data section (chunks included) or summary: {id: Channel}."""
        with open(self.path, "rb") as fh:
            size = fh.seek(0, io.SEEK_END)
            for block in self._scan(fh, size):
                if block.is_chunk:
                    data = self._chunk_data(fh, block)
                    if data is not None:
                        self._scan_chunk(data, block)
        return dict(self._channels)

    def schema_name(self, channel: Any) -> str:
        sc = self._schemas.get(channel.schema_id)
        return sc.name if sc is not None else ""

    def _chunks(self) -> Iterator[Mapping[str, Batch]]:
        seen_topics: set[str] = set()
        with open(self.path, "rb") as fh:
            size = fh.seek(0, io.SEEK_END)
            blocks = sorted(self._scan(fh, size), key=lambda b: (b.start, b.offset))
            plan = self._bulk_plan()
            if plan is not None and _disjoint(blocks):
                yield from self._bulk_chunks(fh, blocks, plan, seen_topics)
            else:
                yield from self._per_message(self._merge(fh, blocks), seen_topics)
        known = sorted({c.topic for c in self._channels.values()})
        for topic in sorted(self.mapping.topics - seen_topics):
            if topic not in known:
                fields = sorted(nm for nm, s in self.mapping.fields.items() if s.topic == topic)
                self.issues.add(IssueKind.MISSING_TOPIC, f"{self.path}: mapped topic {topic!r} ({', '.join(fields)})"
                                f" is not in the file; topics: {known}")
