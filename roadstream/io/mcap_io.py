"""MCAP recordings: a JSON + JSON Schema writer and a columnar reader.

The writer follows the mcap lifecycle (start -> register schema/channel -> add_message ->
finish), chunked with zstd, integer-nanosecond ``log_time`` (= the sample time) and
``publish_time``. Channels are JSON with a ``jsonschema`` schema, which Foxglove reads.
Floats are written with Python's shortest round-trip repr, so a reader gets back the
exact float64 values.

>>> import tempfile, os, numpy as np
>>> path = os.path.join(tempfile.mkdtemp(), "x.mcap")
>>> with McapJsonWriter(path) as w:
...     w.write_columns("/vehicle/speed", "roadstream.Speed", np.array([0, 20_000_000]), {"speed": np.array([10.0, 10.5])})
>>> read_columns(path, "/vehicle/speed")["speed"].tolist()
[10.0, 10.5]
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from .schemas import schema_bytes

__all__ = ["McapJsonWriter", "read_columns", "iter_json_messages", "topics_of"]


class McapJsonWriter:
    """Write JSON messages with JSON Schemas to an MCAP file. Safe to ``close()`` twice."""

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, library: str = "roadstream",
                 metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages_written = 0
        self._closed = False
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def channel(self, topic: str, schema_name: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._writer.register_schema(name=schema_name, encoding="jsonschema", data=schema_bytes(schema_name))
                self._schemas[schema_name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    def write(self, topic: str, schema_name: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        self.write_encoded(topic, schema_name, log_time_ns, json.dumps(message, allow_nan=False).encode())

    def write_encoded(self, topic: str, schema_name: str, log_time_ns: int, data: bytes) -> None:
        cid = self.channel(topic, schema_name)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        t = int(log_time_ns)
        self._writer.add_message(channel_id=cid, log_time=t, publish_time=t, data=data, sequence=seq)
        self.messages_written += 1

    def write_columns(self, topic: str, schema_name: str, t_ns: np.ndarray,
                      columns: Mapping[str, np.ndarray | list], constants: Mapping[str, Any] | None = None) -> None:
        """One message per row: ``{name: columns[name][i], ..., **constants}``. NaN becomes null."""
        names = list(columns)
        cols = [np.asarray(columns[n]).tolist() for n in names]
        extra = dict(constants or {})
        for i, t in enumerate(np.asarray(t_ns, np.int64).tolist()):
            msg = {n: _clean(c[i]) for n, c in zip(names, cols)}
            msg.update(extra)
            self.write_encoded(topic, schema_name, t, json.dumps(msg, allow_nan=False).encode())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._fh.close()

    def __enter__(self) -> "McapJsonWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def iter_json_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, dict]]:
    """(topic, log_time_ns, decoded JSON) in log_time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None,
                                                                log_time_order=True):
            if channel.message_encoding != "json":
                continue
            yield channel.topic, message.log_time, json.loads(message.data)


def topics_of(path: str | Path) -> dict[str, str]:
    """{topic: schema name} of an MCAP file, from its summary."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except McapError as exc:
            raise ValueError(f"{str(path)!r} is not a readable MCAP file: {exc}") from None
    if summary is None:
        return {}
    return {ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
            for ch in summary.channels.values()}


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
