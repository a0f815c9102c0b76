"""Recover an MCAP file whose writer died (SIGKILL, power loss, a full disk): ``roadstream recover FILE``.

A writer killed in the middle leaves the header, the complete chunks (each followed by its message
indexes), perhaps a partial chunk, and no data end, summary or footer. Readers that need the
summary (indexed reads, Foxglove's seek) refuse such a file. :func:`recover` walks the records from
the start by their framing (opcode, length), keeps every complete record -- schemas, channels,
messages (from chunks whose CRC and decompression check out, and loose ones), metadata,
attachments -- and stops at the first record that runs past the end of the file (the partial
chunk). A damaged chunk in the middle (bad CRC, bad compression) is skipped and counted, not the
end of the walk. The records kept are written, in file order, to a fresh file with the mcap
library's writer (chunked, zstd, with summary, indexes and statistics), plus a metadata record
``roadstream.recovered`` saying what was dropped; the new file is read back with its summary before
it replaces anything.

>>> import tempfile, os, numpy as np
>>> from roadstream.io.mcap_io import McapJsonWriter
>>> d = tempfile.mkdtemp(); p = os.path.join(d, "cut.mcap")
>>> w = McapJsonWriter(p, chunk_size=64)
>>> for i in range(3):
...     w.write_columns("/vehicle/speed", "roadstream.Speed", np.array([i]), {"speed": np.array([1.0])}); w.flush()
>>> w._fh.flush(); size = os.path.getsize(p); w._fh.close()  # killed before close(): no summary
>>> r = recover(p, os.path.join(d, "ok.mcap"))
>>> r.messages, r.chunks, r.complete
(3, 3, False)
"""

from __future__ import annotations

import io
import itertools
import mmap
import os
import struct
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

__all__ = ["RecoverReport", "recover", "scan", "walk"]

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x09, 0x0C, 0x0F
MAX_RECORD = 1 << 32  # a length beyond this is damage, not a record (the library's own limit is 4 GiB)


@dataclass
class RecoverReport:
    """What :func:`recover` found and wrote."""

    path: str
    out: str | None = None
    size: int = 0
    complete: bool = False  # the file had a data end record (nothing was cut off)
    good_until: int = 0  # end offset of the last complete record kept
    stopped: str = ""  # why the walk stopped before the end of the file ("" if it reached it)
    chunks: int = 0
    chunks_damaged: int = 0
    messages: int = 0
    messages_without_channel: int = 0
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    damage: list[str] = field(default_factory=list)

    @property
    def dropped_bytes(self) -> int:
        return self.size - self.good_until

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["dropped_bytes"] = self.dropped_bytes
        return d

    def format(self) -> str:
        head = (f"{self.path}: {'complete' if self.complete else 'cut off'}, {self.messages} messages in "
                f"{self.chunks} complete chunks kept")
        if self.chunks_damaged:
            head += f", {self.chunks_damaged} damaged chunks skipped"
        if self.messages_without_channel:
            head += f", {self.messages_without_channel} messages without a channel dropped"
        if not self.complete:
            head += f"; {self.dropped_bytes} bytes after offset {self.good_until} dropped ({self.stopped})"
        if self.out:
            head += f" -> {self.out}"
        return head


def _stream(body: bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(body))


def scan(path: str | Path) -> tuple[RecoverReport, list[Any]]:
    """The records of ``path`` that can be kept, in file order, and the report of the walk (all in memory:
    :func:`recover` streams them instead).

    Raises :class:`~roadstream.io.inputs.InputError` when the file is not MCAP (no magic).
    """
    rep = RecoverReport(str(path))
    records = list(walk(path, rep))
    return rep, records


def _check_magic(path: Path) -> None:
    from .fields import InputError

    try:
        with open(path, "rb") as fh:
            magic = fh.read(len(MAGIC))
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not an MCAP file") from None
    if magic != MAGIC:
        raise InputError(f"{path}: not an MCAP file (no MCAP magic at the start)")


def _record_end(mm: Any, pos: int, size: int, rep: RecoverReport) -> int | None:
    """The end offset of the record at ``pos``; None (and ``rep.stopped`` says why) when it runs past the end."""
    if pos + 9 > size:
        rep.stopped = f"a record header cut off at offset {pos}"
        return None
    op = mm[pos]
    (length,) = struct.unpack_from("<Q", mm, pos + 1)
    end = pos + 9 + length
    if length > MAX_RECORD or end > size:
        rep.stopped = f"record opcode 0x{op:02x} at offset {pos} is {length} bytes long, past the end of the file"
        return None
    return end


def _chunk_records(body: bytes, pos: int, rep: RecoverReport) -> list[Any]:
    """The records of the chunk at ``pos`` (CRC and decompression checked); [] and counted as damaged if not."""
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    try:
        out = breakup_chunk(Chunk.read(_stream(body)), validate_crc=True)
    except Exception as exc:  # noqa: BLE001 - any failure is damage to this chunk
        rep.chunks_damaged += 1
        rep.damage.append(f"chunk at offset {pos}: {type(exc).__name__}: {exc}")
        return []
    rep.chunks += 1
    return out


def _parse_record(op: int, body: bytes, length: int, pos: int, rep: RecoverReport) -> list[Any]:
    """The keepable records in one record's ``body``: the record itself, or a chunk's contents; none for a data
    end (``rep.complete``) or an opcode not kept. A record that does not parse is damage noted in ``rep``."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

    readers: dict[int, Any] = {OP_HEADER: Header, OP_SCHEMA: Schema, OP_CHANNEL: Channel, OP_METADATA: Metadata,
                               OP_ATTACHMENT: Attachment}
    try:
        if op == OP_CHUNK:
            return _chunk_records(body, pos, rep)
        if op == OP_MESSAGE:
            return [Message.read(_stream(body), length)]
        if op == OP_DATA_END:
            rep.complete = True
        elif op in readers:
            return [readers[op].read(_stream(body))]
    except Exception as exc:  # noqa: BLE001 - a record that does not parse is damage
        rep.damage.append(f"record opcode 0x{op:02x} at offset {pos}: {type(exc).__name__}: {exc}")
    return []


def walk(path: str | Path, rep: RecoverReport) -> Iterator[Any]:
    """Yield the keepable records of ``path`` in file order, filling ``rep`` as it goes (see the module)."""
    path = Path(path)
    _check_magic(path)
    with open(path, "rb") as fh:
        size = rep.size = os.fstat(fh.fileno()).st_size
        rep.good_until = pos = len(MAGIC)
        if size == pos:
            rep.stopped = "nothing after the magic"
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            while pos < size:
                end = _record_end(mm, pos, size, rep)
                if end is None:
                    break
                body = mm[pos + 9:end]  # a copy (bytes)
                out = _parse_record(mm[pos], body, end - pos - 9, pos, rep)
                del body
                pos = rep.good_until = end
                yield from out
                if rep.complete:
                    break
    if rep.complete:
        rep.good_until = size  # the summary and footer after the data end are rebuilt, not lost
    elif not rep.stopped:
        rep.stopped = "the file ends after a complete record, without a data end record (the writer never finished)"


def _write(records: Iterable[Any], out: Path, rep: RecoverReport, chunk_size: int) -> None:
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    it = iter(records)
    first = next(it, None)
    header = first if isinstance(first, Header) else None  # the first record after the magic
    with open(out, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        library = (header.library if header is not None else "") or "unknown"
        w.start(profile=header.profile if header is not None else "", library=f"{library}; roadstream recover")
        if first is not None and header is None:
            it = itertools.chain([first], it)
        schema_ids: dict[int, int] = {0: 0}
        channel_ids: dict[int, int] = {}
        seen_schemas: dict[int, tuple[str, str, bytes]] = {}
        seen_channels: dict[int, tuple[str, str, int, tuple]] = {}
        for r in it:
            if isinstance(r, Message):
                cid = channel_ids.get(r.channel_id)
                if cid is None:
                    rep.messages_without_channel += 1
                    continue
                w.add_message(cid, r.log_time, r.data, r.publish_time, r.sequence)
                rep.messages += 1
            elif isinstance(r, Schema):
                key = (r.name, r.encoding, bytes(r.data))
                if seen_schemas.get(r.id) == key:
                    continue  # repeated in a later chunk
                seen_schemas[r.id] = key
                schema_ids[r.id] = w.register_schema(r.name, r.encoding, bytes(r.data))
                rep.schemas += 1
            elif isinstance(r, Channel):
                key = (r.topic, r.message_encoding, r.schema_id, tuple(sorted(r.metadata.items())))
                if seen_channels.get(r.id) == key:
                    continue
                if r.schema_id not in schema_ids:
                    rep.damage.append(f"channel {r.id} ({r.topic}) names schema {r.schema_id}, never seen: dropped")
                    continue
                seen_channels[r.id] = key
                channel_ids[r.id] = w.register_channel(r.topic, r.message_encoding, schema_ids[r.schema_id],
                                                       dict(r.metadata))
                rep.channels += 1
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
                rep.metadata += 1
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, bytes(r.data))
                rep.attachments += 1
        w.add_metadata("roadstream.recovered", {
            "source": rep.path, "complete": str(rep.complete).lower(), "dropped_bytes": str(rep.dropped_bytes),
            "stopped": rep.stopped, "chunks_damaged": str(rep.chunks_damaged),
            "messages_without_channel": str(rep.messages_without_channel)})
        w.finish()
        fh.flush()
        os.fsync(fh.fileno())


def _verify(out: Path, messages: int) -> None:
    """Read the new file back with the library, through its summary; raise if it does not hold ``messages``."""
    from mcap.reader import make_reader

    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            raise OSError(f"{out}: the recovered file has no summary")
        if summary.statistics.message_count != messages:
            raise OSError(f"{out}: the recovered file's summary counts {summary.statistics.message_count} "
                          f"messages, {messages} were written")
        n = sum(1 for _ in reader.iter_messages(log_time_order=False))
        if n != messages:
            raise OSError(f"{out}: {n} messages read back, {messages} written")


def recover(path: str | Path, out: str | Path | None = None, *, chunk_size: int = 1 << 20) -> RecoverReport:
    """Rewrite ``path`` (default: in place, atomically) as a complete MCAP file of everything readable in it.

    Returns the :class:`RecoverReport`. The output is written to a temporary file beside the target,
    read back through its summary, then renamed over the target: the original is replaced only by a
    file that holds every message the walk found.
    """
    path = Path(path)
    target = Path(out) if out is not None else path
    _check_magic(path)
    rep = RecoverReport(str(path))
    records = walk(path, rep)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".recover", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        _write(records, tmp, rep, chunk_size)
        _verify(tmp, rep.messages)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    rep.out = str(target)
    return rep
