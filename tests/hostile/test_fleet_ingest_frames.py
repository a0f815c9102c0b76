"""fleet-ingest, hostile frames: whatever one frame's bytes, only that frame is lost (a counted FrameError)."""

from __future__ import annotations

import struct

import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.ingest import FleetIngestService
from roadstream.io.frame_fast import FrameDecoder
from roadstream.io.zenoh_codec import FrameError, decode_frame, encode_frame


def raw_frame(header: bytes, body: bytes = b"") -> bytes:
    return b"RSL1" + struct.pack("<I", len(header)) + header + body


def hostile_frames() -> dict[str, bytes]:
    good = encode_frame(3, {"estimate": H.grid(10)})
    return {
        "nested header": raw_frame(b"[" * 100_000),
        "nested object": raw_frame(b'{"seq":1,"ports":' + b'{"a":' * 50_000 + b"1" + b"}" * 50_000 + b"}"),
        "seq 5000 digits": good.replace(b'{"seq":3', b'{"seq":' + b"9" * 5000),
        "seq Infinity": raw_frame(b'{"seq":Infinity}'),
        "seq 1e400": raw_frame(b'{"seq":1e400}'),
        "rows Infinity": raw_frame(b'{"seq":1,"ports":[{"port":"e","rows":Infinity,"columns":[]}]}'),
        "negative rows": raw_frame(b'{"seq":1,"ports":[{"port":"e","rows":-1,"columns":[]}]}', b"\0" * 16),
        "ports not a list": raw_frame(b'{"seq":1,"ports":5}'),
        "header a list": raw_frame(b"[1,2]"),
        "object dtype": raw_frame(b'{"seq":1,"ports":[{"port":"e","rows":1,"columns":[["x","|O",[]]]}]}',
                                  b"\0" * 24),
        "zero-size dtype, huge dims": raw_frame(
            b'{"seq":1,"ports":[{"port":"e","rows":0,"columns":[["x","V0",[4611686018427387904,4]]]}]}'),
        "huge dims": raw_frame(b'{"seq":1,"ports":[{"port":"e","rows":0,"columns":[["x","<f8",'
                               b'[4611686018427387904,4611686018427387904]]]}]}'),
        "dims of 40 axes": raw_frame(b'{"seq":1,"ports":[{"port":"e","rows":0,"columns":[["x","<f8",[' +
                                     b",".join([b"0"] * 40) + b"]]]}]}"),
        "header over the limit": raw_frame(b'{"seq":1,"reason":"' + b"x" * (2 << 20) + b'"}'),
    }


@pytest.mark.parametrize("name", sorted(hostile_frames()))
def test_every_hostile_frame_is_a_frame_error(name):
    """decode_frame and the cached-layout decoder raise FrameError (a ValueError) and nothing else."""
    data = hostile_frames()[name]
    with pytest.raises(FrameError):
        decode_frame(data)
    dec = FrameDecoder()
    dec.decode(encode_frame(3, {"estimate": H.grid(10)}))  # a layout cached (the fast path)
    with pytest.raises(FrameError):
        dec.decode(data)


def test_a_nested_header_fails_only_its_frame_and_is_counted():
    """The 100 000 '[' header: before, a RecursionError failed the whole tick (every vehicle's frames lost)."""
    sess = H.FakeSession()
    svc = FleetIngestService(sess, link="main", tick_s=0.05)
    b = H.grid(40)
    for i in range(4):
        svc.on_frame("good", encode_frame(i, {"estimate": b.slice(10 * i, 10 * i + 10)}))
        svc.on_frame("evil", hostile_frames()["nested header"])
        svc.on_frame("evil2", hostile_frames()["seq 5000 digits"])
    out = svc.tick()
    assert out.vehicles == ["good"] and int(out.counts[0]) == 38  # 2 rows held by the chain's delays
    assert svc.stats["bad_frames"] == 8 and svc.stats["errors"] >= 8
    msgs = "\n".join(svc.errors)
    assert "vehicle 'evil': frame dropped, does not decode" in msgs and "RecursionError" in msgs
    assert "vehicle 'evil2'" in msgs
    svc.on_frame("good", encode_frame(4, {}, eos=True))
    svc.tick()
    assert sess.rows("good") == 40
