"""fleet-ingest shards (issue 15, item 4): the split function, the argument checks, the overlap and
uncovered-vehicle counters, and 2 ``roadstream fleet-ingest --shard I/2`` processes over real Zenoh
(loopback, explicit endpoints, multicast off) splitting 1000 vehicles, each estimated exactly once."""

from __future__ import annotations

import json
import os
import signal
import string
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from roadstream.core.batch import Batch
from roadstream.fleet.ingest.shard import (
    HASH_SPACE,
    ShardSpec,
    VehicleFilter,
    check_disjoint,
    coverage,
    shard_of,
    vehicle_hash,
    vehicle_selector,
)
from roadstream.io.zenoh_session import free_loopback_port

ROOT = Path(__file__).resolve().parents[2]
ROWS, FRAMES = 10, 3  # each vehicle: 3 link frames of 10 rows (100 Hz), then its end frame


# ---- realistic vehicle ids ---------------------------------------------------------------------
def realistic_ids(n: int, seed: int = 0) -> list[str]:
    """n distinct ids of the kinds fleets use: VINs, UUIDs, number plates, sequential fleet ids, MACs."""
    rng = np.random.default_rng(seed)
    vin_chars = np.array(list("ABCDEFGHJKLMNPRSTUVWXYZ0123456789"))  # no I, O, Q
    wmis = ["WVW", "WBA", "WDB", "VF1", "ZFA", "1FT", "JTD", "SAL", "YV1", "TMB"]
    hexd = np.array(list(string.hexdigits[:16]))
    out: list[str] = []
    seen: set[str] = set()
    k = 0
    while len(out) < n:
        kind = k % 5
        if kind == 0:  # VIN: manufacturer, 8 random, year/plant, a serial
            v = wmis[k % 10] + "".join(rng.choice(vin_chars, 8)) + f"{int(rng.integers(0, 10**6)):06d}"
        elif kind == 1:  # UUID4
            h = "".join(rng.choice(hexd, 32))
            v = f"{h[:8]}-{h[8:12]}-4{h[13:16]}-a{h[17:20]}-{h[20:]}"
        elif kind == 2:  # a German number plate
            letters = "".join(rng.choice(list(string.ascii_uppercase), 2))
            v = f"{rng.choice(['M', 'B', 'HH', 'K', 'S', 'F'])}-{letters}-{int(rng.integers(1, 9999))}"
        elif kind == 3:  # sequential ids of a few fleets
            v = f"fleet-{'abc'[k % 3]}-{k // 5:06d}"
        else:  # a telematics unit's MAC
            v = "-".join(f"{int(b):02X}" for b in rng.integers(0, 256, 6))
        k += 1
        if v not in seen:
            seen.add(v)
            out.append(v)
    return out


# ---- the shard function ------------------------------------------------------------------------
def test_shard_of_is_stable_across_processes_and_hash_seeds() -> None:
    """Same shards in other interpreters with other PYTHONHASHSEEDs (Python's hash() would differ)."""
    ids = realistic_ids(300, seed=5)
    here = [[vehicle_hash(v) for v in ids], [shard_of(v, 7) for v in ids]]
    code = ("import json, sys; from roadstream.fleet.ingest.shard import shard_of, vehicle_hash; "
            "ids = json.load(sys.stdin); print(json.dumps([[vehicle_hash(v) for v in ids], "
            "[shard_of(v, 7) for v in ids], [hash(v) for v in ids]]))")
    salted = []
    for seed in ("0", "12345"):
        r = subprocess.run([sys.executable, "-c", code], input=json.dumps(ids), capture_output=True,
                           text=True, env={**os.environ, "PYTHONHASHSEED": seed}, cwd=ROOT, timeout=60,
                           check=True)
        got = json.loads(r.stdout)
        assert got[:2] == here
        salted.append(got[2])
    assert salted[0] != salted[1]  # the salted hash() really differs between those runs
    # pinned: a deployed fleet's split must not change with a roadstream upgrade (values of the definition,
    # BLAKE2b-64 personalised 'roadstream-shard', when it was introduced)
    assert vehicle_hash("car1") == 11460834438454258158
    assert vehicle_hash("WVWZZZ1JZXW000001") == 11910336804126012537


@pytest.mark.parametrize("n", [2, 3, 4, 8])
def test_the_split_is_balanced_for_realistic_ids(n: int) -> None:
    """10 000 ids of five kinds: every shard within 4 % of its share for N <= 4, and for N = 8 and each id
    kind alone (2000 ids: the sequential fleet ids are what a prefix split handles worst) within 4 binomial
    standard deviations (what a uniform hash gives)."""
    ids = realistic_ids(10_000, seed=1)
    for group in (ids, *(ids[k::5] for k in range(5))):
        c = Counter(shard_of(v, n) for v in group)
        assert sorted(c) == list(range(n))
        expect = len(group) / n
        worst = max(abs(c[i] - expect) / expect for i in range(n))
        sigma = ((1 - 1 / n) / expect) ** 0.5  # relative standard deviation of a shard's count
        assert worst < 4 * sigma, (n, len(group), dict(c))
        if len(group) == len(ids):
            print(f"\nN={n}: shard sizes {[c[i] for i in range(n)]} of {len(ids)} ids, worst "
                  f"{100 * worst:.2f} % off (1 sigma {100 * sigma:.2f} %)")
            if n <= 4:
                assert worst < 0.04, (n, dict(c))


def test_spec_owns_exactly_its_bounds_and_the_shards_partition() -> None:
    ids = realistic_ids(3000, seed=2)
    for n in (1, 2, 3, 5, 16):
        specs = [ShardSpec(i, n) for i in range(n)]
        assert coverage(specs) == (0.0, 0.0)
        for v in ids:
            h = vehicle_hash(v)
            owners = [s.index for s in specs if s.owns(v)]
            assert owners == [shard_of(v, n)]
            lo, hi = specs[owners[0]].bounds()
            assert lo <= h < hi
        assert specs[0].bounds()[0] == 0 and specs[-1].bounds()[1] == HASH_SPACE
    unc, ovl = coverage([ShardSpec(0, 2), ShardSpec(0, 2)])
    assert (unc, ovl) == (0.5, 0.5)
    unc, ovl = coverage([ShardSpec(0, 2), ShardSpec(1, 3), ShardSpec(2, 3)])  # mixed N: [1/3, 1/2) twice
    assert unc == 0.0 and abs(ovl - 1 / 6) < 1e-12
    assert coverage([None, ShardSpec(1, 4)]) == (0.0, 0.25)
    assert coverage([]) == (1.0, 0.0)


@pytest.mark.parametrize("text", ["2/2", "-1/2", "0/0", "a/b", "1", "1/2/3", " 0/2", "0/2 ", "0/5000", "",
                                  "1.0/2", "0x1/2", "999999999/1000000000"])
def test_invalid_shard_specs_are_refused_naming_the_value(text: str) -> None:
    with pytest.raises(ValueError, match="--shard") as e:
        ShardSpec.parse(text)
    assert repr(text) in str(e.value)


def test_valid_shard_specs() -> None:
    assert ShardSpec.parse("0/1") == ShardSpec(0, 1)
    assert ShardSpec.parse("3/4") == ShardSpec(3, 4) and str(ShardSpec(3, 4)) == "3/4"
    with pytest.raises(ValueError, match="I = 4"):
        ShardSpec(4, 4)


def test_vehicle_selectors() -> None:
    sel = vehicle_selector
    assert sel("roadstream/@v1/vehicle/fleet-a-*/**", "main") == "roadstream/@v1/vehicle/fleet-a-$*/link/main"
    assert sel("fleet-a-$*", "main") == "roadstream/@v1/vehicle/fleet-a-$*/link/main"
    assert sel("roadstream/@v1/vehicle/car1/link/x", "x") == "roadstream/@v1/vehicle/car1/link/x"
    assert sel("roadstream/@v1/vehicle/**", "main") == "roadstream/@v1/vehicle/*/link/main"
    assert sel("*-eu", "main") == "roadstream/@v1/vehicle/$*-eu/link/main"
    bad = {"roadstream/@v1/map/**": "must start with", "roadstream/@v1/vehicle/a/b/c": "only '/[*][*]'",
           "roadstream/@v1/vehicle/car1/link/other": "--link 'main'", "x?y": "not a valid Zenoh key",
           "": "1 to 256", "a" * 300: "1 to 256", "fleet-#": "not a valid Zenoh key",
           "roadstream/@v1/vehicle//**": "empty"}
    for expr, msg in bad.items():
        with pytest.raises(ValueError, match=msg) as e:
            sel(expr, "main")
        assert "--vehicles" in str(e.value)
    check_disjoint([sel("fleet-a-*", "main"), sel("fleet-b-*", "main")])
    with pytest.raises(ValueError, match="overlap"):
        check_disjoint([sel("fleet-a-*", "main"), sel("fleet-a-1*", "main")])
    f = VehicleFilter(None, (sel("fleet-a-*", "main"),))
    assert f.selected("fleet-a-001") and not f.selected("fleet-b-001") and not f.selected("fleet-a/x")


def test_cli_refuses_a_bad_shard_or_selector_at_startup(capsys) -> None:
    """Exit 2 with a message naming the option and the value, before any Zenoh session is opened."""
    from roadstream.cli import main

    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    with pytest.raises(SystemExit) as e:
        main(["fleet-ingest", "--listen", ep, "--shard", "2/2"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--shard" in err and "'2/2'" in err and "below N = 2" in err
    t0 = time.monotonic()
    assert main(["fleet-ingest", "--listen", ep, "--vehicles", "roadstream/@v1/vehicle/a/b"]) == 2
    err = capsys.readouterr().err
    assert "--vehicles 'roadstream/@v1/vehicle/a/b'" in err
    assert main(["fleet-ingest", "--listen", ep, "--vehicles", "fleet-a-*", "--vehicles", "fleet-a-7*"]) == 2
    assert "overlap" in capsys.readouterr().err
    assert time.monotonic() - t0 < 10  # refused up front (no session, no warm-up)


# ---- the service: frames of other shards are dropped, counted ----------------------------------
def grid(n: int, t0_ns: int = 1_000_000_000, seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    t = t0_ns + np.arange(n, dtype=np.int64) * 10_000_000
    return Batch(t, {"acc_sprung": rng.normal(0, 0.3, n), "acc_unsprung": rng.normal(0, 2.0, n),
                     "speed": np.full(n, 12.0), "distance": 0.12 * np.arange(n), "latitude": np.full(n, 48.0),
                     "longitude": np.full(n, 11.0), "gap": np.zeros(n)})


def link_frames() -> list[bytes]:
    """One vehicle's stream, shared by every vehicle (pre-encoded once, as tools/fleet_ingest_bench.py does
    it)."""
    from roadstream.io.zenoh_codec import encode_frame

    b = grid(ROWS * FRAMES)
    return [encode_frame(f, {"estimate": b.slice(ROWS * f, ROWS * (f + 1))}) for f in range(FRAMES)] + \
        [encode_frame(FRAMES, {}, eos=True, reason="end_of_stream")]


class _Puts:
    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key, payload, **kw) -> None:
        self.puts.append((str(key), bytes(payload)))


def test_a_shard_estimates_only_its_vehicles() -> None:
    from roadstream.fleet.ingest import FleetIngestService

    ids = realistic_ids(40, seed=3)
    sess = _Puts()
    svc = FleetIngestService(sess, tick_s=0.05, shard=ShardSpec(1, 3))
    for f in link_frames():
        for v in ids:
            svc.on_frame(v, f)
        svc.tick()
    mine = {v for v in ids if shard_of(v, 3) == 1}
    published = {k.split("/")[3] for k, _ in sess.puts}
    assert published == mine and 0 < len(mine) < len(ids)
    assert svc.stats["ended"] == len(mine) and svc.stats["samples_out"] == ROWS * FRAMES * len(mine)
    assert svc.stats["foreign_frames"] == (FRAMES + 1) * (len(ids) - len(mine))
    assert svc.stats["frames"] == (FRAMES + 1) * len(mine)
    with pytest.raises(ValueError, match="--vehicles 'a/b'"):
        FleetIngestService(sess, vehicles=["a/b"])


# ---- overlap and uncovered vehicles over real Zenoh ---------------------------------------------
def _session(listen=(), connect=()):
    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    return open_session(ZenohSettings(mode="peer", listen=tuple(listen), connect=tuple(connect)))


def _wait(pred, timeout: float, what: str) -> None:
    t_end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < t_end, f"timed out: {what}"
        time.sleep(0.05)


def _instances(sess, n: int) -> bool:
    replies = list(sess.liveliness().get("roadstream/@v1/fleet-ingest/fleet/instance/*/*", timeout=2.0))
    return len([r for r in replies if r.ok is not None]) >= n


def _publish(sess, ids: list[str], frames: list[bytes]) -> None:
    import zenoh

    keys = [zenoh.KeyExpr(f"roadstream/@v1/vehicle/{v}/link/main") for v in ids]
    for f in frames:
        for k in keys:
            sess.put(k, f, congestion_control=zenoh.CongestionControl.BLOCK)


def test_overlapping_shards_and_an_uncovered_half_are_detected() -> None:
    """Two services both 0/2 (a copy-paste deployment): both count the overlap on every vehicle they share;
    the vehicles of shard 1/2, which nobody runs, are counted 'unclaimed' by both; the coverage says 50 % in
    none, 50 % in two."""
    from roadstream.fleet.ingest import FleetIngestService

    eps = [f"tcp/127.0.0.1:{free_loopback_port()}" for _ in range(2)]  # peers do not forward: a full mesh
    s0 = _session(listen=[eps[0]])
    s1 = _session(listen=[eps[1]], connect=[eps[0]])
    pub = _session(connect=eps)
    svcs = [FleetIngestService(s, tick_s=0.05, shard=ShardSpec(0, 2), claim_grace_s=0.5).start()
            for s in (s0, s1)]
    try:
        _wait(lambda: _instances(pub, 2), 20, "both instances")
        ids = realistic_ids(60, seed=4)
        frames = link_frames()
        _publish(pub, ids, frames[:2])  # streams open (claimed), not ended yet
        mine = [v for v in ids if shard_of(v, 2) == 0]
        _wait(lambda: all(s.stats["overlap"] >= len(mine) and s.stats["unclaimed"] >= len(ids) - len(mine)
                          for s in svcs), 20, "overlap and unclaimed counted")
        for s in svcs:
            st = s.shard_status()
            assert st["instances"] == 2 and st["uncovered"] == 0.5 and st["overlapped"] == 0.5
            assert s.stats["overlap"] == len(mine) == s.stats["overlap_now"]
            assert s.stats["unclaimed"] == len(ids) - len(mine) and s.stats["foreign_claimed"] == 0
        _publish(pub, ids, frames[2:])  # the streams end: the claims go
        _wait(lambda: all(s.registry.overlapping() == 0 for s in svcs), 20, "claims released")
    finally:
        for s in svcs:
            s.stop()
        for s in (pub, s1, s0):
            s.close()
    assert "published twice" in " ".join(svcs[0].errors) or svcs[0].stats["overlap"] > 0


# ---- two processes split 1000 vehicles ----------------------------------------------------------
class _Proc:
    """A `roadstream fleet-ingest` subprocess whose stderr lines are collected by a thread."""

    def __init__(self, args: list[str]) -> None:
        self.lines: list[str] = []
        self.termed = False
        self.p = subprocess.Popen([sys.executable, "-m", "roadstream", "fleet-ingest", *args], cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.t = threading.Thread(target=self._read, daemon=True)
        self.t.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.lines.append(line.rstrip("\n"))

    def has(self, text: str) -> bool:
        return any(text in ln for ln in self.lines)

    def terminate(self) -> None:
        """SIGTERM once (a second one, during the clean stop, would kill it as systemd's SIGKILL would)."""
        if not self.termed and self.p.poll() is None:
            self.termed = True
            self.p.send_signal(signal.SIGTERM)

    def stop(self) -> int:
        self.terminate()
        try:
            return self.p.wait(timeout=30)
        finally:
            if self.p.poll() is None:
                self.p.kill()
            self.t.join(5)


class EstimateCounter:
    """Subscribes to the estimates: per vehicle its estimate frames' (seq, rows, eos)."""

    def __init__(self, sess) -> None:
        from roadstream.io.frame_fast import FrameDecoder

        self.frames: dict[str, list[tuple[int, int, bool]]] = {}
        self.lock = threading.Lock()
        dec = FrameDecoder()

        def on(sample) -> None:
            f = dec.decode(sample.payload.to_bytes())
            vid = str(sample.key_expr).split("/")[3]
            rows = len(f.batches["estimate"]) if "estimate" in f.batches else 0
            with self.lock:
                self.frames.setdefault(vid, []).append((f.seq, rows, f.eos))

        self.sub = sess.declare_subscriber("roadstream/@v1/vehicle/*/estimate/fleet", on)

    def ended(self) -> int:
        with self.lock:
            return sum(1 for fs in self.frames.values() if any(e for _, _, e in fs))


def test_two_shard_processes_split_1000_vehicles_exactly_once(tmp_path) -> None:
    """1000 vehicles, `fleet-ingest --shard 0/2` and `--shard 1/2`: every vehicle's estimates are published
    by exactly one process (one end frame, seqs 0..k once, every row), the one its id hash names; each
    shard's stats agree (its vehicles ended, the others' frames dropped undecoded and seen claimed by the
    other), no overlap, none unclaimed, and both see the hash space covered once."""
    ids = realistic_ids(1000, seed=7)
    owner = {v: shard_of(v, 2) for v in ids}
    n_own = [sum(1 for v in ids if owner[v] == i) for i in (0, 1)]
    ports = [free_loopback_port(), free_loopback_port()]
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    stats = [tmp_path / f"shard{i}.json" for i in (0, 1)]
    common = ["--tick-ms", "50", "--claim-grace", "1"]
    procs = [_Proc(["--listen", eps[0], "--shard", "0/2", "--stats-json", str(stats[0]), *common]),
             _Proc(["--listen", eps[1], "--connect", eps[0], "--shard", "1/2", "--stats-json", str(stats[1]),
                    *common])]
    sessions = []
    try:
        t0 = time.monotonic()
        _wait(lambda: all(p.has("listening on") or p.p.poll() is not None for p in procs), 60, "shards start")
        assert all(p.p.poll() is None for p in procs), [p.lines[-5:] for p in procs]
        # one estimate counter per shard, each connected to that shard only: who published what
        counters = []
        for ep in eps:
            s = _session(connect=[ep])
            sessions.append(s)
            counters.append(EstimateCounter(s))
        pub = _session(connect=eps)
        sessions.append(pub)
        _wait(lambda: _instances(pub, 2), 20, "both shards' tokens")
        time.sleep(0.5)  # the counters' subscriptions reach the shards
        t_pub = time.monotonic()
        _publish(pub, ids, link_frames())
        _wait(lambda: sum(c.ended() for c in counters) >= len(ids), 40, "every vehicle's end frame")
        t_done = time.monotonic()
        time.sleep(2.5)  # > claim grace + a check: each shard has verified the other's vehicles by now
        lines_at_stop = [list(p.lines) for p in procs]
        for p in procs:
            p.terminate()
        rcs = [p.stop() for p in procs]
    finally:
        for p in procs:
            p.stop()
        for s in sessions:
            s.close()
    assert rcs == [0, 0], [p.lines[-10:] for p in procs]
    got: dict[str, list[int]] = {}
    for i, c in enumerate(counters):
        for vid, fs in c.frames.items():
            got.setdefault(vid, []).append(i)
            assert [s for s, _, _ in fs] == list(range(len(fs))), vid  # no frame twice, none lost
            assert sum(1 for _, _, e in fs if e) == 1 and fs[-1][2], vid  # one end frame, the last
            assert sum(r for _, r, _ in fs) == ROWS * FRAMES, vid  # every row once
    assert sorted(got) == sorted(ids)  # none dropped
    assert all(len(w) == 1 for w in got.values())  # none twice: one shard published each vehicle
    assert all(got[v] == [owner[v]] for v in ids)  # ... the one its id hash names
    reps = [json.loads(p.read_text()) for p in stats]
    for i, rep in enumerate(reps):
        st, other = rep["stats"], 1 - i
        assert st["ended"] == n_own[i] and st["samples_out"] == ROWS * FRAMES * n_own[i], st
        assert st["frames"] == (FRAMES + 1) * n_own[i] and st["foreign_frames"] == (FRAMES + 1) * n_own[other]
        assert st["foreign_claimed"] == n_own[other] and st["unclaimed"] == 0 and st["overlap"] == 0, st
        assert st["errors"] == 0 and st["lost"] == 0 and st["refused"] == 0, st
        assert rep["shards"]["shard"] == f"{i}/2"
        # the status line each prints when an instance comes or goes: while both ran, the hash space was
        # covered once (the last line before the stop, as the first is its own start alone)
        lines = [json.loads(ln.removeprefix("fleet-ingest: instances ")) for ln in lines_at_stop[i]
                 if ln.startswith("fleet-ingest: instances ")]
        assert lines and lines[0]["instances"] in (1, 2), lines
        sh = lines[-1]
        assert sh["instances"] == 2 and sh["uncovered"] == 0 and sh["overlapped"] == 0, lines
        assert sh["specs"] == ["0-of-2", "1-of-2"], sh
    print(f"\nshards: {n_own} vehicles of {len(ids)}; start {t_pub - t0:.1f} s, publish -> all ended "
          f"{t_done - t_pub:.2f} s; per shard: frames decoded {[r['stats']['frames'] for r in reps]}, "
          f"foreign "
          f"frames dropped {[r['stats']['foreign_frames'] for r in reps]}, receive CPU "
          f"{[round(r['timers']['receive'], 4) for r in reps]} s, decode CPU "
          f"{[round(r['timers']['decode'], 4) for r in reps]} s")
