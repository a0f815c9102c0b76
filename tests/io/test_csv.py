"""CSV: bit-identical round trip, column mapping and units, clear errors, the dispatcher."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from roadstream.io.can_io import CanLogReader, write_can_log
from roadstream.io.csv_io import CsvMapping, CsvSource, write_csv
from roadstream.io.inputs import InputError, IssueKind, SensorStreams, open_recording, read_recording
from roadstream.scenarios import Drive, get_scenario, simulate


@lru_cache(maxsize=1)
def drive() -> Drive:
    return simulate(get_scenario("P2"), seed=1, duration_s=5)


def test_round_trip_bit_identical(tmp_path: Path) -> None:
    d = drive()
    path = tmp_path / "drive.csv"
    write_csv(d, path)
    reader = open_recording(path)
    assert isinstance(reader, CsvSource)
    s = reader.read()
    assert s.counts == {}, s.summary()
    assert np.array_equal(s.suspension.t_ns, d.t_ns)
    for c in ("acc_sprung", "acc_unsprung", "deflection"):
        assert np.array_equal(s.suspension[c], d.suspension[c])
    assert np.array_equal(s.speed.t_ns, d.speed_t_ns) and np.array_equal(s.speed["speed"], d.speed)
    for c in ("latitude", "longitude", "altitude"):
        assert np.array_equal(s.gps[c], d.gps[c])


def test_chunked_equals_whole(tmp_path: Path) -> None:
    path = tmp_path / "drive.csv"
    write_csv(drive(), path)
    whole = CsvSource(path).read()
    joined = SensorStreams.concat(CsvSource(path, chunk_size=33).chunks())
    for ch in ("suspension", "speed", "gps"):
        assert joined.channel(ch).equals(whole.channel(ch))


@pytest.mark.parametrize("unit,factor", [("s", 1e-9), ("ms", 1e-6), ("us", 1e-3)])
def test_units_and_columns(tmp_path: Path, unit: str, factor: float) -> None:
    d = drive()
    path = tmp_path / "logger.csv"
    g = 9.80665
    with open(path, "w") as fh:
        fh.write("time;az_body;az_wheel;travel_mm;v_kmh\n")
        for i, t in enumerate(d.t_ns.tolist()):
            ts = repr(round(t * factor, 9))
            a, u = float(d.suspension["acc_sprung"][i]) / g, float(d.suspension["acc_unsprung"][i]) / g
            x, v = float(d.suspension["deflection"][i]) * 1000, float(d.speed[i // 2]) * 3.6
            fh.write(f"{ts};{a!r};{u!r};{x!r};{v!r}\n")
    mapping = {"time": {"column": "time", "unit": unit},
               "acc_sprung": {"column": "az_body", "unit": "g"}, "acc_unsprung": {"column": "az_wheel", "unit": "g"},
               "deflection": {"column": "travel_mm", "unit": "mm"}, "speed": {"column": "v_kmh", "unit": "km/h"},
               "latitude": None, "longitude": None, "altitude": None, "delimiter": ";"}
    s = read_recording(path, mapping=mapping)
    assert s.counts == {}, s.summary()
    assert np.array_equal(s.suspension.t_ns, d.t_ns)  # decimal time parsing: exact
    for c in ("acc_sprung", "acc_unsprung", "deflection"):
        np.testing.assert_allclose(s.suspension[c], d.suspension[c], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(s.speed["speed"], d.speed[np.arange(d.t_ns.size) // 2], rtol=1e-13)


def test_scale_and_offset(tmp_path: Path) -> None:
    path = tmp_path / "x.csv"
    path.write_text("t,a,u\n0,1.0,2.0\n1,1.5,2.5\n")
    m = CsvMapping.from_dict({"time": {"column": "t", "unit": "s"}, "acc_sprung": {"column": "a", "offset": -1.0},
                              "acc_unsprung": {"column": "u", "scale": 2.0, "unit": "g"}})
    s = CsvSource(path, m).read()
    assert s.suspension.t_ns.tolist() == [0, 1_000_000_000]
    assert s.suspension["acc_sprung"].tolist() == [0.0, 0.5]
    assert s.suspension["acc_unsprung"].tolist() == [4.0 * 9.80665, 5.0 * 9.80665]


def test_header_required(tmp_path: Path) -> None:
    path = tmp_path / "nohead.csv"
    path.write_text("0,0.1,0.2\n10,0.1,0.2\n")
    with pytest.raises(InputError, match=r"nohead\.csv:1: no header line"):
        CsvSource(path)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(InputError, match="empty.csv: empty file"):
        CsvSource(empty)


def test_missing_columns_and_bad_units_are_config_errors(tmp_path: Path) -> None:
    path = tmp_path / "x.csv"
    path.write_text("time,az\n0,1\n")
    with pytest.raises(InputError, match=r"time column 't_ns' not in the header \['time', 'az'\]"):
        CsvSource(path)
    with pytest.raises(InputError, match=r"column 'az_wheel' \(mapped to acc_unsprung\) not in the header"):
        CsvSource(path, CsvMapping.from_dict({"time": "time", "acc_unsprung": "az_wheel"}))
    with pytest.raises(InputError, match="unit 'km/h' is not a unit of acceleration"):
        CsvMapping.from_dict({"acc_sprung": {"column": "az", "unit": "km/h"}})
    with pytest.raises(InputError, match="time unit 'min'"):
        CsvMapping.from_dict({"time": {"column": "time", "unit": "min"}})


def test_absent_default_columns_are_reported(tmp_path: Path) -> None:
    path = tmp_path / "susp.csv"
    path.write_text("t_ns,acc_sprung,acc_unsprung\n0,0.1,0.2\n10000000,0.1,0.3\n")
    s = CsvSource(path).read()
    assert len(s.suspension) == 2 and np.isnan(s.suspension["deflection"]).all()
    assert s.count(IssueKind.MISSING_TOPIC) == 3  # speed, latitude, longitude


def test_bad_values_name_file_line_and_value(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("t_ns,acc_sprung,acc_unsprung\n0,0.1,0.2\n10,abc,0.2\nxyz,0.1,0.2\n30,0.1\n40,0.1,0.3\n")
    s = CsvSource(path).read()
    msgs = [i.message for i in s.issues if i.kind is IssueKind.MALFORMED_RECORD]
    assert any("bad.csv:3: column 'acc_sprung' value 'abc' is not a number" in m for m in msgs), msgs
    assert any("bad.csv:4: time 't_ns' = 'xyz'" in m for m in msgs), msgs
    assert any("bad.csv:5: 2 fields, the header has 3" in m for m in msgs), msgs
    assert s.suspension.t_ns.tolist() == [0, 10, 40]  # reading went on
    assert np.isnan(s.suspension["acc_sprung"][1])


def test_dispatch_by_extension(tmp_path: Path) -> None:
    can_csv = tmp_path / "bus.csv"
    write_can_log(simulate(get_scenario("P2"), seed=1, duration_s=0.2), can_csv)
    assert isinstance(open_recording(can_csv), CanLogReader)  # python-can's CSV header is recognised
    other = tmp_path / "x.parquet"
    other.write_bytes(b"PAR1")
    with pytest.raises(InputError, match=r"unknown recording format '\.parquet'; supported: \.mcap"):
        open_recording(other)
    with pytest.raises(InputError, match="no such file"):
        open_recording(tmp_path / "missing.mcap")
