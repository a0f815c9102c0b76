"""Fleet ingest: the batched chain equals the single-vehicle stages; ragged ticks; Zenoh end to end; bad input."""

from __future__ import annotations

import functools
import re
import threading
import time

import numpy as np
import pytest

from roadstream.core.batch import Batch
from roadstream.fleet.ingest import (
    ESTIMATE_COLUMNS,
    FleetEstimator,
    FleetIngestService,
    FleetOutput,
    FleetParams,
)

DUR = 24.0  # s: past the warm-up, the convergence timeout and a dozen road-class fits


@functools.cache
def drive(seed: int, scenario: str = "P2", dur: float = DUR) -> Batch:
    """A resampled-grid batch as the vehicle half sends it (port 'estimate')."""
    from roadstream.scenarios import get_scenario, simulate

    d = simulate(get_scenario(scenario), seed=seed, duration_s=dur)
    n = d.t_ns.size
    gap = np.zeros(n)
    if seed == 3:
        gap[700] = 1.0  # a resampler gap: resets the NARX delay lines
    return Batch(d.t_ns + seed * 1_000_000_000, {
        "acc_sprung": d.suspension["acc_sprung"], "acc_unsprung": d.suspension["acc_unsprung"],
        "speed": d.truth["speed"] * (1.0 + 0.1 * seed), "distance": d.truth["distance"],
        "latitude": np.full(n, 48.0 + seed), "longitude": np.full(n, 11.0), "gap": gap})


@functools.cache
def reference(seed: int, chunk: int = 1000, mode: str = "fusion") -> Batch:
    """The single-vehicle chain of config/split_cloud.yaml: narx -> pasckf -> arbiter (fusion), stage by stage."""
    from roadstream.fleet.ingest.estimator import class_phase
    from roadstream.stages.arbiter import Arbiter
    from roadstream.stages.narx import Narx
    from roadstream.stages.pasckf import Pasckf

    # the vehicle's class fits at its fleet-ingest phase; fleet-ingest does not identify the car (identify_s 0)
    # and runs the network (estimator narx), not the stage's default Eq. 5 inverse: the stages configured so
    narx = Narx({"class_phase": class_phase(f"car{seed}", 100), "estimator": "narx", "identify_s": 0.0})
    pasckf = Pasckf({"sigma_acc": 0.001, "identify_s": 0.0, "sigma_acc_auto": False})
    arb = Arbiter({"mode": mode})
    for s in (narx, pasckf, arb):
        s.open()
    out: list[Batch] = []

    def down(b1: dict, from_pasckf: bool = False) -> None:
        if "out" not in b1:
            return
        b2 = b1 if from_pasckf else pasckf.process({"in": b1["out"]})
        if "out" in b2:
            out.append(arb.process({"in": b2["out"]})["out"])

    d = drive(seed)
    for i in range(0, len(d), chunk):
        down(narx.process({"in": d.slice(i, i + chunk)}))
    down(narx.flush())
    down(pasckf.flush(), from_pasckf=True)
    return Batch.concat(out)


def run_fleet(est: FleetEstimator, seeds: list[int], sizes) -> dict[str, Batch]:
    """Feed each vehicle its drive in chunks of sizes(vehicle, step) rows (< 0: it stopped); flush at the end."""
    pos = {s: 0 for s in seeds}
    parts: list[FleetOutput] = []
    k = 0
    while any(pos[s] < len(drive(s)) for s in seeds):
        inputs = {}
        for s in seeds:
            n = sizes(s, k)
            if n < 0:
                pos[s] = len(drive(s))
            if pos[s] < len(drive(s)) and n > 0:
                inputs[f"car{s}"] = drive(s).slice(pos[s], pos[s] + n)
                pos[s] += n
        parts.append(est.step(inputs))
        k += 1
    parts.append(est.end([f"car{s}" for s in seeds]))
    return FleetOutput.join(parts)


def assert_matches(got: Batch, ref: Batch, tol: float = 1e-9) -> None:
    assert len(got) == len(ref)
    np.testing.assert_array_equal(got.t_ns, ref.t_ns)
    for col in ("elevation", "pasckf_elevation", "narx_elevation"):
        scale = max(1e-3, float(np.nanmax(np.abs(ref[col]))))
        np.testing.assert_allclose(got[col], ref[col], rtol=0, atol=tol * scale, err_msg=col)
    for col in ("source", "road_class", "converged", "narx_gq", "gamma"):
        np.testing.assert_array_equal(got[col], ref[col], err_msg=col)
    for col in ("sigma", "weight", "eta", "pasckf_sigma", "stroke_rate"):
        r = ref[col]
        fin = np.isfinite(r)
        np.testing.assert_array_equal(np.isfinite(got[col]), fin, err_msg=col)
        np.testing.assert_allclose(got[col][fin], r[fin], rtol=1e-7, atol=1e-12, err_msg=col)


SEEDS = [1, 2, 3]


def test_fleet_equals_single_vehicle_chain_and_chunking() -> None:
    """(a) V = 3 vehicles, different data: equals three single-vehicle stage chains; chunked == one pass."""
    whole = run_fleet(FleetEstimator(FleetParams(), capacity=1), SEEDS, lambda s, k: 10_000)
    ticks = run_fleet(FleetEstimator(FleetParams(), capacity=1), SEEDS, lambda s, k: 10)
    for s in SEEDS:
        ref = reference(s)
        assert np.unique(ref["road_class"]).size >= 2  # the class (so gamma) changes along the P2 road
        assert (ref["source"] == 2).any()  # the fused estimate is in use
        assert_matches(whole[f"car{s}"], ref)
        assert_matches(ticks[f"car{s}"], ref)
        for col in ESTIMATE_COLUMNS:  # chunked == one pass, to the bit
            np.testing.assert_array_equal(ticks[f"car{s}"][col], whole[f"car{s}"][col], err_msg=col)


def test_paper_mode_equals_the_stages_and_params_are_the_stages() -> None:
    """Paper mode (the arbiter's Sect. 4.2 rules and its 0.05 Hz high-pass) in fleet-ingest equals the stages;
    FleetParams holds the stages' own Params classes; what ingest cannot run is refused by name."""
    from roadstream.stages.arbiter import ArbiterStageParams
    from roadstream.stages.narx import NarxParams
    from roadstream.stages.pasckf import FilterParams

    p = FleetParams(arbiter=ArbiterStageParams(mode="paper"))
    assert isinstance(p.narx, NarxParams) and isinstance(p.pasckf, FilterParams)
    got = run_fleet(FleetEstimator(p, capacity=1), [3], lambda s, k: 7 + k % 13)["car3"]
    ref = reference(3, mode="paper")
    assert {1.0, 2.0} <= set(np.unique(ref["source_reason"]).tolist())  # pasckf and narx_eta both in use
    assert_matches(got, ref)
    assert FleetParams(sigma_acc=0.02).pasckf.sigma_acc == 0.02
    with pytest.raises(ValueError, match=r"narx.identify_s = 30.0 is not supported"):
        FleetParams(narx=NarxParams(estimator="narx"))
    with pytest.raises(ValueError, match=r"narx.estimator = 'inverse'"):
        FleetParams(narx=NarxParams(identify_s=0.0))


def test_unequal_counts_and_a_vehicle_that_stops() -> None:
    """(b) ragged ticks (1..23 rows, some ticks none) and a vehicle that stops half way leave the others exact."""
    rng = np.random.default_rng(7)
    table = rng.integers(0, 24, size=(4, 4000))
    table[:, ::17] = 0

    def sizes(s: int, k: int) -> int:
        if s == 2 and k >= 150:  # car2 stops sending (no end frame)
            return -1
        return int(table[s, k]) if s != 1 else 10

    out = run_fleet(FleetEstimator(FleetParams(), capacity=2), SEEDS, sizes)
    for s in (1, 3):
        assert_matches(out[f"car{s}"], reference(s))
    # car2: what it sent before it stopped is estimated exactly as the single chain fed the same rows
    n2 = sum(int(table[2, k]) for k in range(150))
    got = out["car2"]
    ref = reference(2)
    assert len(got) == n2  # flushed at the end: every row it sent came out once
    np.testing.assert_allclose(got["elevation"][: n2 - 2], ref["elevation"][: n2 - 2], rtol=0, atol=1e-11)


def test_slots_grow_and_padding_keeps_state_exact() -> None:
    """Many slots (capacity doubling) and lanes with few rows: equal to running each vehicle alone."""
    seeds = [1, 2]
    alone = {s: run_fleet(FleetEstimator(FleetParams(), capacity=1), [s], lambda v, k: 10)[f"car{s}"]
             for s in seeds}
    both = run_fleet(FleetEstimator(FleetParams(), capacity=1), seeds, lambda v, k: 10 if v == 1 else 3 + k % 8)
    for s in seeds:
        for col in ESTIMATE_COLUMNS:
            np.testing.assert_array_equal(both[f"car{s}"][col], alone[s][col], err_msg=col)


# ---- over Zenoh ---------------------------------------------------------------------------------
@pytest.fixture()
def zenoh_pair():
    """(service session listening on a fresh loopback port, a connected client session factory)."""
    from fleet_helpers import free_port

    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    srv = open_session(ZenohSettings(mode="peer", listen=(ep,)))
    clients = []

    def client():
        c = open_session(ZenohSettings(mode="peer", connect=(ep,)))
        clients.append(c)
        return c

    yield srv, client
    for c in clients:
        c.close()
    srv.close()


class Collector:
    """Subscribes to every vehicle's estimate frames; remembers them per vehicle, in order."""

    def __init__(self, session) -> None:
        from roadstream.io.zenoh_codec import decode_frame

        self.frames: dict[str, list] = {}
        self.lock = threading.Lock()

        def on(sample) -> None:
            vid = str(sample.key_expr).split("/")[3]
            f = decode_frame(sample.payload.to_bytes())
            with self.lock:
                self.frames.setdefault(vid, []).append(f)

        self.sub = session.declare_subscriber("roadstream/@v1/vehicle/*/estimate/fleet", on)

    def ended(self, vid: str) -> bool:
        with self.lock:
            return any(f.eos for f in self.frames.get(vid, []))

    def rows(self, vid: str) -> Batch:
        with self.lock:
            fs = list(self.frames[vid])
        assert [f.seq for f in fs] == list(range(len(fs)))  # nothing lost, in order
        return Batch.concat([f.batches["estimate"] for f in fs if not f.eos])


def publish(session, vid: str, b: Batch, rows: int = 10, period_s: float = 0.0, start_seq: int = 0) -> int:
    import zenoh

    from roadstream.fleet.ingest import IngestError  # noqa: F401 - the module imports cleanly here
    from roadstream.io.zenoh_codec import encode_frame

    pub = session.declare_publisher(f"roadstream/@v1/vehicle/{vid}/link/main",
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)
    seq = start_seq
    for i in range(0, len(b), rows):
        pub.put(encode_frame(seq, {"estimate": b.slice(i, i + rows)}))
        seq += 1
        if period_s:
            time.sleep(period_s)
    pub.put(encode_frame(seq, {}, eos=True, reason="end_of_stream"))
    return seq


def wait(pred, timeout: float = 20.0) -> None:
    t_end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.02)


def test_end_to_end_over_zenoh(zenoh_pair) -> None:
    """(c) 3 vehicle publishers -> FleetIngestService -> a subscriber gets every vehicle's estimate, no row lost."""
    srv, client = zenoh_pair
    svc = FleetIngestService(srv, link="main", tick_s=0.05).start()
    col = Collector(client())
    pubs = [client() for _ in SEEDS]
    time.sleep(0.5)  # routes settle
    data = {s: drive(s).slice(0, 1200) for s in SEEDS}
    threads = [threading.Thread(target=publish, args=(pubs[i], f"car{s}", data[s], 10 + 3 * i, 0.002))
               for i, s in enumerate(SEEDS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        wait(lambda: all(col.ended(f"car{s}") for s in SEEDS))
    finally:
        svc.stop()
    assert svc.stats["errors"] == 0 and svc.stats["lost"] == 0, list(svc.errors)
    offline = run_fleet(FleetEstimator(FleetParams()), SEEDS, lambda s, k: 1200 if k == 0 else -1)
    for s in SEEDS:
        got = col.rows(f"car{s}")
        assert len(got) == 1200  # every row once
        np.testing.assert_array_equal(got.t_ns, data[s].t_ns)
        ref = offline[f"car{s}"]
        for c in ESTIMATE_COLUMNS:
            np.testing.assert_array_equal(got[c], ref[c], err_msg=c)
    assert svc.stats["samples_in"] == svc.stats["samples_out"] == 3600


def test_bad_input_is_reported_and_others_go_on(zenoh_pair, caplog) -> None:
    """(d) a frame that does not decode, a missing column, a wrong shape, time going back: reported, others go on."""
    import zenoh

    from roadstream.io.zenoh_codec import encode_frame

    srv, client = zenoh_pair
    svc = FleetIngestService(srv, link="main", tick_s=0.05).start()
    col = Collector(client())
    c = client()
    time.sleep(0.5)
    bad = {v: c.declare_publisher(f"roadstream/@v1/vehicle/{v}/link/main",
                                  congestion_control=zenoh.CongestionControl.BLOCK) for v in ("junk", "nocol", "shape")}
    good = drive(1).slice(0, 300)
    bad["junk"].put(b"not a frame at all")
    b2 = drive(2).slice(0, 10)
    bad["nocol"].put(encode_frame(0, {"estimate": b2.select(["acc_unsprung", "speed"])}))
    bad["shape"].put(encode_frame(0, {"estimate": Batch(b2.t_ns, {**b2.data, "acc_sprung": np.ones((10, 2))})}))
    publish(c, "car1", good.slice(0, 150), start_seq=0)  # ends after 150 rows
    wait(lambda: col.ended("car1"))
    time.sleep(0.2)
    svc.stop()
    msgs = "\n".join(svc.errors)
    assert "vehicle 'junk'" in msgs and "does not decode" in msgs and "b'not '" in msgs
    assert "vehicle 'nocol'" in msgs and "'acc_sprung' is missing" in msgs
    assert "vehicle 'shape'" in msgs and "'acc_sprung'" in msgs and "(10, 2)" in msgs
    assert len(col.rows("car1")) == 150  # the good vehicle is estimated in full
    # time going backwards: named with the value
    est = FleetEstimator(FleetParams())
    est.step({"car9": good.slice(0, 20)})
    with pytest.raises(ValueError, match=r"vehicle 'car9': field 't_ns' = \d+ is not after"):
        est.step({"car9": good.slice(5, 30)})


# ---- the fast per-frame path ---------------------------------------------------------------------
def _frames_for_codec() -> list[bytes]:
    from roadstream.io.zenoh_codec import encode_frame

    b = drive(1).slice(0, 10)
    two = Batch(b.t_ns, {**b.data, "m": np.arange(20.0).reshape(10, 2), "i": np.arange(10, dtype=np.int32)},
                {"k": [1, 2]})
    out = []
    for seq in (0, 1, 9, 10, 99, 100, 12345, -3):
        out.append(encode_frame(seq, {"estimate": b}))
        out.append(encode_frame(seq, {"estimate": b.slice(0, 3), "other": two}))
    out += [encode_frame(7, {}, eos=True, reason="end_of_stream"), encode_frame(8, {"estimate": b.slice(0, 0)}),
            encode_frame(3, {"estimate": b.select(["speed"])}), encode_frame(11, {"estimate": b}, eos=True)]
    return out


def _same_frame(f, g) -> None:
    assert (f.seq, f.eos, f.reason, list(f.batches)) == (g.seq, g.eos, g.reason, list(g.batches))
    for k in f.batches:
        a, c = f.batches[k], g.batches[k]
        assert a.columns == c.columns and dict(a.meta) == dict(c.meta)
        np.testing.assert_array_equal(a.t_ns, c.t_ns)
        assert a.t_ns.dtype == c.t_ns.dtype
        for col in a.columns:
            assert a[col].dtype == c[col].dtype and a[col].shape == c[col].shape
            np.testing.assert_array_equal(a[col], c[col])


def test_fast_decoder_equals_decode_frame() -> None:
    """FrameDecoder (cached layouts) gives exactly decode_frame's frames, on the first sight and cached."""
    from roadstream.io.frame_fast import FrameDecoder
    from roadstream.io.zenoh_codec import decode_frame

    dec = FrameDecoder()
    frames = _frames_for_codec()
    for _ in range(2):
        for data in frames:
            _same_frame(dec.decode(data), decode_frame(data))
            _same_frame(dec.decode(bytearray(data)), decode_frame(data))
    assert dec.hits > dec.misses > 0


def test_fast_decoder_same_errors_for_bad_frames() -> None:
    """Bad frames raise decode_frame's FrameError with decode_frame's message, even when the layout is cached."""
    import struct

    from roadstream.io.frame_fast import FrameDecoder
    from roadstream.io.zenoh_codec import FrameError, decode_frame, encode_frame

    good = encode_frame(5, {"estimate": drive(1).slice(0, 10)})
    hl = struct.unpack_from("<I", good, 4)[0]
    bad = [b"not a frame at all", b"", good[:7], good[:-8], good + b"\0" * 8, good[:-1],
           good[:4] + struct.pack("<I", len(good)) + good[8:],  # header overruns
           good.replace(b'{"seq":5', b'{"seq":x'), good.replace(b'{"seq":5', b'{"seq":05'),
           good.replace(b'{"seq":5', b'{"seq":5.'), good[:8] + b"{" + good[9:],
           good.replace(b'"rows":10', b'"rows":11'), good.replace(b'"<f8"', b'"<q8"', 1),
           good[:4] + struct.pack("<I", hl - 1) + good[8:]]
    dec = FrameDecoder()
    dec.decode(good)  # the layout is cached now
    for data in bad:
        try:
            want = decode_frame(data)
        except FrameError as exc:
            with pytest.raises(FrameError) as got:
                dec.decode(data)
            assert str(got.value) == str(exc), data[:40]
        else:  # some edits still decode: then equally
            _same_frame(dec.decode(data), want)


def test_estimate_encoder_equals_encode_frame() -> None:
    """EstimateEncoder writes encode_frame's bytes for one-port float64 estimate frames."""
    from roadstream.io.frame_fast import EstimateEncoder
    from roadstream.io.zenoh_codec import encode_frame

    rng = np.random.default_rng(1)
    N, A = 7, 5
    cols = {c: rng.normal(size=(N, A)) for c in ESTIMATE_COLUMNS}
    cols["elevation"][2, 1] = np.nan
    t = rng.integers(0, 1 << 62, size=(N, A))
    out = FleetOutput([f"v{i}" for i in range(A)], np.full(A, N, np.int64), cols, t)
    enc = EstimateEncoder(ESTIMATE_COLUMNS)
    for n in (1, 4, 7):
        seqs = [0, 9, 10, 123456, 7]
        got = enc.frames(seqs, np.arange(A), n, t, cols)
        for i in range(A):
            b = out.batch(i).slice(0, n)
            assert got[i] == encode_frame(seqs[i], {"estimate": b})


class _FakeSession:
    """Records session.put calls (key, payload) as the service makes them."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key, payload, **kw) -> None:
        self.puts.append((str(key), bytes(payload)))


def test_service_bulk_ticks_equal_the_estimator() -> None:
    """Ragged ticks through the service's bulk path (several frames a tick, layouts that differ, a frame
    with extra columns, one lacking the optional ones) give what FleetEstimator.step gives the same rows."""
    from roadstream.io.zenoh_codec import decode_frame, encode_frame

    sess = _FakeSession()
    svc = FleetIngestService(sess, link="main", tick_s=0.05)
    rng = np.random.default_rng(3)
    pos = {s: 0 for s in SEEDS}
    seq = {s: 0 for s in SEEDS}
    est = FleetEstimator(FleetParams())
    ref_parts: list[FleetOutput] = []
    for k in range(60):
        inputs = {}
        for s in SEEDS:
            chunks = []
            for _ in range(int(rng.integers(0, 4))):  # 0..3 frames this tick
                n = 10 if s == 1 else int(rng.integers(1, 15))
                b = drive(s).slice(pos[s], pos[s] + n)
                pos[s] += n
                if s == 3 and k % 7 == 0:
                    b = b.with_columns(extra=np.ones(len(b)))  # a different layout, same input columns
                if s == 2:
                    b = b.select(["acc_sprung", "acc_unsprung", "speed", "gap"])  # no optional columns
                svc.on_frame(f"car{s}", encode_frame(seq[s], {"estimate": b}))
                seq[s] += 1
                chunks.append(b.select([c for c in b.columns if c != "extra"]))
            if chunks:
                inputs[f"car{s}"] = Batch.concat(chunks)
        svc.tick()
        ref_parts.append(est.step(inputs))
    for s in SEEDS:
        svc.on_frame(f"car{s}", encode_frame(seq[s], {}, eos=True))
    svc.tick()
    ref_parts.append(est.end([f"car{s}" for s in SEEDS]))
    assert svc.stats["errors"] == 0, list(svc.errors)
    ref = FleetOutput.join(ref_parts)
    got: dict[str, list] = {}
    for key, payload in sess.puts:
        got.setdefault(key.split("/")[3], []).append(decode_frame(payload))
    for s in SEEDS:
        fs = got[f"car{s}"]
        assert [f.seq for f in fs] == list(range(len(fs))) and fs[-1].eos
        b = Batch.concat([f.batches["estimate"] for f in fs if not f.eos])
        np.testing.assert_array_equal(b.t_ns, ref[f"car{s}"].t_ns)
        for c in ESTIMATE_COLUMNS:
            np.testing.assert_array_equal(b[c], ref[f"car{s}"][c], err_msg=c)


def test_service_bulk_path_reports_bad_lanes() -> None:
    """In the bulk path a vehicle whose times go back is reported (vehicle, field, value) and dropped alone."""
    from roadstream.io.zenoh_codec import encode_frame

    svc = FleetIngestService(_FakeSession(), link="main", tick_s=0.05)
    d1, d2 = drive(1), drive(2)
    svc.on_frame("a", encode_frame(0, {"estimate": d1.slice(0, 10)}))
    svc.on_frame("b", encode_frame(0, {"estimate": d2.slice(0, 10)}))
    svc.tick()
    svc.on_frame("a", encode_frame(1, {"estimate": d1.slice(5, 15)}))  # t goes back
    svc.on_frame("b", encode_frame(1, {"estimate": d2.slice(10, 20)}))
    svc.on_frame("c", encode_frame(0, {"estimate": Batch(d1.t_ns[:10][::-1].copy(), {
        k: v[:10] for k, v in d1.data.items()})}))  # not increasing within the frame
    out = svc.tick()
    msgs = "\n".join(svc.errors)
    assert svc.stats["errors"] == 2
    assert re.search(r"vehicle 'a': field 't_ns' = \d+ is not after the last sample \d+", msgs)
    assert re.search(r"vehicle 'c': field 't_ns' = \d+ does not increase", msgs)
    assert out.vehicles == ["b"]


@pytest.mark.parametrize("handler,out_mode", [("callback", "publisher"), ("fifo", "session")])
def test_handlers_over_zenoh(zenoh_pair, handler, out_mode) -> None:
    """Both subscriber modes and both output modes deliver every row, bit-identical to the estimator."""
    srv, client = zenoh_pair
    svc = FleetIngestService(srv, link="main", tick_s=0.05, handler=handler, publish=out_mode).start()
    col = Collector(client())
    c = client()
    time.sleep(0.5)
    publish(c, "car2", drive(2).slice(0, 400), 10, 0.001)
    try:
        wait(lambda: col.ended("car2"))
    finally:
        svc.stop()
    assert svc.stats["errors"] == 0, list(svc.errors)
    got = col.rows("car2")
    ref = run_fleet(FleetEstimator(FleetParams()), [2], lambda s, k: 400 if k == 0 else -1)["car2"]
    for col_name in ESTIMATE_COLUMNS:
        np.testing.assert_array_equal(got[col_name], ref[col_name], err_msg=col_name)
