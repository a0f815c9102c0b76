"""Builders for hostile input files (MCAP records byte by byte, CSV, CAN) and a CLI runner.

The MCAP layouts follow the specification (https://mcap.dev/spec): every record is
``opcode u8 | length u64 | body``; strings are ``u32 length | utf-8``; ``bytes`` fields are
``u32 length | data`` except a chunk's records (``u64 length | data``).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"
REPO = Path(__file__).resolve().parents[2]


def _s(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def record(op: int, body: bytes, length: int | None = None) -> bytes:
    """One record; ``length`` overrides the length field (to lie about it)."""
    return struct.pack("<BQ", op, len(body) if length is None else length) + body


def header() -> bytes:
    return record(0x01, _s("") + _s("hostile"))


def schema(sid: int = 1, name: str = "roadstream.Speed", encoding: str = "jsonschema", data: bytes = b"{}") -> bytes:
    return record(0x03, struct.pack("<H", sid) + _s(name) + _s(encoding) + struct.pack("<I", len(data)) + data)


def channel(cid: int = 1, topic: str = "/vehicle/speed", encoding: str = "json", sid: int = 1) -> bytes:
    return record(0x04, struct.pack("<HH", cid, sid) + _s(topic) + _s(encoding) + struct.pack("<I", 0))


def message(cid: int, t: int, data: bytes, seq: int = 0, length: int | None = None) -> bytes:
    """A Message record; ``t`` is written as u64 (so t >= 2**63 can be written)."""
    body = struct.pack("<HIQQ", cid, seq, t % (1 << 64), t % (1 << 64)) + data
    return record(0x05, body, length)


def chunk(records: bytes, *, compression: str = "zstd", t0: int = 0, t1: int = 0, declared: int | None = None,
          crc: bool = True, compressed: bytes | None = None) -> bytes:
    """A Chunk record holding ``records`` (CRC of the uncompressed data unless ``crc=False``)."""
    if compressed is None:
        if compression == "zstd":
            import zstandard

            compressed = zstandard.compress(records)
        elif compression == "lz4":
            import lz4.frame

            compressed = lz4.frame.compress(records)
        else:
            compressed = records
    size = len(records) if declared is None else declared
    body = (struct.pack("<QQQI", t0, t1, size, zlib.crc32(records) if crc else 0) + _s(compression)
            + struct.pack("<Q", len(compressed)) + compressed)
    return record(0x06, body)


def data_end() -> bytes:
    return record(0x0F, struct.pack("<I", 0))


def footer() -> bytes:
    return record(0x02, struct.pack("<QQI", 0, 0, 0))


def mcap_file(path: Path, records: Iterable[bytes]) -> Path:
    """MAGIC, header, ``records``, data end, footer, MAGIC (no summary section)."""
    path.write_bytes(MAGIC + header() + b"".join(records) + data_end() + footer() + MAGIC)
    return path


def speed_payload(v: float) -> bytes:
    return json.dumps({"speed": v}).encode()


def speed_records(n: int, t0: int = 0, cid: int = 1, step: int = 20_000_000, v0: float = 10.0) -> bytes:
    return b"".join(message(cid, t0 + i * step, speed_payload(v0 + i * 0.01), seq=i) for i in range(n))


def speed_defs() -> bytes:
    return schema() + channel()


def speed_chunk(n: int, t0: int = 0, **kw: object) -> bytes:
    recs = speed_defs() + speed_records(n, t0)
    return chunk(recs, t0=t0, t1=t0 + (n - 1) * 20_000_000, **kw)  # type: ignore[arg-type]


def run_py(code: str, timeout: float = 180, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter of this venv (a crash there is not a crash of pytest)."""
    return subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=timeout,
                          cwd=str(REPO), env={**os.environ, **(env or {})})


def run_cli(args: Sequence[str], timeout: float = 300, preexec: object = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "roadstream", *args], check=False, capture_output=True, text=True,
                          timeout=timeout, cwd=str(REPO), preexec_fn=preexec)  # type: ignore[arg-type]


# the address-space cap of the fuzz targets (RLIMIT_AS at the current size + extra bytes, restored after)
from tools.fuzz import memory_cap  # noqa: E402,F401
