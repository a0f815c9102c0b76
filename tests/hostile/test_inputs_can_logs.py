"""CAN log files (issue 13, item 2): a BLF cut in half, an ASC log's absolute start time, overlong lines."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from roadstream.io.can_io import CanLogReader, asc_start_ns, write_can_log
from roadstream.io.inputs import IssueKind
from roadstream.scenarios import Drive, get_scenario, simulate


@lru_cache(maxsize=1)
def drive() -> Drive:
    return simulate(get_scenario("P2"), seed=1, duration_s=5.0)


def _text(s, kind: IssueKind) -> str:
    return " | ".join(i.message for i in s.issues if i.kind is kind)


def test_blf_cut_in_half_reports_truncation(tmp_path: Path) -> None:
    path = tmp_path / "drive.blf"
    write_can_log(drive(), path)
    whole = CanLogReader(path).read()
    assert whole.counts == {}, whole.summary()
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 5):
        half = tmp_path / f"half{cut}.blf"
        half.write_bytes(data[:cut])
        s = CanLogReader(half).read()
        assert s.count(IssueKind.TRUNCATED) == 1, s.summary()
        assert "no issues" not in s.summary()
        assert f"ends at byte {cut}, its header says {len(data)} bytes" in _text(s, IssueKind.TRUNCATED)
        n = len(s.suspension)
        assert 0 < n <= len(whole.suspension)
        assert np.array_equal(s.suspension.t_ns, whole.suspension.t_ns[:n])  # what was read is kept


def test_asc_keeps_its_absolute_start_time(tmp_path: Path) -> None:
    path = tmp_path / "drive.asc"
    start = 1_700_000_000.25  # Tue Nov 14 22:13:20.250 2023 UTC
    write_can_log(drive(), path, start_time_s=start)
    text = path.read_text()
    assert "Begin Triggerblock" in text
    s = CanLogReader(path).read()
    assert s.counts == {}, s.summary()
    t0 = asc_start_ns(next(ln for ln in text.split("\n") if ln.startswith("Begin Triggerblock")))[1]
    assert abs(t0 - int(start * 1e9)) < 1_000_000  # the date holds milliseconds
    # the times are the triggerblock's date plus the relative times, exactly (no float epoch)
    assert np.array_equal(s.suspension.t_ns - t0, drive().t_ns)
    assert np.array_equal(s.speed.t_ns - t0, drive().speed_t_ns)


def test_asc_start_time_of_canoe_headers(tmp_path: Path) -> None:
    base = asc_start_ns("date Wed Nov 15 10:13:20.123 am 2023")
    trig = asc_start_ns("Begin Triggerblock Wed Nov 15 10:13:20.123 pm 2023")
    assert base is not None and trig is not None and trig[0] and not base[0]
    assert trig[1] - base[1] == 12 * 3600 * 10**9
    assert asc_start_ns("date Mi Okt 11 09:00:00.000 2023") is not None  # German month names
    assert asc_start_ns("date sometime") is None
    path = tmp_path / "canoe.asc"
    path.write_text("date Wed Nov 15 10:13:20.123 am 2023\nbase hex  timestamps absolute\n"
                    "internal events logged\n// version 9.0.0\n"
                    "Begin Triggerblock Wed Nov 15 10:13:20.123 am 2023\n   0.000000 Start of measurement\n"
                    "   0.010000 1  130             Rx   d 2 0C 0E  Length = 0 BitCount = 0 ID = 304\n"
                    "   0.030000 1  130             Rx   d 2 0C 0E  Length = 0 BitCount = 0 ID = 304\n"
                    "End TriggerBlock\n")
    s = CanLogReader(path).read()
    assert (s.speed.t_ns - base[1]).tolist() == [10_000_000, 30_000_000], s.summary()


def test_text_log_overlong_line_is_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "drive.log"
    write_can_log(drive(), path)
    lines = path.read_text().split("\n")
    lines.insert(10, "(0.5) vcan0 130#" + "0" * 2_000_000)
    path.write_text("\n".join(lines))
    s = CanLogReader(path).read()
    assert len(s.suspension) == drive().t_ns.size
    assert s.count(IssueKind.MALFORMED_RECORD) == 1 and "drive.log:11: line of 2000017 characters" in _text(
        s, IssueKind.MALFORMED_RECORD)
