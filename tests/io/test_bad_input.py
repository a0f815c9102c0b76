"""Every kind of bad input gets a clear message, and the reading keeps going where it can."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import can
import numpy as np
import pytest

from roadstream.io.can_io import CanLogReader, drive_frames, load_dbc, write_can_log
from roadstream.io.csv_io import write_csv
from roadstream.io.inputs import InputError, IssueKind, SensorStreams, read_recording
from roadstream.io.mcap_io import McapJsonWriter
from roadstream.io.mcap_source import McapSource
from roadstream.scenarios import Drive, get_scenario, simulate


@lru_cache(maxsize=1)
def drive() -> Drive:
    return simulate(get_scenario("P2"), seed=1, duration_s=5)


def messages(s: SensorStreams, kind: IssueKind) -> list[str]:
    return [i.message for i in s.issues if i.kind is kind]


# -- CAN ---------------------------------------------------------------------------------------

def bad_frames() -> list[can.Message]:
    db = load_dbc()
    susp = db.get_message_by_name("SUSPENSION")
    good = list(drive_frames(simulate(get_scenario("P2"), seed=1, duration_s=0.5)))
    t = good[-1].timestamp
    out_of_range = bytearray(susp.encode({"AccSprung": 1.0, "AccUnsprung": 1.0, "Deflection": 0.0,
                                          "SuspCounter": 0}))
    out_of_range[0:3] = (0x7FFFF).to_bytes(3, "little")  # AccSprung raw max: 52.43 m/s^2 > its 50 m/s^2 range
    out_of_range[2] = (out_of_range[2] & 0xF0) | 0x07
    extra = [
        can.Message(timestamp=t + 0.001, arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False),
        can.Message(timestamp=t + 0.002, arbitration_id=susp.frame_id, data=b"\x01\x02\x03", is_extended_id=False),
        can.Message(timestamp=t + 0.003, arbitration_id=susp.frame_id, data=bytes(out_of_range), is_extended_id=False),
        can.Message(timestamp=t + 0.004, is_error_frame=True, arbitration_id=0, data=b""),
    ]
    later = list(drive_frames(simulate(get_scenario("P2"), seed=2, duration_s=0.5), start_time_s=t + 0.01))
    return good + extra + later


@pytest.mark.parametrize("ext", [".log", ".asc", ".blf"])
def test_can_bad_frames_are_counted_and_named(tmp_path: Path, ext: str) -> None:
    path = tmp_path / f"bad{ext}"
    with can.Logger(str(path)) as w:
        for m in bad_frames():
            w.on_message_received(m)
    s = CanLogReader(path).read()
    assert s.count(IssueKind.UNKNOWN_ID) == 1 and "0x7FF" in messages(s, IssueKind.UNKNOWN_ID)[0]
    assert s.count(IssueKind.MALFORMED_FRAME) == 2
    malformed = " | ".join(messages(s, IssueKind.MALFORMED_FRAME))
    assert "frame 0x120 SUSPENSION" in malformed and "DLC 3, the DBC says 8" in malformed
    assert "signal AccSprung = 52.4287 outside its range [-50, 50]" in malformed
    assert s.count(IssueKind.ERROR_FRAME) == 1
    assert len(s.suspension) == 51 + 1 + 51  # the out-of-range frame keeps its other signals
    assert np.isnan(s.suspension["acc_sprung"][51]) and s.suspension["acc_unsprung"][51] == 1.0


def test_can_text_log_garbage_lines(tmp_path: Path) -> None:
    path = tmp_path / "drive.log"
    write_can_log(drive(), path)
    lines = path.read_bytes().split(b"\n")
    lines.insert(100, b"\x00\xff\xfe garbage \x89PNG")
    lines.insert(200, b"(0.5) vcan0 120#ZZZZ")
    path.write_bytes(b"\n".join(lines))
    s = CanLogReader(path).read()
    bad = messages(s, IssueKind.MALFORMED_RECORD)
    assert s.count(IssueKind.MALFORMED_RECORD) == 2, bad
    assert "drive.log:101" in bad[0] and "drive.log:201" in bad[1] and "120#ZZZZ" in bad[1]
    n_frames = len(lines) - 2 - 1  # the trailing empty line
    assert len(s.suspension) + len(s.speed) + 2 * len(s.gps) == n_frames  # every good frame read


def test_can_asc_skipped_lines_are_reported(tmp_path: Path) -> None:
    path = tmp_path / "drive.asc"
    write_can_log(drive(), path)
    lines = path.read_text().split("\n")
    lines.insert(50, "this is not an ASC event")
    path.write_text("\n".join(lines))
    s = CanLogReader(path).read()
    assert s.count(IssueKind.MALFORMED_RECORD) == 1
    assert "drive.asc:51: not a CAN frame, skipped: 'this is not an ASC event'" in messages(
        s, IssueKind.MALFORMED_RECORD)[0]
    assert len(s.suspension) == drive().t_ns.size


def test_can_blf_garbage_reads_up_to_the_damage(tmp_path: Path) -> None:
    path = tmp_path / "drive.blf"
    write_can_log(drive(), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] + b"\xde\xad\xbe\xef" * 64)
    s = CanLogReader(path).read()
    assert s.count(IssueKind.CORRUPT) == 1
    assert "byte" in messages(s, IssueKind.CORRUPT)[0]
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(bytes(range(256)) * 4)
    s2 = CanLogReader(garbage).read()
    assert s2.count(IssueKind.CORRUPT) == 1 and len(s2) == 0


# -- MCAP --------------------------------------------------------------------------------------

def write_v1(path: Path, d: Drive) -> None:
    with McapJsonWriter(path, chunk_size=4096) as w:
        w.write_columns("/vehicle/suspension", "roadstream.Suspension", d.t_ns, d.suspension)
        w.write_columns("/vehicle/speed", "roadstream.Speed", d.speed_t_ns, {"speed": d.speed})
        w.write_columns("/vehicle/gps", "foxglove.LocationFix", d.gps_t_ns, d.gps)


def test_mcap_garbage_file_is_refused_clearly(tmp_path: Path) -> None:
    path = tmp_path / "garbage.mcap"
    path.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(InputError, match=r"garbage\.mcap: not an MCAP file"):
        McapSource(path)


def test_mcap_truncated_reads_up_to_the_damage(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_v1(path, drive())
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    s = McapSource(cut).read()
    assert s.count(IssueKind.TRUNCATED) == 1
    msg = messages(s, IssueKind.TRUNCATED)[0]
    assert f"file ends at byte {len(data) // 2}" in msg and "read up to byte" in msg and "log_time 0.." in msg
    n = len(s.suspension)
    assert 100 < n < drive().t_ns.size
    assert np.array_equal(s.suspension["acc_sprung"], drive().suspension["acc_sprung"][:n])


def test_mcap_garbage_inside_is_located(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_v1(path, drive())
    data = bytearray(path.read_bytes())
    # a damaged chunk body: skipped, the rest is read
    body = tmp_path / "body.mcap"
    mid = len(data) // 3
    body.write_bytes(bytes(data[:mid]) + b"\x00" * 40 + bytes(data[mid + 40:]))
    s = McapSource(body).read()
    assert s.count(IssueKind.CORRUPT) == 1 and "is damaged" in messages(s, IssueKind.CORRUPT)[0]
    assert len(s.speed) == drive().speed.size and len(s.gps) == drive().gps_t_ns.size
    # garbage where a record header should be: read up to it
    head = tmp_path / "head.mcap"
    head.write_bytes(bytes(data[:8]) + b"\x42" * 64 + bytes(data[8:]))
    s2 = McapSource(head).read()
    assert "garbage at byte 8" in messages(s2, IssueKind.CORRUPT)[0]


def test_mcap_unknown_schema_on_a_mapped_topic(tmp_path: Path) -> None:
    from mcap.writer import Writer

    d = drive()
    path = tmp_path / "cbor.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("acme.Suspension", "acme-idl", b"struct {...}")
        cid = w.register_channel("/vehicle/suspension", "cbor", sid)
        jid = w.register_channel("/vehicle/speed", "json", w.register_schema("roadstream.Speed", "jsonschema", b"{}"))
        for t in d.t_ns[:20].tolist():
            w.add_message(cid, log_time=t, publish_time=t, data=b"\xa1\x01\x02")
        for t, v in zip(d.speed_t_ns.tolist(), d.speed.tolist(), strict=True):
            w.add_message(jid, log_time=t, publish_time=t, data=json.dumps({"speed": v}).encode())
        w.finish()
    s = McapSource(path).read()
    msg = messages(s, IssueKind.UNKNOWN_SCHEMA)[0]
    assert "'/vehicle/suspension' has message encoding 'cbor', schema 'acme.Suspension'" in msg
    assert s.count(IssueKind.UNKNOWN_SCHEMA) == 1 + 20  # the channel, then each skipped message
    assert np.array_equal(s.speed["speed"], d.speed)  # the other topic is read


def test_mcap_null_nan_inf_and_bad_json(tmp_path: Path) -> None:
    path = tmp_path / "values.mcap"
    with McapJsonWriter(path) as w:
        for i, body in enumerate([b'{"acc_sprung": 0.1, "acc_unsprung": 0.2}',
                                  b'{"acc_sprung": null, "acc_unsprung": 0.2}',
                                  b'{"acc_sprung": NaN, "acc_unsprung": Infinity}',
                                  b'{"acc_sprung": "x", "acc_unsprung": 1}',
                                  b'{"acc_unsprung": 0.2}', b'{not json', b'{"acc_sprung": 0.3, "acc_unsprung": 0.4}']):
            w.write_encoded("/vehicle/suspension", "roadstream.Suspension", i * 10_000_000, body)
    s = McapSource(path).read()
    assert s.count(IssueKind.MISSING_VALUE) == 2  # null, absent field
    assert s.count(IssueKind.NON_FINITE) == 2  # NaN, Infinity
    assert s.count(IssueKind.MALFORMED_RECORD) == 2  # "x", bad JSON
    assert "does not decode" in " ".join(messages(s, IssueKind.MALFORMED_RECORD))
    a = s.suspension["acc_sprung"]
    assert len(a) == 6 and a[0] == 0.1 and np.isnan(a[1:5]).all() and a[5] == 0.3
    assert np.isnan(s.suspension["acc_unsprung"][2])  # inf -> NaN


# -- timestamps, stuck sensor, units (CSV: the easiest to craft; the checks are shared) -------

def write_rows(path: Path, t_ns: np.ndarray, a: np.ndarray, u: np.ndarray, x: np.ndarray | None = None) -> None:
    with open(path, "w") as fh:
        fh.write("t_ns,acc_sprung,acc_unsprung,deflection\n")
        for i in range(t_ns.size):
            xd = "" if x is None else repr(float(x[i]))
            fh.write(f"{int(t_ns[i])},{float(a[i])!r},{float(u[i])!r},{xd}\n")


def test_csv_null_nan_inf(tmp_path: Path) -> None:
    path = tmp_path / "v.csv"
    path.write_text("t_ns,acc_sprung,acc_unsprung\n0,0.1,0.2\n10,null,0.2\n20,nan,inf\n30,,-inf\n40,0.3,0.4\n")
    s = read_recording(path)
    assert s.count(IssueKind.MISSING_VALUE) == 2 and s.count(IssueKind.NON_FINITE) == 3
    assert "v.csv:3: column 'acc_sprung' is 'null'" in messages(s, IssueKind.MISSING_VALUE)[0]
    assert len(s.suspension) == 5 and np.isnan(s.suspension["acc_unsprung"][2:4]).all()


def test_out_of_order_duplicate_frozen_timestamps(tmp_path: Path) -> None:
    d = drive()
    t = d.t_ns.copy()
    t[100] = t[90]  # out of order
    t[201] = t[200]  # duplicate
    t[301:306] = t[300]  # frozen clock: 6 samples at one time
    path = tmp_path / "t.csv"
    write_rows(path, t, d.suspension["acc_sprung"], d.suspension["acc_unsprung"], d.suspension["deflection"])
    for chunk_size in (10_000, 7):  # chunked checks find the same
        s = read_recording(path, chunk_size=chunk_size)
        assert s.count(IssueKind.OUT_OF_ORDER) == 1, s.summary()
        assert s.count(IssueKind.DUPLICATE_TIME) == 1 + 5
        assert s.count(IssueKind.FROZEN_TIME) == 1
        assert np.all(np.diff(s.suspension.t_ns) > 0)
        assert len(s.suspension) == t.size - 7
    assert "before the previous one" in messages(s, IssueKind.OUT_OF_ORDER)[0]
    assert f"clock frozen at t={int(t[300])} ns" in messages(s, IssueKind.FROZEN_TIME)[0]


def test_stuck_sensor(tmp_path: Path) -> None:
    d = drive()
    a = d.suspension["acc_sprung"].copy()
    a[100:180] = a[100]
    path = tmp_path / "stuck.csv"
    write_rows(path, d.t_ns, a, d.suspension["acc_unsprung"], d.suspension["deflection"])
    for chunk_size in (10_000, 13):
        s = read_recording(path, chunk_size=chunk_size)
        assert s.count(IssueKind.STUCK_SENSOR) == 1, s.summary()
    msg = messages(s, IssueKind.STUCK_SENSOR)[0]
    assert f"suspension.acc_sprung: value {float(a[100])!r} repeated exactly 50 times from t={int(d.t_ns[100])}" in msg
    assert np.array_equal(s.suspension["acc_sprung"], a)  # flagged, not changed


def test_acceleration_in_g_declared_as_m_s2_is_flagged(tmp_path: Path) -> None:
    d = simulate(get_scenario("P2"), seed=1, duration_s=12)
    g = 9.80665
    ok, in_g = tmp_path / "ok.csv", tmp_path / "g.csv"
    write_rows(ok, d.t_ns, d.suspension["acc_sprung"], d.suspension["acc_unsprung"], d.suspension["deflection"])
    write_rows(in_g, d.t_ns, d.suspension["acc_sprung"] / g, d.suspension["acc_unsprung"] / g,
               d.suspension["deflection"])
    assert read_recording(ok).count(IssueKind.IMPLAUSIBLE) == 0
    s = read_recording(in_g)
    assert s.count(IssueKind.IMPLAUSIBLE) >= 1
    assert "accelerations look like g where m/s^2 is declared" in messages(s, IssueKind.IMPLAUSIBLE)[0]
    assert np.array_equal(s.suspension["acc_sprung"], d.suspension["acc_sprung"] / g)  # flagged, not fixed


def test_gravity_left_in_is_flagged(tmp_path: Path) -> None:
    d = drive()
    g = 9.80665
    with_g, g_units = tmp_path / "grav.csv", tmp_path / "gunits.csv"
    write_rows(with_g, d.t_ns, d.suspension["acc_sprung"] + g, d.suspension["acc_unsprung"] + g)
    write_rows(g_units, d.t_ns, d.suspension["acc_sprung"] / g + 1, d.suspension["acc_unsprung"] / g + 1)
    s = read_recording(with_g)
    assert "gravity not removed" in messages(s, IssueKind.IMPLAUSIBLE)[0]
    s2 = read_recording(g_units)
    assert "looks like g with gravity included" in " ".join(messages(s2, IssueKind.IMPLAUSIBLE))


def test_implausible_speed_and_huge_acceleration(tmp_path: Path) -> None:
    path = tmp_path / "big.csv"
    path.write_text("t_ns,acc_sprung,acc_unsprung,speed\n0,0.1,2000.0,130.0\n10,0.1,0.2,10.0\n")
    s = read_recording(path)
    text = " ".join(messages(s, IssueKind.IMPLAUSIBLE))
    assert "acc_unsprung: 1 samples above 490 m/s^2" in text and "speed: 1 samples outside 0..100 m/s" in text


def test_whole_round_trip_has_no_issue(tmp_path: Path) -> None:
    path = tmp_path / "drive.csv"
    write_csv(drive(), path)
    assert read_recording(path).counts == {}
