"""The MCAP bulk-decode path counts a chunk's messages once, also when the chunk falls back.

``_bulk_chunks`` decodes a chunk's mapped topics as columns; when one topic needs the checked path (a
string where a number goes, a payload that is not JSON), the whole chunk is read again message by
message. Before: the topics decoded before the failing one had already been added to ``messages`` (and
a side topic's undecodable rows to ``side_skipped``), and the per-message pass added them again.
"""

from __future__ import annotations

import json
from pathlib import Path

try:
    from inputs_helpers import channel, chunk, mcap_file, message, schema
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import channel, chunk, mcap_file, message, schema  # type: ignore

from roadstream.io.inputs import IssueKind
from roadstream.io.mcap_source import McapSource

STEP = 10_000_000
SIDE = "/truth/road"


def _susp(i: int) -> bytes:
    return json.dumps({"acc_sprung": 0.1 * i, "acc_unsprung": 0.2 * i, "deflection": 0.001 * i}).encode()


def _file(path: Path, n: int, speed_payload, side_payload=None) -> Path:
    """One chunk: the side topic (channel 1, when given), suspension (2), speed (3); ``n`` messages each."""
    defs = schema(1, "roadstream.Any") + channel(2, "/vehicle/suspension") + channel(3, "/vehicle/speed")
    if side_payload is not None:
        defs = channel(1, SIDE) + defs
    recs = []
    for i in range(n):
        t = i * STEP
        if side_payload is not None:
            recs.append(message(1, t, side_payload(i)))
        recs.append(message(2, t, _susp(i)))
        recs.append(message(3, t, speed_payload(i)))
    return mcap_file(path, [chunk(defs + b"".join(recs), t0=0, t1=(n - 1) * STEP)])


def _read(path: Path, **kw) -> McapSource:
    src = McapSource(path, **kw)
    src.read()
    return src


def test_a_chunk_that_falls_back_counts_its_messages_once(tmp_path):
    n = 50
    path = _file(tmp_path / "f.mcap", n, lambda i: json.dumps({"speed": "fast" if i == 7 else 10.0}).encode())
    src = _read(path)
    assert src.fast_chunks == 0  # the string sent this chunk down the checked path
    assert src.messages == 2 * n, src.messages  # before: 3 n (the suspension topic counted twice)
    assert src.issues.total[IssueKind.MALFORMED_RECORD] == 1  # the string, named once


def test_a_clean_chunk_on_the_bulk_path_counts_the_same(tmp_path):
    n = 50
    path = _file(tmp_path / "f.mcap", n, lambda i: json.dumps({"speed": 10.0 + i}).encode())
    src = _read(path)
    assert src.fast_chunks == 1 and src.messages == 2 * n


def test_undecodable_side_rows_are_counted_once_when_the_chunk_falls_back(tmp_path):
    n = 40
    path = _file(tmp_path / "f.mcap", n,
                 speed_payload=lambda i: b"{not json" if i == 3 else json.dumps({"speed": 10.0}).encode(),
                 side_payload=lambda i: b"\xff" if i % 4 == 0 else json.dumps({"iri": 2.0}).encode())
    src = _read(path, side_topics=(SIDE,))
    assert src.fast_chunks == 0
    assert src.side_skipped == n // 4, src.side_skipped  # before: 2 n/4 (decoded one by one twice)
    assert src.messages == 2 * n - 1  # the payload that is not JSON is skipped, and counted once as an issue
    assert src.issues.total[IssueKind.MALFORMED_RECORD] == 1
    t, rows = src.take_side(SIDE)
    assert len(t) == n and len(rows) == n and sum(r is None for r in rows) == n // 4
