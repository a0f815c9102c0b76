"""fleet-ingest, fake vehicle ids: the slots are capped, idle vehicles evicted, their memory freed."""

from __future__ import annotations

import numpy as np

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.ingest import FleetEstimator, FleetIngestService, FleetOutput, FleetParams
from roadstream.io.zenoh_codec import decode_frame, encode_frame


def test_fake_ids_are_refused_beyond_the_cap_and_idle_ones_are_evicted_and_freed():
    """Before: every fake id got a slot, and slots (35 kB of state each) were never freed: 20 000 ids, 700 MB."""
    clock = H.FakeClock()
    sess = H.FakeSession()
    svc = FleetIngestService(sess, link="main", tick_s=0.05, max_vehicles=32, idle_timeout_s=5.0, clock=clock)
    est = svc.estimator
    base = est.state_nbytes()
    frame = encode_frame(0, {"estimate": H.grid(10)})
    for i in range(300):
        svc.on_frame(f"fake{i}", frame)
    svc.tick()
    assert svc.stats["refused"] == 300 - 32 and est.live == 32 and svc.stats["vehicles"] == 32
    assert est.state_nbytes() <= 2 * 32 / 16 * base  # 32 slots, not 300
    assert len(svc._vid_of) <= 4 * 32 and "refused" in "\n".join(svc.errors)
    # a vehicle that keeps sending keeps its slot while the fakes go idle; then they are ended and freed
    b = H.grid(200, t0_ns=5_000_000_000, seed=3)
    for k in range(12):
        clock.t += 0.5
        svc.on_frame("fake0", encode_frame(1 + k, {"estimate": b.slice(10 * k, 10 * k + 10)}))
        svc.tick()
    assert svc.stats["evicted"] == 31 and est.live == 1 and svc.stats["vehicles"] == 1
    assert est.cap == 16 and est.state_nbytes() < 1.2 * base  # back to the initial capacity: memory freed
    ends = [f for key, f in ((k_, decode_frame(p)) for k_, p in sess.puts) if f.eos]
    assert len(ends) == 31 and all(f.reason == "idle_timeout" for f in ends)
    assert sess.rows("fake0") == 10 + 120 - 2  # its stream went on (2 rows held by the chain)
    for i in range(300, 310):  # new vehicles get slots again
        svc.on_frame(f"fake{i}", frame)
    svc.tick()
    assert est.live == 11 and svc.stats["refused"] == 300 - 32 + 0


def test_a_freed_slot_given_to_a_new_vehicle_starts_from_a_fresh_state():
    """Slot reuse and compaction keep every vehicle's estimate as if it had been alone."""
    seq = [H.grid(300, seed=s) for s in range(4)]
    alone = {}
    for s in range(4):
        e = FleetEstimator(FleetParams(), capacity=2)
        alone[s] = FleetOutput.join([e.step({f"v{s}": seq[s].slice(i, i + 10)}) for i in range(0, 300, 10)]
                                    + [e.end([f"v{s}"])])[f"v{s}"]
    est = FleetEstimator(FleetParams(), capacity=2)
    parts = []
    for i in range(0, 300, 10):  # v0, v1 first; v1 ends half way, v2 takes its slot, then v3
        inputs = {"v0": seq[0].slice(i, i + 10)}
        if i < 150:
            inputs["v1"] = seq[1].slice(i, i + 10)
        else:
            inputs["v2"] = seq[2].slice(i - 150, i - 140)
        parts.append(est.step(inputs, end=["v1"] if i == 140 else ()))
        if i == 140:
            est.remove(["v1"])
    parts.append(est.end(["v0", "v2"]))
    est.remove(["v0", "v2"])
    parts += [est.step({"v3": seq[3].slice(i, i + 10)}) for i in range(0, 300, 10)] + [est.end(["v3"])]
    est.remove(["v3"])
    got = FleetOutput.join(parts)
    for s, n in ((0, 300), (1, 148), (2, 148), (3, 300)):  # v1, v2: 150 rows, the last 2 flushed (NaN)
        for c in ("elevation", "pasckf_elevation", "narx_elevation", "sigma"):
            np.testing.assert_array_equal(got[f"v{s}"][c][:n], alone[s][c][:n], err_msg=f"v{s} {c}")
    assert est.live == 0 and est.cap == 2


def test_compaction_keeps_the_survivors_exact():
    """After many vehicles leave, the state shrinks (live slots moved to the front); the survivor is unchanged."""
    seq = [H.grid(300, seed=s) for s in range(9)]
    e = FleetEstimator(FleetParams(), capacity=2)
    alone = FleetOutput.join([e.step({"v8": seq[8].slice(i, i + 10)}) for i in range(0, 300, 10)] + [e.end(["v8"])])
    est = FleetEstimator(FleetParams(), capacity=2)
    parts = [est.step({f"v{s}": seq[s].slice(i, i + 10) for s in range(9)}) for i in range(0, 150, 10)]
    assert est.cap == 16
    big = est.state_nbytes()
    parts.append(est.end([f"v{s}" for s in range(8)]))
    est.remove([f"v{s}" for s in range(8)])
    assert est.cap == 2 and est.slot_of == {"v8": 0} and est.state_nbytes() < big / 4
    parts += [est.step({"v8": seq[8].slice(i, i + 10)}) for i in range(150, 300, 10)] + [est.end(["v8"])]
    got = FleetOutput.join(parts)["v8"]
    for c in ("elevation", "pasckf_elevation", "narx_elevation", "sigma", "road_class"):
        np.testing.assert_array_equal(got[c], alone["v8"][c], err_msg=c)


def test_a_fast_sender_waits_for_later_ticks_and_a_huge_frame_is_dropped():
    """One vehicle's rows per tick are bounded (the tick's tables are rows x vehicles): the rest waits, in order,
    its end frame after it; a frame over max_frame_rows is dropped and counted."""
    sess = H.FakeSession()
    svc = FleetIngestService(sess, link="main", tick_s=0.05, max_frame_rows=500, max_tick_rows=1000)
    b = H.grid(5000)
    for i in range(10):
        svc.on_frame("fast", encode_frame(i, {"estimate": b.slice(500 * i, 500 * i + 500)}))
    svc.on_frame("fast", encode_frame(10, {}, eos=True))
    svc.on_frame("slow", encode_frame(0, {"estimate": H.grid(10)}))
    svc.on_frame("slow", encode_frame(1, {"estimate": H.grid(600, t0_ns=10**10)}))  # over max_frame_rows
    out = svc.tick()
    assert max(out.t_ns.shape[0], 0) <= 1000 and svc.stats["oversize"] == 1
    for _ in range(6):
        svc.tick()
    assert svc.stats["ended"] == 1 and sess.rows("fast") == 5000 and svc.stats["lost"] == 0
    fs = sess.estimates()["fast"]
    assert fs[-1].eos and [f.seq for f in fs] == list(range(len(fs)))
