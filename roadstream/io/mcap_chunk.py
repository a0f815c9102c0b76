"""MCAP Chunk records: a chunk's body -> its records, decompressed within bounds and CRC-checked.

Split out of :mod:`roadstream.io.mcap_source` (which re-exports these names). Bounded against
hostile input (issue 13): a chunk may declare at most :data:`MAX_CHUNK_BYTES`; decompression stops
one byte past the declared size (a zstd or lz4 bomb costs at most that much memory); an unknown
compression name is an error, never read as raw data.

>>> import struct, zlib
>>> recs = b"records"
>>> body = struct.pack("<QQQII", 0, 0, len(recs), zlib.crc32(recs), 0) + struct.pack("<Q", len(recs)) + recs
>>> chunk_records(body)
b'records'
"""

from __future__ import annotations

import struct
import zlib

__all__ = ["CHUNK_FIXED", "MAX_CHUNK_BYTES", "ChunkError", "chunk_records"]

CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 8  # start, end, uncompressed_size, crc, compression string length, records length

#: the most bytes one chunk may declare (and inflate to), and the largest record read into memory; a chunk
#: that declares more is skipped as damaged without decompressing it (writers use 1-64 MiB chunks)
MAX_CHUNK_BYTES = 256 << 20


class ChunkError(ValueError):
    """A chunk that cannot be used: cut short, unknown compression, does not inflate to its declared size, bad CRC."""


def _inflate(compression: str, data: bytes | memoryview, size: int) -> bytes:
    """``data`` decompressed to at most ``size`` bytes (more is an error: nothing beyond ``size + 1`` is made)."""
    if compression == "":
        out = bytes(data)
    elif compression == "zstd":
        import zstandard

        try:
            dctx = zstandard.ZstdDecompressor(max_window_size=1 << 27)
            with dctx.stream_reader(data, read_across_frames=True) as reader:
                parts, got = [], 0
                while got <= size:
                    part = reader.read(size + 1 - got)
                    if not part:
                        break
                    parts.append(part)
                    got += len(part)
            out = b"".join(parts)
        except zstandard.ZstdError as exc:
            raise ChunkError(f"zstd: {exc}") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            d = lz4.frame.LZ4FrameDecompressor()
            out = d.decompress(bytes(data), max_length=size + 1)
        except RuntimeError as exc:
            raise ChunkError(f"lz4: {exc}") from None
    else:
        raise ChunkError(f"unknown compression {compression[:40]!r} (readable: '', 'zstd', 'lz4')")
    if len(out) > size:
        raise ChunkError(f"{compression or 'uncompressed'} data inflates beyond the {size} bytes the chunk declares")
    if len(out) < size:
        raise ChunkError(f"{compression or 'uncompressed'} data gives {len(out)} bytes, the chunk declares {size}")
    return out


def chunk_records(body: bytes | memoryview, *, limit: int = MAX_CHUNK_BYTES) -> bytes:
    """A Chunk record's body -> its records: decompressed, bounded by the declared ``uncompressed_size``
    (itself at most ``limit``) and CRC-checked. Raises :class:`ChunkError` saying why not."""
    n = len(body)
    if n < CHUNK_FIXED:
        raise ChunkError(f"chunk record of {n} bytes is shorter than its {CHUNK_FIXED}-byte fixed fields")
    _t0, _t1, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
    if clen > n - CHUNK_FIXED:
        raise ChunkError(f"compression name of {clen} bytes runs past the record")
    comp = bytes(body[32:32 + clen]).decode("utf-8", "replace")
    (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
    p = 40 + clen
    if rlen > n - p:
        raise ChunkError(f"records of {rlen} bytes run past the record ({n - p} left)")
    if size > limit:
        raise ChunkError(f"declares {size} bytes uncompressed, more than the limit of {limit} bytes "
                         "(McapSource max_chunk_bytes)")
    out = _inflate(comp, memoryview(body)[p:p + rlen], size)
    if crc != 0 and zlib.crc32(out) != crc:
        raise ChunkError(f"CRC of the uncompressed records is {zlib.crc32(out):#010x}, the chunk says {crc:#010x}")
    return out
