"""Hostile MCAP chunks (issue 13, item 2): decompression bombs, unknown compression, chunk-size limits."""

from __future__ import annotations

from pathlib import Path

import pytest

try:
    from inputs_helpers import chunk, mcap_file, run_py, speed_chunk, speed_defs, speed_records
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import chunk, mcap_file, run_py, speed_chunk, speed_defs, speed_records  # type: ignore

from roadstream.io.inputs import IssueKind
from roadstream.io.mcap_source import ChunkError, McapSource, chunk_records

GIB = 1 << 30


def _zstd_bomb(total: int) -> bytes:
    """Concatenated zstd frames of zeros: ``total`` bytes inflated, a few hundred KB compressed."""
    import zstandard

    part = 64 << 20
    frame = zstandard.ZstdCompressor(level=19).compress(b"\0" * part)
    return frame * (total // part)


def _corrupt(s) -> str:
    return " | ".join(i.message for i in s.issues if i.kind is IssueKind.CORRUPT)


def _bomb_file(path: Path, declared: int) -> Path:
    bomb = _zstd_bomb(4 * GIB)
    assert len(bomb) < 700_000
    return mcap_file(path, [speed_chunk(5), chunk(b"", compressed=bomb, declared=declared, crc=False, t0=200_000_000,
                                                   t1=300_000_000), speed_chunk(5, t0=1_000_000_000)])


_BOUNDED_READ = """
import resource, sys
from roadstream.io import mcap_fast
mcap_fast.warm_up()
from roadstream.io.mcap_source import McapSource
vm = [int(l.split()[1]) * 1024 for l in open('/proc/self/status') if l.startswith('VmSize')][0]
resource.setrlimit(resource.RLIMIT_AS, (vm + (1 << 30), resource.getrlimit(resource.RLIMIT_AS)[1]))
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
s = McapSource(sys.argv[1] if len(sys.argv) > 1 else PATH).read()
grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
print(len(s.speed), s.count(__import__('roadstream.io.inputs', fromlist=['x']).IssueKind.CORRUPT), round(grew))
"""


@pytest.mark.parametrize("declared", [4 * GIB, 1 << 20], ids=["declares-4GiB", "declares-1MiB"])
def test_mcap_zstd_bomb_is_bounded(tmp_path: Path, declared: int) -> None:
    path = _bomb_file(tmp_path / "bomb.mcap", declared)
    # in a subprocess with 1 GiB of address space to spare: before the fix, MemoryError (or 4 GiB of RAM)
    r = run_py(_BOUNDED_READ.replace("PATH", repr(str(path))), timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    n, corrupt, grew_mb = map(int, r.stdout.split())
    assert (n, corrupt) == (10, 1)  # the chunks around the bomb are read
    assert grew_mb < 300, f"peak RSS grew by {grew_mb} MB"


def test_mcap_chunk_declaring_more_than_the_limit_is_skipped(tmp_path: Path) -> None:
    path = mcap_file(tmp_path / "big.mcap", [speed_chunk(5), speed_chunk(5, t0=1_000_000_000)])
    s = McapSource(path, max_chunk_bytes=100).read()
    assert len(s.speed) == 0 and s.count(IssueKind.CORRUPT) == 2
    assert "more than the limit of 100 bytes" in _corrupt(s)
    s2 = McapSource(path).read()
    assert len(s2.speed) == 10 and s2.count(IssueKind.CORRUPT) == 0


def test_mcap_unknown_compression_is_an_error_of_that_chunk(tmp_path: Path) -> None:
    raw = speed_defs() + speed_records(5, t0=200_000_000)
    path = mcap_file(tmp_path / "brotli.mcap", [speed_chunk(5), chunk(raw, compression="brotli", compressed=raw,
                                                                      t0=200_000_000, t1=280_000_000),
                                                 speed_chunk(5, t0=1_000_000_000)])
    s = McapSource(path).read()
    assert len(s.speed) == 10, s.summary()  # not read as raw data
    assert s.count(IssueKind.CORRUPT) == 1 and "unknown compression 'brotli'" in _corrupt(s)


@pytest.mark.parametrize("compression", ["", "zstd", "lz4"])
def test_mcap_each_known_compression_reads(tmp_path: Path, compression: str) -> None:
    path = mcap_file(tmp_path / "c.mcap", [speed_chunk(7, compression=compression)])
    s = McapSource(path).read()
    assert len(s.speed) == 7 and s.count(IssueKind.CORRUPT) == 0, s.summary()


def test_chunk_records_checks_size_and_crc() -> None:
    recs = speed_defs() + speed_records(3)
    body = chunk(recs)[9:]
    assert chunk_records(body) == recs
    for bad, needle in ((chunk(recs, declared=len(recs) + 1)[9:], "declares"),
                        (chunk(recs, declared=len(recs) - 1)[9:], "inflates beyond"),
                        (chunk(recs, compression="", declared=len(recs) + 5)[9:], "declares"),
                        (body[:30], "shorter than"), (body[:-3], "run past")):
        with pytest.raises(ChunkError, match=needle):
            chunk_records(bad)
    flipped = bytearray(body)
    flipped[24] ^= 0xFF  # the CRC
    with pytest.raises(ChunkError, match="CRC"):
        chunk_records(bytes(flipped))
