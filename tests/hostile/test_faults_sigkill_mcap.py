"""SIGKILL in the middle of an MCAP write, then ``roadstream recover`` (issue 13 item 3).

A replay (the estimator graph, inputs and estimates recorded, 16 KiB chunks) is killed with SIGKILL
while it writes. The file it leaves has no summary or footer: the mcap library's indexed reader
refuses it, its stream reader reads the complete chunks and then fails on the cut. ``roadstream
recover`` rewrites it as a complete file -- the library reads it through its summary -- holding the
messages of every complete chunk, in the same order, and nothing else.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def _graph(tmp: Path) -> Path:
    g = yaml.safe_load((REPO / "config" / "replay.yaml").read_text())
    g["vehicle"]["params"] = str(REPO / "config" / "vehicle.yaml")
    for s in g["stages"]:
        if s["plugin"] == "mcap_sink":
            s["params"] = {**s.get("params", {}), "chunk_kib": 16}
            s["inputs"] = {**s["inputs"], "suspension": "source.suspension", "speed": "source.speed",
                           "gps": "source.gps"}
    path = tmp / "replay.yaml"
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> tuple[Path, Path]:
    """(the recording, the output of a replay of it killed with SIGKILL mid-write)."""
    from roadstream.io.drive_mcap import write_drive
    from roadstream.scenarios import get_scenario, simulate

    tmp = tmp_path_factory.mktemp("sigkill")
    src = tmp / "drive.mcap"
    write_drive(simulate(get_scenario("P1"), seed=2, duration_s=600.0), src)
    out = tmp / "replay.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "roadstream", "replay", str(src), "--out", str(out),
                             "--graph", str(_graph(tmp))], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        t_end = time.monotonic() + 240
        while not (out.exists() and out.stat().st_size > 1_500_000):  # ~100 chunks (inputs too); the replay goes on
            assert proc.poll() is None, f"the replay ended before it was killed: {proc.stderr.read()[-2000:]!r}"
            assert time.monotonic() < t_end, "the replay wrote nothing in 240 s"
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return src, out


def library_stream(path: Path) -> tuple[list[tuple[str, int, bytes]], int, Exception | None]:
    """What the mcap library's stream reader gets from ``path`` before it fails: (topic, log_time, data) of each
    message in file order, the number of complete chunks, the error it stopped on."""
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    msgs, channels, chunks, err = [], {}, 0, None
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, emit_chunks=True).records:
                inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec]
                chunks += isinstance(rec, Chunk)
                for r in inner:
                    if isinstance(r, Channel):
                        channels[r.id] = r.topic
                    elif isinstance(r, Message):
                        msgs.append((channels[r.channel_id], r.log_time, bytes(r.data)))
        except Exception as exc:  # noqa: BLE001 - the cut: what it is depends on where the kill fell
            err = exc
    return msgs, chunks, err


def test_the_killed_file_has_no_summary_and_is_readable_up_to_the_last_complete_chunk(killed):
    from mcap.reader import make_reader

    _src, out = killed
    with open(out, "rb") as f:
        with pytest.raises(Exception):  # noqa: B017 - the library's seeking reader needs the footer
            make_reader(f).get_summary()
    msgs, chunks, err = library_stream(out)
    assert err is not None and chunks >= 10 and len(msgs) > 1000
    # roadstream's own reader reads the inputs of the complete chunks, with a warning naming the damage
    from roadstream.io.inputs import open_recording

    r = open_recording(out, chunk_size=100_000)
    n_susp = sum(len(c.suspension) for c in r.chunks())
    assert n_susp > 0 and n_susp == sum(1 for t, _, _ in msgs if t == "/vehicle/suspension")


def test_recover_rewrites_it_with_a_summary_holding_every_complete_chunk(killed, tmp_path):
    from mcap.reader import make_reader

    _src, out = killed
    expected, chunks, _err = library_stream(out)
    fixed = tmp_path / "fixed.mcap"
    res = subprocess.run([sys.executable, "-m", "roadstream", "recover", str(out), "--out", str(fixed), "--json"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["chunks"] == chunks and rep["messages"] == len(expected) and not rep["complete"]
    assert rep["chunks_damaged"] == 0 and rep["stopped"]  # where the kill fell: in a record or after one
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(expected)
        got = [(ch.topic, m.log_time, bytes(m.data)) for _s, ch, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert got == expected  # the same messages, in the same order: nothing lost, nothing invented
    assert {"/estimate/road", "/vehicle/suspension", "/vehicle/gps", "/truth/road"} <= {t for t, _, _ in got}
    assert "roadstream.graph" in meta and meta["roadstream.recovered"]["dropped_bytes"] == str(rep["dropped_bytes"])
    # and the project's reader reads the recovered file without a complaint
    from roadstream.io.mcap_io import read_columns

    est = read_columns(fixed, "/estimate/road")
    assert len(est["elevation"]) == sum(1 for t, _, _ in expected if t == "/estimate/road")


def test_recover_in_place_and_a_second_time(killed, tmp_path):
    """Without --out the file is rewritten in place (atomically); recovering a complete file changes no message."""
    from roadstream.io.recover import recover

    _src, out = killed
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(out.read_bytes())
    first = recover(copy)
    assert first.out == str(copy) and not first.complete
    again = recover(copy, tmp_path / "again.mcap")
    assert again.complete and again.messages == first.messages and again.dropped_bytes == 0
    assert library_stream(tmp_path / "again.mcap")[0] == library_stream(copy)[0]


def test_recover_refuses_what_is_not_mcap(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    res = subprocess.run([sys.executable, "-m", "roadstream", "recover", str(bad)], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and "not an MCAP file" in res.stderr
    assert bad.read_bytes() == b"not an mcap file at all"


def chunk_offsets(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every complete chunk record, walking the framing."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        if pos + 9 + length > len(data):
            break
        if op == 0x06:
            out.append((pos, length))
        pos += 9 + length
    return out


@pytest.mark.parametrize("where", [0.0, 0.5, 0.999])
def test_a_file_cut_inside_its_last_chunk_keeps_the_chunks_before(killed, tmp_path, where):
    """Power loss rather than SIGKILL: the OS wrote part of the last chunk. Everything before it is kept."""
    from roadstream.io.recover import recover

    _src, out = killed
    data = out.read_bytes()
    chunks = chunk_offsets(data)
    pos, length = chunks[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:pos + 1 + int(where * (8 + length))])
    rep = recover(cut, tmp_path / "fixed.mcap")
    assert rep.chunks == len(chunks) - 1 and rep.good_until <= pos and rep.dropped_bytes > 0
    assert "past the end of the file" in rep.stopped or "cut off" in rep.stopped
    expected = library_stream(out)[0]
    got = library_stream(tmp_path / "fixed.mcap")[0]
    assert got == expected[:len(got)] and len(got) == rep.messages < len(expected)


def test_a_damaged_chunk_in_the_middle_is_skipped_and_counted(killed, tmp_path):
    """A flipped byte inside one chunk (CRC mismatch): that chunk is dropped and counted, the rest is kept."""
    from roadstream.io.recover import recover

    _src, out = killed
    data = bytearray(out.read_bytes())
    pos, length = chunk_offsets(bytes(data))[2]
    data[pos + 9 + length - 10] ^= 0xFF  # inside the compressed payload
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    expected, chunks, _ = library_stream(out)
    rep = recover(bad, tmp_path / "fixed.mcap")
    assert rep.chunks_damaged == 1 and rep.chunks == chunks - 1 and 0 < rep.messages < len(expected)
    assert "chunk at offset" in rep.damage[0]


def test_the_module_example_runs():
    import doctest

    import roadstream.io.recover as mod

    assert doctest.testmod(mod, optionflags=doctest.ELLIPSIS).failed == 0
