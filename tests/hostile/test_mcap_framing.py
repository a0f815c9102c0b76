"""Hostile MCAP framing (issue 13, item 2): record lengths, reserved opcodes, log_time range, JSON joins.

Each file is built byte by byte (tests/hostile/inputs_helpers.py) with valid CRCs, so only the
one thing under test is wrong.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

try:
    from inputs_helpers import (
        chunk,
        mcap_file,
        message,
        record,
        run_py,
        speed_chunk,
        speed_defs,
        speed_payload,
        speed_records,
    )
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import (  # type: ignore
        chunk,
        mcap_file,
        message,
        record,
        run_py,
        speed_chunk,
        speed_defs,
        speed_payload,
        speed_records,
    )

from roadstream.io.inputs import IssueKind
from roadstream.io.mcap_fast import json_rows, scan_records
from roadstream.io.mcap_source import McapSource


def _kinds(s) -> dict[str, int]:
    return {k.value: n for k, n in s.counts.items()}


def _only_missing_topics(s) -> bool:
    return set(s.counts) <= {IssueKind.MISSING_TOPIC}


def _messages(s, kind: IssueKind) -> str:
    return " | ".join(i.message for i in s.issues if i.kind is kind)


# -- a Message record length near 2**63 inside a chunk ---------------------------------------------

def _huge_length_file(path: Path) -> Path:
    good = speed_defs() + speed_records(5)
    bad = message(1, 200_000_000, speed_payload(1.0), seq=5, length=(1 << 63) - 5)
    return mcap_file(path, [chunk(good + bad, t0=0, t1=200_000_000), speed_chunk(5, t0=1_000_000_000)])


def test_mcap_huge_record_length_in_a_chunk_does_not_crash_the_reader(tmp_path: Path) -> None:
    path = _huge_length_file(tmp_path / "huge.mcap")
    # in a subprocess: before the fix this segfaulted (int64 overflow in mcap_fast._scan)
    r = run_py(f"from roadstream.io.mcap_source import McapSource; s = McapSource({str(path)!r}).read(); "
               "print(len(s.speed), sorted(k.value for k in s.counts))")
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert r.stdout.split()[0] == "10" and "corrupt_data" in r.stdout
    s = McapSource(path).read()
    assert len(s.speed) == 10  # the 5 records before the bad one and the next chunk are kept
    text = _messages(s, IssueKind.CORRUPT)
    assert "9223372036854775803" in text and "byte" in text


def test_scan_records_bounds_every_length() -> None:
    for length in ((1 << 63) - 5, (1 << 63) - 9, (1 << 64) - 1, 1 << 62, 1 << 40):
        data = speed_records(2) + struct.pack("<BQ", 0x05, length) + b"\x00" * 40
        scan = scan_records(data)
        assert len(scan) == 2 and not scan.complete


def test_batch_replay_survives_a_huge_record_length(tmp_path: Path) -> None:
    """``replay --workers``: a file that crashed its worker killed the whole batch."""
    bad = _huge_length_file(tmp_path / "bad.mcap")
    ok = mcap_file(tmp_path / "ok.mcap", [speed_chunk(20)])
    r = run_py(
        "from roadstream.io.mcap_source import McapSource\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "import multiprocessing as mp\n"
        "def job(p):\n"
        "    return len(McapSource(p).read().speed)\n"
        "if __name__ == '__main__':\n"
        "    with ProcessPoolExecutor(2, mp_context=mp.get_context('fork')) as pool:\n"
        f"        print(list(pool.map(job, [{str(bad)!r}, {str(ok)!r}])))\n")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[10, 20]"


# -- reserved opcodes ---------------------------------------------------------------------------------

def test_mcap_reserved_opcodes_are_skipped_at_top_level_and_in_chunks(tmp_path: Path) -> None:
    recs = [speed_chunk(5)]
    for op in (0x10, 0x42, 0x7F):
        recs.append(record(op, b"future record " * 3))
    recs.append(speed_chunk(5, t0=1_000_000_000))
    inner = speed_defs() + speed_records(3, t0=2_000_000_000) + record(0x55, b"x" * 17) + speed_records(
        3, t0=3_000_000_000)
    recs.append(chunk(inner, t0=2_000_000_000, t1=3_040_000_000))
    path = mcap_file(tmp_path / "reserved.mcap", recs)
    s = McapSource(path).read()
    assert len(s.speed) == 16, s.summary()
    assert _only_missing_topics(s), s.summary()  # the spec: readers skip unknown records; nothing is wrong
    # the per-message path (a chunk out of log_time order forces it) skips them too
    path2 = mcap_file(tmp_path / "reserved2.mcap", [recs[-1], record(0x33, b"zz"), recs[0]])
    s2 = McapSource(path2).read()
    assert len(s2.speed) == 11 and _only_missing_topics(s2), s2.summary()


def test_mcap_garbage_is_still_garbage(tmp_path: Path) -> None:
    """A reserved opcode whose length runs past the file is damage, not a future record."""
    good = speed_chunk(5)
    path = tmp_path / "g.mcap"
    mcap_file(path, [good])
    data = path.read_bytes()
    at = len(data) - 8 - 29 - 13  # before the data end + footer + magic
    path.write_bytes(data[:at] + b"\x42" * 64 + data[at:])
    s = McapSource(path).read()
    assert len(s.speed) == 5 and s.count(IssueKind.CORRUPT) == 1 and "garbage at byte" in _messages(
        s, IssueKind.CORRUPT)


# -- log_time >= 2**63 ---------------------------------------------------------------------------------

def test_mcap_log_time_beyond_int64_is_rejected_not_negative(tmp_path: Path) -> None:
    recs = speed_defs() + speed_records(5) + message(1, (1 << 63) + 7, speed_payload(3.0), seq=5) + speed_records(
        5, t0=200_000_000)
    path = mcap_file(tmp_path / "t.mcap", [chunk(recs, t0=0, t1=(1 << 63) + 7)])
    s = McapSource(path).read()
    assert len(s.speed) == 10
    assert (s.speed.t_ns >= 0).all()
    assert s.count(IssueKind.MALFORMED_RECORD) == 1
    assert "9223372036854775815" in _messages(s, IssueKind.MALFORMED_RECORD)
    # a loose (unchunked) message the same
    path2 = mcap_file(tmp_path / "t2.mcap", [speed_defs(), message(1, 5, speed_payload(1.0)),
                                              message(1, (1 << 64) - 1, speed_payload(2.0), seq=1)])
    s2 = McapSource(path2).read()
    assert len(s2.speed) == 1 and s2.count(IssueKind.MALFORMED_RECORD) == 1, s2.summary()


# -- the fast JSON path: every payload decodes on its own ------------------------------------------------

def test_json_rows_does_not_let_two_bad_payloads_make_good_values() -> None:
    cases = [
        [b'{"speed":1},{"speed":2', b'"x":3}'],  # joined: [{"speed":1},{"speed":2,"x":3}]
        [b'{"speed":1', b'}'],
        [b'"a', b'b"'],
        [b'[1', b'2]'],
        [b'{"speed": "a', b'b"}'],
        [b'1,2', b'3'],  # three values from two payloads
        [b'{"speed":1', b'"x":2}', b'{"speed":3}'],
    ]
    for payloads in cases:
        raw = np.frombuffer(b"".join(payloads), np.uint8)
        lens = np.array([len(p) for p in payloads], np.int64)
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        assert json_rows(raw, starts, lens) is None, payloads
    good = [b'{"speed": 1}', b' {"speed":"a,b}]"} ', b'{"s":"\\"}"}', b'[1,{"a":[2]}]', b'3']
    raw = np.frombuffer(b"".join(good), np.uint8)
    lens = np.array([len(p) for p in good], np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    assert json_rows(raw, starts, lens) == [{"speed": 1}, {"speed": "a,b}]"}, {"s": '"}'}, [1, {"a": [2]}], 3]


def test_mcap_split_payloads_are_malformed_records(tmp_path: Path) -> None:
    recs = (speed_defs() + speed_records(3) + message(1, 100_000_000, b'{"speed":1},{"speed":2', seq=3)
            + message(1, 120_000_000, b'"x":3}', seq=4) + speed_records(3, t0=200_000_000))
    path = mcap_file(tmp_path / "split.mcap", [chunk(recs, t0=0, t1=240_000_000)])
    s = McapSource(path).read()
    assert len(s.speed) == 6, s.summary()
    assert s.count(IssueKind.MALFORMED_RECORD) == 2 and "does not decode" in _messages(s, IssueKind.MALFORMED_RECORD)


def test_replay_workers_batch_goes_on_past_a_huge_record_length(tmp_path: Path) -> None:
    """``roadstream replay A B --workers 2 --graph config/replay.yaml``: the file whose reader crashed took the
    whole batch down (BrokenProcessPool); now it is read up to its damage and the other file is fused."""
    from roadstream.io.drive_mcap import write_drive
    from roadstream.scenarios import get_scenario, simulate

    try:
        from inputs_helpers import REPO, run_cli
    except ImportError:
        from .inputs_helpers import REPO, run_cli  # type: ignore

    bad = _huge_length_file(tmp_path / "bad.mcap")
    good = tmp_path / "good.mcap"
    write_drive(simulate(get_scenario("P2"), seed=4, duration_s=40.0), good)
    geo = tmp_path / "map.geojson"
    # config/replay.yaml with its source as plugin 'mcap_source' (the batch job sets the path of that plugin only)
    graph = tmp_path / "replay.yaml"
    graph.write_text((REPO / "config" / "replay.yaml").read_text().replace("plugin: recording", "plugin: mcap_source")
                     .replace("params: vehicle.yaml", f"params: {REPO / 'config' / 'vehicle.yaml'}"))
    r = run_cli(["replay", str(bad), str(good), "--workers", "2", "--graph", str(graph), "--geojson", str(geo)],
                timeout=600)
    assert "BrokenProcessPool" not in r.stderr, r.stderr[-3000:]
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 of 2 files ok" in r.stderr and geo.is_file()


def test_replay_of_a_log_time_beyond_int64_writes_a_valid_file(tmp_path: Path) -> None:
    """Read as negative, such a time made the sink fail at close, and the replay still exited 0."""
    import json

    from mcap.reader import make_reader
    from mcap.writer import Writer

    from roadstream.scenarios import get_scenario, simulate

    try:
        from inputs_helpers import run_cli
    except ImportError:
        from .inputs_helpers import run_cli  # type: ignore

    d = simulate(get_scenario("P2"), seed=1, duration_s=20.0)
    src = tmp_path / "t.mcap"
    with open(src, "wb") as fh:
        w = Writer(fh)
        w.start()
        su = w.register_channel("/vehicle/suspension", "json", w.register_schema("roadstream.Suspension",
                                                                                   "jsonschema", b"{}"))
        sp = w.register_channel("/vehicle/speed", "json", w.register_schema("roadstream.Speed", "jsonschema", b"{}"))
        a, u = d.suspension["acc_sprung"].tolist(), d.suspension["acc_unsprung"].tolist()
        for i, t in enumerate(d.t_ns.tolist()):
            w.add_message(su, log_time=t, publish_time=t, data=json.dumps({"acc_sprung": a[i],
                                                                         "acc_unsprung": u[i]}).encode())
        for t, v in zip(d.speed_t_ns.tolist(), d.speed.tolist(), strict=True):
            w.add_message(sp, log_time=t, publish_time=t, data=json.dumps({"speed": v}).encode())
        tr = w.register_channel("/truth/road", "json", w.register_schema("roadstream.TruthRoad", "jsonschema", b"{}"))
        for t in d.t_ns.tolist()[::10]:
            w.add_message(tr, log_time=t, publish_time=t,
                          data=b'{"elevation": 0.0, "distance": 1.0, "road_class": "A"}')
        for ch in (sp, tr):  # the replay graph records /truth/road: the bad time reached the sink
            w.add_message(ch, log_time=(1 << 63) + 5, publish_time=0, data=b'{"speed": 10.0, "elevation": 0.0}')
        w.finish()
    out = tmp_path / "out.mcap"
    r = run_cli(["replay", str(src), "--out", str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    with open(out, "rb") as fh:
        times = [m.log_time for _s, _c, m in make_reader(fh, validate_crcs=True).iter_messages()]
    assert len(times) > 1000 and max(times) < 1 << 63
