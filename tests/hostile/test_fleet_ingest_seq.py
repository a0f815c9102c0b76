"""fleet-ingest, hostile sequence numbers and end frames: one forged frame neither ends nor silences a vehicle."""

from __future__ import annotations

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.ingest import FleetIngestService
from roadstream.io.zenoh_codec import decode_frame, encode_frame


def service() -> tuple[FleetIngestService, object]:
    sess = H.FakeSession()
    return FleetIngestService(sess, link="main", tick_s=0.05), sess


def test_an_end_frame_of_another_stream_is_ignored_and_counted():
    """Before: anyone's end frame with a plausible seq stopped the vehicle. Now the end frame must carry the
    vehicle's stream id (and fit its seq window); else it is ignored and counted."""
    svc, sess = service()
    b = H.grid(60)
    for i in range(3):
        svc.on_frame("car1", encode_frame(i, {"estimate": b.slice(10 * i, 10 * i + 10)}, stream="s-car1"))
    svc.tick()
    svc.on_frame("car1", encode_frame(3, {}, eos=True, stream="forged"))  # another stream id
    svc.on_frame("car1", encode_frame(3, {}, eos=True))  # no stream id
    svc.on_frame("car1", encode_frame(10**18, {}, eos=True, stream="s-car1"))  # far outside the seq window
    svc.tick()
    assert svc.stats["eos_ignored"] == 3 and svc.stats["ended"] == 0
    for i in range(3, 6):
        svc.on_frame("car1", encode_frame(i, {"estimate": b.slice(10 * i, 10 * i + 10)}, stream="s-car1"))
    svc.on_frame("car1", encode_frame(6, {}, eos=True, stream="s-car1"))  # its own end frame ends it
    svc.tick()
    assert svc.stats["ended"] == 1 and svc.stats["lost"] == 0
    assert sess.rows("car1") == 60  # every row estimated once
    assert decode_frame(sess.puts[-1][1]).eos
    assert "vehicle 'car1': end frame ignored" in "\n".join(svc.errors)


def test_a_seq_of_10_18_does_not_silence_the_vehicle():
    """Before: a frame with seq 10^18 made every later real frame a 'duplicate': the vehicle was silenced."""
    svc, sess = service()
    b = H.grid(100)
    for i in range(10):
        svc.on_frame("car1", encode_frame(i, {"estimate": b.slice(10 * i, 10 * i + 10)}))
        if i == 4:
            svc.on_frame("car1", encode_frame(10**18, {"estimate": H.grid(10, t0_ns=10**17)}))
            svc.on_frame("car1", encode_frame(-5, {"estimate": H.grid(10, t0_ns=10**17)}))  # just below: a duplicate
            svc.on_frame("car1", encode_frame(-10**18, {"estimate": H.grid(10, t0_ns=10**17)}))
            svc.on_frame("car1", encode_frame(10**18 + 7, {}, eos=True))  # nor does a forged end frame end it
        svc.tick()
    svc.on_frame("car1", encode_frame(10, {}, eos=True))
    svc.tick()
    assert sess.rows("car1") == 100 and svc.stats["ended"] == 1
    assert svc.stats["seq_rejected"] == 2 and svc.stats["eos_ignored"] == 1
    assert svc.stats["lost"] == 0 and svc.stats["duplicates"] == 1


def test_a_restarted_sender_is_a_new_stream_not_silence():
    """A vehicle that restarts counting from 0 (new stream id or none) is followed after a few frames, as a new
    stream: the old stream is ended (its held rows flushed), the new one estimated from its first frame."""
    for new_id in ("s2", ""):
        svc, sess = service()
        b = H.grid(500)
        for i in range(40):
            svc.on_frame("car1", encode_frame(i, {"estimate": b.slice(10 * i, 10 * i + 10)}, stream="s1"))
        svc.tick()
        c = H.grid(100, t0_ns=2_000_000_000_000, seed=1)
        for i in range(10):
            svc.on_frame("car1", encode_frame(i, {"estimate": c.slice(10 * i, 10 * i + 10)}, stream=new_id))
            svc.tick()
        svc.on_frame("car1", encode_frame(10, {}, eos=True, stream=new_id))
        svc.tick()
        assert svc.stats["new_streams"] == 1 and svc.stats["ended"] == 2, svc.stats
        fs = sess.estimates()["car1"]
        ends = [f for f in fs if f.eos]
        assert [f.reason for f in ends] == ["new_stream", "end_of_stream"]
        assert sess.rows("car1") == 400 + 100  # both streams, every row once
