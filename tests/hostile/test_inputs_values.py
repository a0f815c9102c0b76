"""Values that aborted a whole run (issue 13, item 2): each must be an issue of its row/message, the rest read.

A 400-digit integer in one JSON message, a CAN or CSV timestamp beyond int64 ns, a CSV line over
the csv module's 128 KiB field limit.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

try:
    from inputs_helpers import chunk, mcap_file, message, run_cli, speed_defs, speed_records
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import chunk, mcap_file, message, run_cli, speed_defs, speed_records  # type: ignore

from roadstream.io.can_io import CanLogReader, write_can_log
from roadstream.io.csv_io import write_csv
from roadstream.io.inputs import IssueKind, read_recording
from roadstream.io.mcap_source import McapMapping, McapSource
from roadstream.scenarios import Drive, get_scenario, simulate


@lru_cache(maxsize=1)
def drive() -> Drive:
    return simulate(get_scenario("P2"), seed=1, duration_s=3.0)


def _text(s, kind: IssueKind) -> str:
    return " | ".join(i.message for i in s.issues if i.kind is kind)


# -- JSON ----------------------------------------------------------------------------------------------

def test_mcap_400_digit_integer_is_an_issue_of_its_message(tmp_path: Path) -> None:
    big = b'{"speed": 1' + b"7" * 399 + b"}"
    recs = speed_defs() + speed_records(4) + message(1, 100_000_000, big, seq=4) + speed_records(4, t0=200_000_000)
    path = mcap_file(tmp_path / "big.mcap", [chunk(recs, t0=0, t1=260_000_000)])
    s = McapSource(path).read()
    assert len(s.speed) == 9 and np.isnan(s.speed["speed"][4]) and np.isfinite(s.speed["speed"][:4]).all()
    assert s.count(IssueKind.NON_FINITE) == 1 and "400 digits" in _text(s, IssueKind.NON_FINITE)


# -- CSV -------------------------------------------------------------------------------------------------

def _csv_lines(path: Path) -> list[str]:
    write_csv(drive(), path)
    return path.read_text().split("\n")


def test_csv_timestamp_beyond_int64_is_an_issue_of_its_row(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    lines = _csv_lines(path)
    n_rows = len([x for x in lines[1:] if x])
    lines.insert(10, "9223372036854775808," + ",".join(["0.1"] * 7))  # 2**63 ns
    lines.insert(20, "1e999999999,0.1,0.1,,,,,")
    lines.insert(30, "-5,0.1,0.1,,,,,")
    path.write_text("\n".join(lines))
    s = read_recording(path)
    assert len(s.suspension) == drive().t_ns.size and n_rows == drive().t_ns.size
    assert s.count(IssueKind.MALFORMED_RECORD) == 3, s.summary()
    text = _text(s, IssueKind.MALFORMED_RECORD)
    assert "t.csv:11: time 't_ns' = '9223372036854775808' is outside 0..9223372036854775807 ns" in text
    assert "t.csv:21" in text and "t.csv:31" in text


def test_csv_line_over_128_kib_is_an_issue_of_its_row(tmp_path: Path) -> None:
    path = tmp_path / "long.csv"
    lines = _csv_lines(path)
    lines.insert(5, "40000000,0." + "1" * 200_000 + ",0.2,,,,,")  # one field over the csv module's limit
    lines.insert(7, "x" * 3_000_000)  # a 3 MB line
    # a quoted field over three lines, each under the line limit, together over the field limit
    lines.insert(9, '50000000,"0.1\n' + "2" * 70_000 + "\n" + "2" * 70_000 + '",0.3,,,,,')
    path.write_text("\n".join(lines))
    s = read_recording(path)
    assert len(s.suspension) == drive().t_ns.size, s.summary()
    text = _text(s, IssueKind.MALFORMED_RECORD)
    assert s.count(IssueKind.MALFORMED_RECORD) == 3, text
    assert "long.csv:6: line of" in text and "long.csv:8: line of 3000001 characters" in text
    assert "long.csv:12: unreadable row (field larger than field limit" in text
    # an overlong line inside a quoted field: the row is skipped, not read with the line left out
    lines2 = _csv_lines(path)
    lines2.insert(5, '40000000,"0.1\n' + "9" * 200_000 + '\n",0.2,,,,,')
    path.write_text("\n".join(lines2))
    s2 = read_recording(path)
    assert len(s2.suspension) == drive().t_ns.size and s2.count(IssueKind.DUPLICATE_TIME) == 0
    assert s2.count(IssueKind.MALFORMED_RECORD) == 1 and "long.csv:7: line of 200001 characters" in _text(
        s2, IssueKind.MALFORMED_RECORD)


# -- CAN -------------------------------------------------------------------------------------------------

def test_can_timestamp_beyond_int64_is_an_issue_of_its_frame(tmp_path: Path) -> None:
    for ext, bad in ((".log", "(10000000000.000000) vcan0 130#0C0E R"),
                     (".asc", " 10000000000.000000 1  130             Rx   d 2 0C 0E"),
                     (".csv", "1e300,0x130,0,0,0,2,DA4=")):
        path = tmp_path / f"t{ext}"
        write_can_log(drive(), path)
        lines = path.read_text().split("\n")
        at = 8 if ext != ".log" else 3
        lines.insert(at, bad)
        path.write_text("\n".join(lines))
        s = CanLogReader(path).read()
        assert len(s.suspension) == drive().t_ns.size and len(s.speed) == drive().speed_t_ns.size, (ext, s.summary())
        assert s.count(IssueKind.MALFORMED_FRAME) == 1, (ext, s.summary())
        assert "outside 0..9223372036854775807 ns" in _text(s, IssueKind.MALFORMED_FRAME)


# -- the whole run (CLI): before, exit 1 and no output --------------------------------------------------------

def test_replay_of_a_csv_with_bad_rows_writes_its_output(tmp_path: Path) -> None:
    d = simulate(get_scenario("P2"), seed=1, duration_s=20.0)
    path = tmp_path / "drive.csv"
    write_csv(d, path)
    lines = path.read_text().split("\n")
    lines.insert(50, "9223372036854775808,0.1,0.1,,,,,")
    lines.insert(60, "60000000,0." + "1" * 200_000 + ",0.2,,,,,")
    path.write_text("\n".join(lines))
    out = tmp_path / "out.mcap"
    r = run_cli(["replay", str(path), "--out", str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    from roadstream.io.mcap_io import read_columns

    assert read_columns(out, "/estimate/road")["t_ns"].size > 1000


def test_json_message_with_a_huge_integer_through_the_replay(tmp_path: Path) -> None:
    from roadstream.io.drive_mcap import write_drive_to
    from roadstream.io.mcap_io import McapJsonWriter, read_columns

    d = simulate(get_scenario("P2"), seed=1, duration_s=20.0)
    path = tmp_path / "drive.mcap"
    with McapJsonWriter(path) as w:
        write_drive_to(w, d, truth=False)
        w.write_encoded("/vehicle/speed", "roadstream.Speed", int(d.t_ns[-1]) + 5_000_000,
                        json.dumps({"speed": 10 ** 400}).encode())
    out = tmp_path / "out.mcap"
    r = run_cli(["replay", str(path), "--out", str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    assert read_columns(out, "/estimate/road")["t_ns"].size > 1000


# -- conversions ---------------------------------------------------------------------------------------------

def test_a_conversion_that_overflows_is_non_finite_and_counted(tmp_path: Path) -> None:
    import pytest

    from roadstream.io.inputs import InputError

    path = tmp_path / "g.csv"
    path.write_text("time,az,aw\n0.00,1e308,0.1\n0.01,0.2,0.1\n")
    m = {"time": {"column": "time", "unit": "s"}, "acc_sprung": {"column": "az", "unit": "g"}, "acc_unsprung": "aw"}
    s = read_recording(path, mapping=m)
    assert np.isnan(s.suspension["acc_sprung"][0]) and s.suspension["acc_sprung"][1] == 0.2 * 9.80665
    assert s.count(IssueKind.NON_FINITE) == 1 and "beyond float64" in _text(s, IssueKind.NON_FINITE)
    recs = speed_defs() + message(1, 0, b'{"speed": 1e308}') + message(1, 20_000_000, b'{"speed": 2.0}', seq=1)
    mp = mcap_file(tmp_path / "s.mcap", [chunk(recs, t0=0, t1=20_000_000)])
    s2 = McapSource(mp, mapping=McapMapping.from_dict(
        {"speed": {"topic": "/vehicle/speed", "field": "speed", "scale": 10.0}})).read()
    assert np.isnan(s2.speed["speed"][0]) and s2.speed["speed"][1] == 20.0 and s2.count(IssueKind.NON_FINITE) == 1
    with pytest.raises(InputError, match="must be finite"):
        read_recording(path, mapping={**m, "acc_unsprung": {"column": "aw", "scale": float("nan")}})
    with pytest.raises(InputError, match="must be finite"):
        McapSource(mp, mapping=McapMapping.from_dict(
            {"speed": {"topic": "/vehicle/speed", "field": "speed", "offset": float("inf")}}))


def test_a_chunk_of_only_late_samples_is_dropped_not_a_crash(tmp_path: Path) -> None:
    """Found by tools/fuzz.py (mcap_mutated): a chunk whose every sample is before the previous chunk's
    left an empty batch that the stuck-sensor check indexed (IndexError: the whole read stopped)."""
    path = tmp_path / "late.csv"
    rows = [f"{t * 10_000_000},0.1,0.2" for t in range(10)] + [f"{t * 10_000_000},0.3,0.4" for t in range(5)]
    rows += [f"{t * 10_000_000},0.5,0.6" for t in range(10, 15)]
    path.write_text("t_ns,acc_sprung,acc_unsprung\n" + "\n".join(rows) + "\n")
    s = read_recording(path, chunk_size=5)
    assert len(s.suspension) == 15 and s.count(IssueKind.OUT_OF_ORDER) == 5, s.summary()
