"""MCAP recordings: a JSON + JSON Schema writer and a columnar reader.

The writer follows the mcap lifecycle (start -> register schema/channel -> add_message ->
finish), chunked with zstd, integer-nanosecond ``log_time`` (= the sample time) and
``publish_time``. Channels are JSON with a ``jsonschema`` schema, which Foxglove reads.
Floats are written with Python's shortest round-trip repr, so a reader gets back the
exact float64 values.

>>> import tempfile, os, numpy as np
>>> path = os.path.join(tempfile.mkdtemp(), "x.mcap")
>>> with McapJsonWriter(path) as w:
...     w.write_columns("/vehicle/speed", "roadstream.Speed", np.array([0, 20_000_000]),
...                     {"speed": np.array([10.0, 10.5])})
>>> read_columns(path, "/vehicle/speed")["speed"].tolist()
[10.0, 10.5]
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import zlib
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, NoReturn

import numpy as np

from ..core.errors import RoadstreamError
from .mcap_fast import MAGIC, MESSAGE_HEADER, Packed, pack_records
from .schemas import schema_bytes

__all__ = ["McapJsonWriter", "OutputError", "read_columns", "iter_json_messages", "topics_of"]

_T_MAX = (1 << 63) - 1


class OutputError(RoadstreamError):
    """An output file could not be written (disk full, file size limit, I/O error, a time MCAP cannot hold):
    the file is incomplete. Raised by every call after the failure too, never swallowed."""


class McapJsonWriter:
    """Write JSON messages with JSON Schemas to an MCAP file. Safe to ``close()`` twice.

    Messages are buffered per chunk and framed by one compiled call (:func:`~roadstream.io.mcap_fast.pack_records`);
    the chunk, its message indexes and the summary use the ``mcap`` library's record classes. The
    file holds the records the library's own ``Writer`` writes (schemas and channels in the chunk of
    their first message, leading it, and repeated in the summary; statistics, chunk and metadata
    indexes, summary offsets, chunk, data and summary CRCs); tests/io/test_mcap_fast.py reads it
    back with the library.

    Write errors (``OSError``: disk full, ``RLIMIT_FSIZE``, ...), in a write, a flush or the close, raise
    :class:`OutputError` naming the file and what failed; the writer is then failed: the file is closed
    as it is (incomplete) and every later call raises the same error.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, library: str = "roadstream",
                 metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.chunk_size = int(chunk_size)
        self._fh = open(self.path, "wb")
        self._pos = 0
        self._crc = 0
        self._schemas: dict[str, int] = {}
        self._schema_recs: list[Any] = []
        self._channels: dict[str, int] = {}
        self._channel_recs: list[Any] = []
        self._seq: dict[int, int] = {}
        self._pending_defs = RecordBuilder()  # schema/channel records for the next chunk
        self._cids: list[int] = []
        self._times: list[int] = []
        self._seqs: list[int] = []
        self._data: list[bytes] = []
        self._segments: list[tuple[np.ndarray, ...]] = []  # packed messages: (cid, seq, t, buf, off, length)
        self._bytes = 0
        self._chunk_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._counts: dict[int, int] = {}
        self._t_min: int | None = None
        self._t_max = 0
        self._n_chunks = 0
        self.messages_written = 0
        self._closed = False
        self._failed: OutputError | None = None
        with self._guard("writing the header"):
            self._emit(MAGIC)
            self._emit_record(Header(profile="", library=library))
        for name, data in (metadata or {}).items():
            self.add_metadata(name, {k: str(v) for k, v in data.items()})

    @contextlib.contextmanager
    def _guard(self, what: str) -> Iterator[None]:
        """Turn an OSError into :class:`OutputError` (and fail the writer); refuse to go on after a failure."""
        if self._failed is not None:
            raise self._failed
        try:
            yield
        except OSError as exc:
            self._fail(f"{what}: {type(exc).__name__}: {exc}", exc)

    def _fail(self, what: str, exc: BaseException | None = None) -> NoReturn:
        self._failed = OutputError(f"MCAP output {str(self.path)!r}: {what}; the file is incomplete "
                                   f"({self.messages_written} messages had been accepted)")
        self._closed = True
        with contextlib.suppress(OSError):
            self._fh.close()
        raise self._failed from exc

    @property
    def failed(self) -> OutputError | None:
        """The error that failed the writer, if any."""
        return self._failed

    # -- low level ------------------------------------------------------------------------
    def _emit(self, data: bytes) -> None:
        self._fh.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def _emit_record(self, rec: Any) -> int:
        from mcap.data_stream import RecordBuilder

        b = RecordBuilder()
        rec.write(b)
        data = b.end()
        self._emit(data)
        return len(data)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        with self._guard(f"writing metadata {name!r}"):
            offset = self._pos
            length = self._emit_record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def channel(self, topic: str, schema_name: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            from mcap.records import Channel, Schema

            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = len(self._schemas) + 1
                rec = Schema(id=sid, name=schema_name, encoding="jsonschema", data=schema_bytes(schema_name))
                rec.write(self._pending_defs)
                self._schemas[schema_name] = sid
                self._schema_recs.append(rec)
            cid = len(self._channels) + 1
            ch = Channel(id=cid, topic=topic, message_encoding="json", schema_id=sid, metadata={})
            ch.write(self._pending_defs)
            self._channels[topic] = cid
            self._channel_recs.append(ch)
            self._seq[cid] = 0
            self._counts[cid] = 0
        return cid

    # -- messages -------------------------------------------------------------------------
    def write(self, topic: str, schema_name: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        self.write_encoded(topic, schema_name, log_time_ns, json.dumps(message, allow_nan=False).encode())

    def write_encoded(self, topic: str, schema_name: str, log_time_ns: int, data: bytes) -> None:
        self.write_many(((topic, int(log_time_ns), data),), {topic: schema_name})

    def write_many(self, messages: Iterable[tuple[str, int, bytes]], schemas: Mapping[str, str]) -> int:
        """(topic, log_time_ns, JSON bytes) in order, each topic's schema name from ``schemas``; returns the count."""
        if self._failed is not None:  # (inline, not _guard: this is the live path, once per tick)
            raise self._failed
        try:
            return self._write_many(messages, schemas)
        except OSError as exc:
            self._fail(f"writing a chunk: {type(exc).__name__}: {exc}", exc)

    def _write_many(self, messages: Iterable[tuple[str, int, bytes]], schemas: Mapping[str, str]) -> int:
        total = 0
        ids: dict[str, int] = {}
        seq = self._seq
        cids, times, seqs, data = self._cids, self._times, self._seqs, self._data
        size = self._bytes
        limit = self.chunk_size - self._pending_defs.count
        for topic, t, payload in messages:
            cid = ids.get(topic)
            if cid is None:
                cid = ids[topic] = self.channel(topic, schemas[topic])
                limit = self.chunk_size - self._pending_defs.count
            s = seq[cid]
            seq[cid] = s + 1
            cids.append(cid)
            times.append(t)
            seqs.append(s)
            data.append(payload)
            size += len(payload) + MESSAGE_HEADER
            total += 1
            if size > limit:
                self._bytes = size
                self._finish_chunk()
                cids, times, seqs, data = self._cids, self._times, self._seqs, self._data
                size, limit = 0, self.chunk_size
        self._bytes = size
        self.messages_written += total
        return total

    def write_packed(self, packed: Packed, schemas: Mapping[str, str]) -> int:
        """Messages encoded column by column (:func:`roadstream.io.contract.encode_packed`), in their order."""
        if self._failed is not None:
            raise self._failed
        try:
            return self._write_packed(packed, schemas)
        except OSError as exc:
            self._fail(f"writing a chunk: {type(exc).__name__}: {exc}", exc)

    def _write_packed(self, packed: Packed, schemas: Mapping[str, str]) -> int:
        n = len(packed)
        if n == 0:
            return 0
        if int(packed.t_ns.min()) < 0:
            self._bad_time(int(packed.t_ns.min()))
        ids = np.array([self.channel(t, schemas[t]) for t in packed.topics], np.int64)
        cid = ids[packed.topic]
        seq = np.empty(n, np.int64)
        for k, c in enumerate(ids.tolist()):
            sel = packed.topic == k
            m = int(sel.sum())
            seq[sel] = self._seq[c] + np.arange(m)
            self._seq[c] += m
        self._loose_to_segment()
        sizes = packed.length + MESSAGE_HEADER
        a = 0
        while a < n:
            cum = np.cumsum(sizes[a:])
            k = int(np.searchsorted(cum, self.chunk_size - self._pending_defs.count - self._bytes, side="right"))
            b = min(n, a + k + 1)
            self._segments.append((cid[a:b], seq[a:b], packed.t_ns[a:b], packed.buf, packed.off[a:b],
                                   packed.length[a:b]))
            self._bytes += int(cum[b - a - 1])
            self.messages_written += b - a
            if k < n - a:
                self._finish_chunk()
            a = b
        return n

    def _loose_to_segment(self) -> None:
        if not self._cids:
            return
        lens = np.fromiter(map(len, self._data), np.int64, count=len(self._data))
        off = np.zeros(lens.size, np.int64)
        np.cumsum(lens[:-1], out=off[1:])
        try:
            times = np.asarray(self._times, np.int64)
        except OverflowError:
            self._bad_time(max(self._times))
        if int(times.min()) < 0:  # one check per chunk, not per message
            self._bad_time(int(times.min()))
        self._segments.append((np.asarray(self._cids, np.int64), np.asarray(self._seqs, np.int64),
                               times, np.frombuffer(b"".join(self._data), np.uint8), off, lens))
        self._cids, self._times, self._seqs, self._data = [], [], [], []

    def _bad_time(self, t: int) -> NoReturn:
        self._fail(f"log_time {t} ns is outside 0..{_T_MAX} ns (MCAP's u64, int64 here): refusing to write it")

    def write_columns(self, topic: str, schema_name: str, t_ns: np.ndarray,
                      columns: Mapping[str, np.ndarray | list], constants: Mapping[str, Any] | None = None) -> None:
        """One message per row: ``{name: columns[name][i], ..., **constants}``. NaN becomes null."""
        names = list(columns)
        cols = [np.asarray(columns[n]).tolist() for n in names]
        extra = dict(constants or {})
        for i, t in enumerate(np.asarray(t_ns, np.int64).tolist()):
            msg = {n: _clean(c[i]) for n, c in zip(names, cols, strict=True)}
            msg.update(extra)
            self.write_encoded(topic, schema_name, t, json.dumps(msg, allow_nan=False).encode())

    def _finish_chunk(self) -> None:
        from mcap.records import Chunk, ChunkIndex

        self._loose_to_segment()
        if not self._segments:
            return
        import zstandard

        defs = self._pending_defs.end()
        records: list[bytes] = []
        record_offsets: list[np.ndarray] = []
        pos = len(defs)
        for sc, sq, st, buf, off, length in self._segments:
            rec, rec_off = pack_records(sc, sq, st, buf, off, length)
            records.append(rec.tobytes())
            record_offsets.append(rec_off + pos)
            pos += rec.size
        cid = np.concatenate([sg[0] for sg in self._segments])
        t = np.concatenate([sg[2] for sg in self._segments])
        rec_off = np.concatenate(record_offsets)
        body = defs + b"".join(records)
        self._segments, self._bytes = [], 0
        compressed = zstandard.compress(body)
        t0, t1 = int(t.min()), int(t.max())
        chunk_start = self._pos
        chunk_len = self._emit_record(Chunk(compression="zstd", data=compressed, message_start_time=t0,
                                            message_end_time=t1, uncompressed_crc=zlib.crc32(body),
                                            uncompressed_size=len(body)))
        index_start = self._pos
        offsets: dict[int, int] = {}
        parts = []
        pos = 0
        for c in dict.fromkeys(cid.tolist()):  # channels in order of first message
            sel = cid == c
            entries = np.empty((int(sel.sum()), 2), "<u8")
            entries[:, 0] = t[sel]
            entries[:, 1] = rec_off[sel]
            raw = entries.tobytes()
            offsets[c] = index_start + pos
            rec = struct.pack("<BQHI", 0x07, 2 + 4 + len(raw), c, len(raw)) + raw
            parts.append(rec)
            pos += len(rec)
            self._counts[c] += int(entries.shape[0])
        self._emit(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(message_start_time=t0, message_end_time=t1,
                                              chunk_start_offset=chunk_start, chunk_length=chunk_len,
                                              message_index_offsets=offsets, message_index_length=pos,
                                              compression="zstd", compressed_size=len(compressed),
                                              uncompressed_size=len(body)))
        self._t_min = t0 if self._t_min is None else min(self._t_min, t0)
        self._t_max = max(self._t_max, t1)
        self._n_chunks += 1

    def flush(self) -> None:
        """Finish the chunk in progress and flush the file (readers of a finished file see it on close)."""
        with self._guard("flushing"):
            self._finish_chunk()
            self._fh.flush()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Write the last chunk and the summary and close the file; raises :class:`OutputError` if any of it
        fails (also a failure of the final flush of the OS file). Safe to call twice."""
        if self._closed:
            return
        try:
            with self._guard("finishing the file (last chunk, summary, footer)"):
                self._finish()
                self._fh.flush()
        except BaseException:
            self._closed = True
            with contextlib.suppress(OSError):
                self._fh.close()
            raise
        self._closed = True
        with self._guard("closing the file"):
            self._fh.close()

    def _finish(self) -> None:
        from mcap.data_stream import RecordBuilder
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self._finish_chunk()
        self._emit_record(DataEnd(data_section_crc=self._crc))
        summary_start = self._pos
        b = RecordBuilder()
        groups: list[Any] = []
        stats = Statistics(message_count=self.messages_written, schema_count=len(self._schema_recs),
                           channel_count=len(self._channel_recs), attachment_count=0,
                           metadata_count=len(self._metadata_indexes), chunk_count=self._n_chunks,
                           message_start_time=self._t_min or 0, message_end_time=self._t_max,
                           channel_message_counts={c: n for c, n in self._counts.items()})
        for opcode, recs in ((0x03, self._schema_recs), (0x04, self._channel_recs), (0x0B, [stats]),
                             (0x08, self._chunk_indexes), (0x0D, self._metadata_indexes)):
            if not recs:
                continue
            g0 = b.count
            for r in recs:
                r.write(b)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                        group_length=b.count - g0))
        offset_start = summary_start + b.count
        for g in groups:
            g.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", 0x02, 20, summary_start, offset_start), crc)
        self._fh.write(summary)
        fb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc).write(fb)
        self._fh.write(fb.end() + MAGIC)

    def __enter__(self) -> "McapJsonWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def iter_json_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, dict]]:
    """(topic, log_time_ns, decoded JSON) in log_time order.

    Read with :class:`~roadstream.io.mcap_source.McapSource`'s scan (no summary needed: a file whose
    summary holds no channel copies reads the same; damage is logged and skipped, as in a replay). A
    payload that is not JSON is logged and skipped."""
    src = _open_source(path)
    wanted = set(topics) if topics else None
    for ch, t, data in src.raw_messages(wanted):
        if ch.message_encoding != "json":
            continue
        try:
            msg = json.loads(data)
        except (ValueError, RecursionError) as exc:
            from .issues import IssueKind

            src.issues.add(IssueKind.MALFORMED_RECORD, f"{path}: {ch.topic} message at log_time {t} does not "
                           f"decode ({exc}): skipped", t_ns=t)
            continue
        yield ch.topic, t, msg


def _open_source(path: str | Path) -> Any:
    from .fields import InputError
    from .mcap_source import McapMapping, McapSource

    try:
        return McapSource(path, McapMapping(fields={}))
    except InputError as exc:
        raise ValueError(f"{str(path)!r} is not a readable MCAP file: {exc}") from None


def topics_of(path: str | Path) -> dict[str, str]:
    """{topic: schema name} of an MCAP file: from its summary when that lists every channel with messages,
    else from a scan of the file (chunks included)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - no or unreadable summary: scan instead
        summary = None
    if summary is not None and summary.channels and summary.statistics is not None and set(
            summary.statistics.channel_message_counts) <= set(summary.channels):
        return {ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
                for ch in summary.channels.values()}
    src = _open_source(path)
    return {ch.topic: src.schema_name(ch) for ch in src.channels().values()}


def read_columns(path: str | Path, topic: str, fields: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """All messages of one JSON topic as columns: ``t_ns`` plus one array per field.

    Numeric fields become float64 (null -> NaN); others stay object arrays.
    """
    times: list[int] = []
    rows: list[dict] = []
    for _topic, t, msg in iter_json_messages(path, [topic]):
        times.append(t)
        rows.append(msg)
    names = list(fields) if fields is not None else (list(rows[0]) if rows else [])
    out: dict[str, np.ndarray] = {"t_ns": np.asarray(times, np.int64)}
    for n in names:
        vals = [r.get(n) for r in rows]
        if all(v is None or isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            out[n] = np.array([np.nan if v is None else v for v in vals], float)
        else:
            out[n] = np.array(vals, dtype=object)
    return out
