"""Close and flush errors of the MCAP output (issue 13, item 2): disk full or a file size limit at the end of a
replay ended in exit 0 and "replay written", with an unreadable file. They must raise a clear error (exit
non-zero) and never claim success."""

from __future__ import annotations

import errno
import io
import resource
from pathlib import Path

import numpy as np
import pytest

try:
    from inputs_helpers import run_cli
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import run_cli  # type: ignore

from roadstream.core.batch import Batch
from roadstream.core.errors import StageError
from roadstream.io.mcap_io import McapJsonWriter, OutputError


class FullDisk(io.RawIOBase):
    """A file that takes ``room`` bytes and then fails every write with ENOSPC (as a full disk does)."""

    def __init__(self, room: int) -> None:
        self.room = room
        self.data = bytearray()

    def writable(self) -> bool:
        return True

    def write(self, b: bytes) -> int:  # type: ignore[override]
        if len(self.data) + len(b) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.data += b
        return len(b)


def _speed(n: int) -> Batch:
    return Batch(np.arange(n, dtype=np.int64) * 20_000_000, {"speed": np.full(n, 10.0)})


@pytest.mark.parametrize("room", [200, 5_000, 40_000])
def test_writer_close_on_a_full_disk_raises_a_clear_error(tmp_path: Path, room: int) -> None:
    path = tmp_path / "out.mcap"
    w = McapJsonWriter(path, chunk_size=1 << 20)
    w._fh.close()
    w._fh = io.BufferedWriter(FullDisk(room), buffer_size=4096)  # the last chunk and summary do not fit
    for i in range(2000):
        w.write_encoded("/vehicle/speed", "roadstream.Speed", i * 20_000_000, b'{"speed":10.0}')
    with pytest.raises(OutputError, match=r"out\.mcap.*No space left on device.*the file is incomplete"):
        w.close()
    assert w.failed is not None
    with pytest.raises(OutputError):  # and it stays failed: nothing is written after the failure
        w.write_encoded("/vehicle/speed", "roadstream.Speed", 0, b"{}")
    w.close()  # closing again is a no-op


def test_writer_flush_error_is_raised(tmp_path: Path) -> None:
    w = McapJsonWriter(tmp_path / "o.mcap")
    w._fh.close()
    w._fh = io.BufferedWriter(FullDisk(100), buffer_size=64)
    w.write_encoded("/vehicle/speed", "roadstream.Speed", 0, b'{"speed":1.0}')
    with pytest.raises(OutputError, match="flushing"):
        w.flush()


def test_writer_refuses_a_negative_log_time(tmp_path: Path) -> None:
    w = McapJsonWriter(tmp_path / "neg.mcap")
    w.write_encoded("/vehicle/speed", "roadstream.Speed", -5, b'{"speed":1.0}')
    with pytest.raises(OutputError, match=r"log_time -5 ns is outside"):
        w.close()


def test_sink_end_of_stream_failure_is_not_a_stage_error(tmp_path: Path) -> None:
    """The runtime counts a StageError from flush or close as non-fatal: the sink raises OutputError itself."""
    from roadstream.stages.mcap_sink import McapSink

    sink = McapSink({"path": str(tmp_path / "s.mcap")})
    sink.open()
    sink.writer._fh.close()
    sink.writer._fh = io.BufferedWriter(FullDisk(300), buffer_size=64)
    sink.process({"speed": _speed(500)})
    with pytest.raises(OutputError) as info:
        sink.flush()
    assert not isinstance(info.value, StageError) and "s.mcap" in str(info.value)
    sink.close()


def _replay(src: Path, out: Path, limit: int | None) -> object:
    def cap() -> None:
        if limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return run_cli(["replay", str(src), "--out", str(out)], preexec=cap)


def test_replay_with_a_file_size_limit_at_close_fails_loudly(tmp_path: Path) -> None:
    from roadstream.io.drive_mcap import write_drive
    from roadstream.scenarios import get_scenario, simulate

    src = tmp_path / "drive.mcap"
    write_drive(simulate(get_scenario("P2"), seed=1, duration_s=20.0), src)
    ok = tmp_path / "ok.mcap"
    r = _replay(src, ok, None)
    assert r.returncode == 0 and "replay written" in r.stderr, r.stderr[-2000:]
    size = ok.stat().st_size
    out = tmp_path / "cut.mcap"
    r = _replay(src, out, size - 300)  # everything but the end of the summary fits
    assert r.returncode == 1, (r.returncode, r.stderr[-3000:])
    assert "replay written" not in r.stderr
    assert "cut.mcap" in r.stderr and "File too large" in r.stderr and "incomplete" in r.stderr
