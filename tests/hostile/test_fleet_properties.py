"""Property tests of the decoders a peer on the network feeds: only the documented errors, no hang, bounded memory.

* link frames (fleet-ingest): ``decode_frame`` and ``FrameDecoder`` raise only FrameError on random bytes,
  on valid frames with bytes flipped, inserted, cut or their header rewritten; what decodes is a view of the
  frame (no allocation beyond it); both decoders agree;
* segment messages (the aggregator): ``decode_segment`` raises only SegmentError; ``Aggregator.ingest`` and
  ``MapStore.ingest`` never raise for any JSON value, valid segments with any field replaced by any JSON
  value included; the store's memory and database stay equal.
"""

from __future__ import annotations

import json
import struct
import tracemalloc

import numpy as np
import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.core.batch import Batch
from roadstream.fleet.aggregator import Aggregator, IngestResult, SegmentError, decode_segment
from roadstream.fleet.store import MapStore
from roadstream.io.frame_fast import FrameDecoder
from roadstream.io.zenoh_codec import FrameError, decode_frame, encode_frame

hypothesis = pytest.importorskip("hypothesis")
# the decorators need hypothesis at import time: after the skip, as in test_determinism_*.py
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FAST = settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.too_slow,
                                                                        HealthCheck.function_scoped_fixture])


def _valid_frames() -> list[bytes]:
    b = H.grid(6)
    two = Batch(b.t_ns, {"m": np.arange(12.0).reshape(6, 2), "i": np.arange(6, dtype=np.int32)}, {"k": [1]})
    return [encode_frame(4, {"estimate": b}), encode_frame(9, {"estimate": b.slice(0, 2), "x": two}, stream="s1"),
            encode_frame(2, {}, eos=True, reason="end_of_stream"), encode_frame(0, {"estimate": b.slice(0, 0)})]


VALID = _valid_frames()
JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True) |
                    st.text(max_size=12),
                    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=5),
                    max_leaves=20)


def _decode_both(data: bytes) -> None:
    """Both decoders: FrameError or the same frame; a decoded frame's arrays are views of the frame's bytes."""
    tracemalloc.start()
    try:
        try:
            f = decode_frame(data)
        except FrameError as exc:
            f, err = None, str(exc)
        dec = FrameDecoder()
        for v in VALID:  # layouts cached: the fast path sees the bytes too
            dec.decode(v)
        try:
            g = dec.decode(data)
        except FrameError as exc:
            assert f is None and str(exc) == err
            g = None
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * len(data) + (4 << 20)  # bounded by the frame's size (plus the decoders' own)
    if f is not None:
        assert g is not None and (g.seq, g.eos, g.reason, g.stream, list(g.batches)) == \
            (f.seq, f.eos, f.reason, f.stream, list(f.batches))
        assert -(1 << 63) <= f.seq < 1 << 63
        for b in f.batches.values():
            assert b.t_ns.nbytes <= len(data)
            for name in b.columns:
                assert b[name].nbytes <= len(data) and b[name].shape[0] == len(b)


@FAST
@given(st.binary(max_size=400))
def test_random_bytes(data):
    _decode_both(data)
    _decode_both(b"RSL1" + struct.pack("<I", len(data)) + data)


@FAST
@given(st.sampled_from(VALID), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6),
       st.integers(0, 10**6), st.binary(max_size=20), st.integers(0, 10**6))
def test_mutated_valid_frames(frame, flips, cut, insert, at):
    data = bytearray(frame)
    for pos, val in flips:
        data[pos % len(data)] = val
    _decode_both(bytes(data))
    _decode_both(frame[: cut % (len(frame) + 1)])
    k = at % (len(frame) + 1)
    _decode_both(frame[:k] + insert + frame[k:])


@FAST
@given(st.sampled_from(VALID), JSON, st.sampled_from(["seq", "eos", "reason", "stream", "ports", "rows", "columns",
                                                      "port", "meta", "dims", "dtype"]))
def test_valid_frames_with_a_header_field_replaced(frame, value, field):
    end = 8 + struct.unpack_from("<I", frame, 4)[0]
    header = json.loads(frame[8:end])
    target = header
    if field in ("rows", "columns", "port", "meta", "dims", "dtype"):
        if not header["ports"]:
            return
        target = header["ports"][0]
        if field in ("dims", "dtype"):
            if not target["columns"]:
                return
            target["columns"][0][2 if field == "dims" else 1] = value
            field = None
    if field is not None:
        target[field] = value
    text = json.dumps(header, separators=(",", ":")).encode()
    pad = b"\0" * ((-(8 + len(text))) % 8)
    body = frame[end + (-end) % 8:]
    _decode_both(b"RSL1" + struct.pack("<I", len(text)) + text + pad + body)


@FAST
@given(st.binary(max_size=300) | JSON.map(lambda v: json.dumps(v).encode()))
def test_decode_segment_raises_only_segment_error(payload):
    try:
        msg = decode_segment(payload)
    except SegmentError:
        return
    assert isinstance(msg, dict)
    r = Aggregator().ingest("car1", 1, msg)
    assert isinstance(r, IngestResult)


SEGMENT_FIELDS = ["iri", "iri_sigma", "road_class", "confidence", "gq_n0", "start", "end", "start_distance",
                  "end_distance", "samples", "valid", "flags", "events", "speed_mean"]


@FAST
@given(st.lists(st.tuples(st.sampled_from(SEGMENT_FIELDS), JSON), max_size=3), JSON, st.integers(0, 5))
def test_aggregator_never_raises(replace, anything, k):
    agg = Aggregator()
    msg = H.segment(48.0 + 0.0009 * k, 11.0, iri=2.0 + k)
    for name, value in replace:
        msg[name] = value
    for item in [("car1", k, msg), ("car1", k, anything), ("car2", k, {"start": anything, "end": anything}),
                 (anything, k, msg), ("car3", anything, msg)]:
        r = agg.ingest(*item)
        assert isinstance(r, IngestResult) and r.status in ("fused", "duplicate", "rejected")
        if r.status == "rejected":
            assert r.code and r.reason
    assert agg.counts["rejected"] == sum(agg.rejected_by.values())
    assert len(agg.ingest_many([anything, (1, 2), ("car1", k, msg)])) == 3


@settings(max_examples=40, deadline=5000, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(["car1", "car2", "car3"]), st.integers(0, 20),
                          st.lists(st.tuples(st.sampled_from(SEGMENT_FIELDS), JSON), max_size=2)),
                min_size=1, max_size=12))
def test_store_memory_equals_database_whatever_the_batch(tmp_path_factory, spec):
    db = tmp_path_factory.mktemp("p") / "m.sqlite"
    items = []
    for v, k, replace in spec:
        msg = H.segment(48.0 + 0.0009 * (k % 4), 11.0, iri=2.0 + 0.1 * k, start_distance=float(k))
        for name, value in replace:
            msg[name] = value
        items.append((v, k, msg))
    with MapStore(db) as s:
        res = s.ingest(items)
        assert len(res) == len(items)
        mem = H.cell_view(s)
        fused = s.stats()["fused"]
    with MapStore(db) as s:
        assert H.cell_view(s) == mem and s.stats()["fused"] == fused
