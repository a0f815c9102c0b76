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
...     w.write_columns("/vehicle/speed", "roadstream.Speed", np.array([0, 20_000_000]), {"speed": np.array([10.0, 10.5])})
>>> McapSource(path).read().speed["speed"].tolist()
[10.0, 10.5]
"""

from __future__ import annotations

import heapq
import io
import json
import math
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .jsoncodec import loads_lenient as fast_loads
from .inputs import FIELDS, CheckConfig, InputError, IssueKind, RowJoiner, SensorReader, to_float

if TYPE_CHECKING:
    from ..core.batch import Batch

__all__ = ["V1_MAPPING", "FieldSource", "McapMapping", "McapSource", "available_decoders"]

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_DATA_END = 0x0F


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
                 chunk_size: int = 10_000) -> None:
        self.path = Path(path)
        super().__init__(str(self.path), checks=checks)
        self.mapping = mapping or McapMapping()
        self.chunk_size = max(1, int(chunk_size))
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

    # -- scan -------------------------------------------------------------------------------
    def _scan(self, fh: Any, size: int) -> list[_Block]:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        blocks: list[_Block] = []
        pos = 8
        in_summary = False
        while True:
            fh.seek(pos)
            hdr = fh.read(9)
            if len(hdr) < 9:
                if not in_summary:
                    self._damage(IssueKind.TRUNCATED, pos, size, blocks, f"file ends at byte {size} inside a "
                                 f"record header at byte {pos}")
                return blocks
            op, length = hdr[0], struct.unpack("<Q", hdr[1:])[0]
            if op == _OP_FOOTER:
                return blocks
            if not (0x01 <= op <= 0x0F or op >= 0x80):
                if not in_summary:
                    self._damage(IssueKind.CORRUPT, pos, size, blocks, f"garbage at byte {pos} (opcode 0x{op:02X} "
                                 "is not an MCAP record)")
                return blocks
            if pos + 9 + length > size:
                if not in_summary:
                    self._damage(IssueKind.TRUNCATED, pos, size, blocks, f"record (opcode 0x{op:02X}) at byte {pos} "
                                 f"needs {length} bytes but the file ends at byte {size}")
                return blocks
            if op == _OP_CHUNK and not in_summary:
                start, end = struct.unpack("<QQ", fh.read(16))
                blocks.append(_Block(pos, length, start, end, True))
            elif op == _OP_MESSAGE and not in_summary:
                _cid, _seq, log_time = struct.unpack("<HIQ", fh.read(14))
                blocks.append(_Block(pos, length, log_time, log_time, False))
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                try:
                    stream = ReadDataStream(io.BytesIO(fh.read(length)))
                    rec = Schema.read(stream) if op == _OP_SCHEMA else Channel.read(stream)
                    self._register(rec)
                except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
                    self.issues.add(IssueKind.CORRUPT, f"{self.path}: unreadable schema/channel record at byte {pos}: "
                                    f"{exc}", where=f"byte {pos}")
            elif op == _OP_DATA_END:
                in_summary = True
            pos += 9 + length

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
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk

        fh.seek(block.offset + 9)
        content = fh.read(block.length)
        try:
            stream = ReadDataStream(io.BytesIO(content))
            if not block.is_chunk:
                return [Message.read(stream, block.length)]
            records = breakup_chunk(Chunk.read(stream), validate_crc=True)
        except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
            self.issues.add(IssueKind.CORRUPT, f"{self.path}: chunk at byte {block.offset} (log_time {block.start}.."
                            f"{block.end} ns) is damaged ({type(exc).__name__}: {exc}): its messages are skipped, "
                            "reading goes on after it", where=f"byte {block.offset}", t_ns=block.start)
            return []
        out = []
        for rec in records:
            if isinstance(rec, Message):
                out.append(rec)
            else:
                self._register(rec)
        return out

    def _iter_messages(self) -> Iterator[Any]:
        """Message records in log_time order (ties: file order)."""
        with open(self.path, "rb") as fh:
            size = fh.seek(0, io.SEEK_END)
            blocks = sorted(self._scan(fh, size), key=lambda b: (b.start, b.offset))
            heap: list[tuple[int, int, int, Any]] = []
            nxt = 0
            while heap or nxt < len(blocks):
                while nxt < len(blocks) and (not heap or blocks[nxt].start <= heap[0][0]):
                    for i, m in enumerate(self._load(fh, blocks[nxt])):
                        heapq.heappush(heap, (m.log_time, nxt, i, m))
                    nxt += 1
                if heap:
                    yield heapq.heappop(heap)[3]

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

    def _chunks(self) -> Iterator[Mapping[str, Batch]]:
        joiner = RowJoiner({n: s.topic for n, s in self.mapping.fields.items()}, self.issues,
                           max_age_ns=self.mapping.max_age_ns)
        seen_topics: set[str] = set()
        n = 0
        for m in self._iter_messages():
            ch = self._channels.get(m.channel_id)
            if ch is None:
                self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}: message at log_time {m.log_time} on "
                                f"channel id {m.channel_id}, which no channel record defines: skipped",
                                t_ns=m.log_time)
                continue
            targets = self._by_topic.get(ch.topic)
            if not targets:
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
                values[name] = src.convert(x)
            joiner.push(int(m.log_time), ch.topic, values)
            n += 1
            if n % self.chunk_size == 0:
                yield joiner.take()
        yield joiner.take(final=True)
        known = sorted({c.topic for c in self._channels.values()})
        for topic in sorted(self.mapping.topics - seen_topics):
            if topic not in known:
                fields = sorted(nm for nm, s in self.mapping.fields.items() if s.topic == topic)
                self.issues.add(IssueKind.MISSING_TOPIC, f"{self.path}: mapped topic {topic!r} ({', '.join(fields)})"
                                f" is not in the file; topics: {known}")
