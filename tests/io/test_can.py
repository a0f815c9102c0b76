"""CAN: the DBC, log round trips through every python-can format, the virtual bus, chunking."""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from roadstream.io.can_io import (
    CanBusConfig,
    CanBusSource,
    CanLogReader,
    CanMapping,
    drive_frames,
    load_dbc,
    open_can_bus,
    write_can_log,
)
from roadstream.io.inputs import InputError, SensorStreams, default_dbc_path, open_recording
from roadstream.scenarios import Drive, get_scenario, simulate

ROOT = Path(__file__).resolve().parents[2]
# half a quantisation step (plus float slack) per field
TOL = {"acc_sprung": 0.5e-4, "acc_unsprung": 0.5e-4, "deflection": 0.5e-5, "speed": 0.005 / 3.6,
       "latitude": 0.5e-7, "longitude": 0.5e-7, "altitude": 0.5e-3}


@lru_cache(maxsize=1)
def drive() -> Drive:
    return simulate(get_scenario("P2"), seed=1, duration_s=5)


def assert_matches_drive(s: SensorStreams, d: Drive) -> None:
    assert np.array_equal(s.suspension.t_ns, d.t_ns)
    assert np.array_equal(s.speed.t_ns, d.speed_t_ns)
    assert np.array_equal(s.gps.t_ns, d.gps_t_ns)
    pairs = [(s.suspension[c], d.suspension[c], c) for c in ("acc_sprung", "acc_unsprung", "deflection")]
    pairs += [(s.speed["speed"], d.speed, "speed")]
    pairs += [(s.gps[c], d.gps[c], c) for c in ("latitude", "longitude", "altitude")]
    for got, want, name in pairs:
        err = np.abs(got - want).max()
        assert err <= TOL[name] * (1 + 1e-6) + 1e-12, (name, err)


def test_dbc_frames_rates_and_scaling() -> None:
    db = load_dbc(ROOT / "config" / "vehicle.dbc")
    names = {m.name: m for m in db.messages}
    assert set(names) == {"SUSPENSION", "WHEEL_SPEED", "GPS_POSITION", "GPS_ALTITUDE"}
    assert names["SUSPENSION"].cycle_time == 10 and names["WHEEL_SPEED"].cycle_time == 20
    assert names["GPS_POSITION"].cycle_time == 100
    acc = names["SUSPENSION"].get_signal_by_name("AccUnsprung")
    assert acc.is_signed and acc.scale <= 0.001 and acc.unit == "m/s^2" and acc.maximum >= 50
    lat = names["GPS_POSITION"].get_signal_by_name("Latitude")
    assert lat.is_signed and lat.length == 32 and lat.scale == 1e-7
    assert not names["WHEEL_SPEED"].get_signal_by_name("VehicleSpeed").is_signed
    assert all(s.byte_order == "little_endian" for m in db.messages for s in m.signals)
    assert all(m.comment for m in db.messages)


def test_the_packaged_dbc_is_the_one_in_config() -> None:
    assert default_dbc_path().resolve() == (ROOT / "config" / "vehicle.dbc").resolve()


@pytest.mark.parametrize("ext", [".asc", ".blf", ".log", ".trc", ".csv"])
def test_log_round_trip(tmp_path: Path, ext: str) -> None:
    d = drive()
    path = tmp_path / f"drive{ext}"
    n = write_can_log(d, path)
    assert n == d.t_ns.size + d.speed_t_ns.size + 2 * d.gps_t_ns.size
    reader = open_recording(path)
    assert isinstance(reader, CanLogReader)
    s = reader.read()
    assert s.counts == {}, s.summary()
    assert_matches_drive(s, d)


def test_chunked_equals_whole(tmp_path: Path) -> None:
    path = tmp_path / "drive.log"
    write_can_log(drive(), path)
    whole = CanLogReader(path).read()
    chunks = list(CanLogReader(path, chunk_size=37).chunks())
    assert len(chunks) > 10
    joined = SensorStreams.concat(chunks)
    for ch in ("suspension", "speed", "gps"):
        assert joined.channel(ch).equals(whole.channel(ch))


def test_virtual_bus_round_trip() -> None:
    d = drive()
    cfg = CanBusConfig(interface="virtual", channel="rs-test-bus", options={"preserve_timestamps": True})
    source = CanBusSource.open(cfg, idle_timeout_s=0.3, chunk_frames=200)
    sender = open_can_bus(cfg)
    try:
        for msg in drive_frames(d):
            sender.send(msg)
        t0 = time.monotonic()
        chunks = list(source.chunks())
        assert time.monotonic() - t0 < 5
    finally:
        sender.shutdown()
        source.close()
        source.close()  # safe twice
    s = SensorStreams.concat(chunks)
    assert s.counts == {}, s.summary()
    assert_matches_drive(s, d)


def test_open_bus_error_names_interface() -> None:
    with pytest.raises(InputError, match="no-such-interface"):
        open_can_bus(CanBusConfig(interface="no-such-interface", channel="x"))


def test_mapping_errors_name_the_dbc_content() -> None:
    db = load_dbc()
    from roadstream.io.can_io import CanDecoder
    from roadstream.io.inputs import IssueLog

    with pytest.raises(InputError, match="no message 'BODY'"):
        CanDecoder(db, IssueLog("t"), CanMapping.from_dict({"acc_sprung": "BODY.AccZ"}))
    with pytest.raises(InputError, match="no signal 'AccZ'"):
        CanDecoder(db, IssueLog("t"), CanMapping.from_dict({"acc_sprung": "SUSPENSION.AccZ"}))
    with pytest.raises(InputError, match="unknown field"):
        CanMapping.from_dict({"accel": "SUSPENSION.AccSprung"})


def test_missing_dbc_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        load_dbc(tmp_path / "nope.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(InputError, match="bad.dbc"):
        load_dbc(bad)


def test_epoch_timestamps_keep_microseconds(tmp_path: Path) -> None:
    path = tmp_path / "drive.log"
    write_can_log(drive(), path, start_time_s=1_700_000_000.0)
    s = CanLogReader(path).read()
    t = s.suspension.t_ns - 1_700_000_000 * 10**9
    assert np.abs(t - drive().t_ns).max() <= 1000  # the float epoch holds ~0.24 us
