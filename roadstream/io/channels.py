"""The channels a sink serves: each topic's schema and encodings, and a batch turned into its messages.

Shared by the sinks that publish the v1 contract (:mod:`roadstream.io.contract`) as typed channels
-- the MCAP file sink (``roadstream/stages/mcap_sink.py``) and the Foxglove live sink
(``roadstream/stages/foxglove_sink.py``) -- so that a recording and a live view carry the same
topics, bytes, schema names and encodings (messages ``json``, schemas ``jsonschema``, the JSON
Schemas of ``roadstream/schemas/``).

>>> spec = channel_spec("/estimate/road")
>>> spec.schema_name, spec.message_encoding, spec.schema_encoding
('roadstream.RoadEstimate', 'json', 'jsonschema')
>>> sorted(PORT_TOPICS["segments"])
['/map/segments', '/segments']
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from ..core.batch import Batch
from ..fleet.geojson import FOXGLOVE_TOPIC as MAP_TOPIC
from .contract import TOPIC_SCHEMAS, encode, encode_packed
from .mcap_fast import Packed
from .schemas import schema_bytes

__all__ = ["CHANNEL_SCHEMAS", "ChannelSpec", "MAP_TOPIC", "MESSAGE_ENCODING", "PACKED_MIN_ROWS",
           "PORT_TOPICS", "SCHEMA_ENCODING", "channel_spec", "encoded", "messages", "topics_in",
           "valid_fixes"]

MESSAGE_ENCODING = "json"
"""Every channel's message encoding (Foxglove and the MCAP spec's well-known name)."""

SCHEMA_ENCODING = "jsonschema"
"""Every channel's schema encoding: the JSON Schemas shipped in ``roadstream/schemas/``."""

PACKED_MIN_ROWS = 64
"""From this many rows a batch is encoded column by column (:func:`~roadstream.io.contract.encode_packed`);
below it row by row, where the columnar path's fixed cost (~30 array calls) is more than the rows' own."""

CHANNEL_SCHEMAS: dict[str, str] = {**TOPIC_SCHEMAS, MAP_TOPIC: "foxglove.GeoJSON"}
"""Topic -> schema name: the contract's topics, plus ``/map/segments`` (the drive's segments as one
``foxglove.GeoJSON`` FeatureCollection coloured by IRI, :mod:`roadstream.fleet.geojson`)."""

PORT_TOPICS: dict[str, tuple[str, ...]] = {
    "estimate": ("/estimate/road", "/estimate/narx", "/estimate/pasckf", "/estimate/sckf",
                 "/estimate/smoother", "/vehicle/identified"),
    "segments": ("/segments", MAP_TOPIC),
    "suspension": ("/vehicle/suspension",),
    "speed": ("/vehicle/speed",),
    "gps": ("/vehicle/gps",),
    "truth": ("/truth/road",),
}
"""Sink input port -> every topic it can give (which of them appear depends on the batch's columns;
``/map/segments`` is derived from ``/segments`` by the sinks that draw the map)."""


@dataclass(frozen=True)
class ChannelSpec:
    """One channel as a sink declares it: topic, schema name and the two encodings."""

    topic: str
    schema_name: str
    message_encoding: str = MESSAGE_ENCODING
    schema_encoding: str = SCHEMA_ENCODING

    @property
    def schema_data(self) -> bytes:
        """The JSON Schema's bytes, as published in the package."""
        return schema_bytes(self.schema_name)


def channel_spec(topic: str) -> ChannelSpec:
    """The channel of ``topic``; a ``ValueError`` names the topic and the known ones."""
    name = CHANNEL_SCHEMAS.get(topic)
    if name is None:
        raise ValueError(f"unknown topic {topic!r}; known: {sorted(CHANNEL_SCHEMAS)}")
    return ChannelSpec(topic, name)


def valid_fixes(batch: Batch) -> tuple[Batch, int]:
    """The GPS rows foxglove.LocationFix can hold, and how many were left out: latitude and longitude
    are required numbers (a fix without them is omitted, not written as null); a missing altitude (also
    required) is written as 0.0, as for a source without altitude (position_covariance_type 0, unknown)."""
    if len(batch) == 0 or "latitude" not in batch.data or "longitude" not in batch.data:
        return batch, 0
    ok = np.isfinite(batch.data["latitude"]) & np.isfinite(batch.data["longitude"])
    alt = batch.data.get("altitude")
    fix_alt = alt is not None and not np.isfinite(alt).all()
    if ok.all() and not fix_alt:
        return batch, 0
    data = {c: np.asarray(v)[ok] for c, v in batch.data.items()}
    if fix_alt:
        data["altitude"] = np.where(np.isfinite(data["altitude"]), data["altitude"], 0.0)
    return Batch(batch.t_ns[ok], data), int((~ok).sum())


def encoded(port: str, batch: Batch) -> Packed | Iterator[tuple[str, int, bytes]]:
    """The batch's messages: a :class:`~roadstream.io.mcap_fast.Packed` (column by column) for a batch of
    at least :data:`PACKED_MIN_ROWS` rows of a kind the columnar path covers, else the row-by-row
    ``(topic, log_time_ns, JSON bytes)`` iterator of :func:`~roadstream.io.contract.encode` (equal bytes,
    equal order: tests/io/test_mcap_fast.py)."""
    packed = encode_packed(port, batch) if len(batch) >= PACKED_MIN_ROWS else None
    return packed if packed is not None else encode(port, batch)


def messages(port: str, batch: Batch) -> Iterator[tuple[str, int, bytes]]:
    """``(topic, log_time_ns, JSON bytes)`` for every message of ``batch``, in write order, whichever path
    :func:`encoded` took (for a sink that hands messages over one by one)."""
    enc = encoded(port, batch)
    if not isinstance(enc, Packed):
        yield from enc
        return
    topics = enc.topics
    yield from zip((topics[k] for k in enc.topic.tolist()), enc.t_ns.tolist(), enc.payloads(), strict=True)


def topics_in(port: str, batch: Batch) -> tuple[str, ...]:
    """The contract topics ``batch`` gives (not the derived ``/map/segments``), known before encoding it
    all: a one-topic port's topic, or the topics the estimate's first row encodes to (its columns decide
    which estimators appear). ``/vehicle/identified`` appears only with a row that carries it."""
    if len(batch) == 0:
        return ()
    if port != "estimate":
        topics = PORT_TOPICS.get(port)
        if topics is None:
            raise ValueError(f"unknown port kind {port!r}; known: {sorted(PORT_TOPICS)}")
        return topics[:1]
    return tuple(dict.fromkeys(topic for topic, _t, _m in encode(port, batch.slice(0, 1))))
