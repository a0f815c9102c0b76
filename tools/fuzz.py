"""Fuzz the input decoders: hypothesis-driven, time-bounded, one target per decoder.

Decoders (issue 13): MCAP records (``mcap_*``), CAN frames and logs (``can_*``), CSV rows (``csv_*``),
Zenoh link frames (``zenoh_frames``) and segment messages (``zenoh_segments``: through the aggregator and
the SQLite store, any vehicle id), graph YAML (``graph_yaml``: load_yaml, parse_graph, compile_graph).

    .venv/bin/python tools/fuzz.py --seconds 60            # every target, 60 s in all
    .venv/bin/python tools/fuzz.py --seconds 30 --target mcap_mutated --target csv_rows
    .venv/bin/python tools/fuzz.py --list

Each target feeds generated input to one decoder and checks what the decoders promise
(docs/inputs.md): no exception other than the documented ones (``InputError`` when a file cannot
be opened as asked, ``ChunkError`` from ``chunk_records``), every channel's times strictly
increasing within 0..2**63-1 ns, no example slower than ``--example-timeout`` seconds (a hang),
and the process's address space capped at its size after warm-up + ``--memory-mb`` (a bomb is a
MemoryError, not a machine out of memory). Inputs are small (a few KB), so anything slow or big is
an amplification. A failure prints hypothesis's shrunk example and exits 1.

The same targets run as property tests in tests/hostile/test_fuzz_decoders.py (fewer examples).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import resource
import signal
import struct
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import itertools

import numpy as np
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

__all__ = ["TARGETS", "Hang", "Target", "example_time_limit", "memory_cap", "run_target"]

T_MAX = (1 << 63) - 1
_TMP = Path(tempfile.mkdtemp(prefix="roadstream-fuzz-"))


class Hang(Exception):
    """An example ran past its time limit."""


@contextlib.contextmanager
def example_time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`Hang` in the main thread after ``seconds`` (SIGALRM; a no-op off the main thread)."""
    import threading

    if seconds <= 0 or threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_alarm(signum: int, frame: Any) -> None:
        raise Hang(f"example ran longer than {seconds:g} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _vm_size() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@contextlib.contextmanager
def memory_cap(extra_bytes: int) -> Iterator[None]:
    """RLIMIT_AS (soft) at the current address space + ``extra_bytes`` while inside; restored after."""
    old = resource.getrlimit(resource.RLIMIT_AS)
    cap = _vm_size() + extra_bytes
    if old[1] != resource.RLIM_INFINITY:
        cap = min(cap, old[1])
    resource.setrlimit(resource.RLIMIT_AS, (cap, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old)


# -- checks shared by the targets -------------------------------------------------------------------------

def check_streams(s: Any) -> None:
    """What every reader promises of its result."""
    for name in ("suspension", "speed", "gps"):
        t = s.channel(name).t_ns
        assert t.dtype == np.int64
        if t.size:
            assert int(t.min()) >= 0 and int(t.max()) <= T_MAX, (name, t.min(), t.max())
            assert bool(np.all(np.diff(t) > 0)), f"{name}: times not strictly increasing"
    assert all(n >= 0 for n in s.counts.values())


def _write(name: str, data: bytes) -> Path:
    path = _TMP / name
    path.write_bytes(data)
    return path


def read_file(name: str, data: bytes, **kw: Any) -> Any:
    """``data`` as a recording named ``name`` through ``open_recording`` (InputError: refused at open, allowed)."""
    from roadstream.io.inputs import InputError, open_recording

    path = _write(name, data)
    try:
        reader = open_recording(path, **kw)
    except InputError:
        return None
    s = reader.read()
    check_streams(s)
    return s


# -- seed corpus: small valid files, built once ----------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _drive() -> Any:
    from roadstream.scenarios import get_scenario, simulate

    return simulate(get_scenario("P2"), seed=5, duration_s=0.4)


@functools.cache
def corpus(kind: str) -> bytes:
    """A small valid recording: ``mcap`` (roadstream's writer, zstd), ``mcap_lz4``/``mcap_plain`` (the mcap
    library, lz4 / unchunked), ``log``/``asc``/``trc``/``can_csv``/``blf`` (CAN), ``csv``."""
    d = _drive()
    path = _TMP / f"corpus-{kind}"
    if kind == "mcap":
        from roadstream.io.drive_mcap import write_drive_to
        from roadstream.io.mcap_io import McapJsonWriter

        with McapJsonWriter(path, chunk_size=2048) as w:
            write_drive_to(w, d)
    elif kind in ("mcap_lz4", "mcap_plain"):
        import json

        from mcap.writer import CompressionType, Writer

        with open(path, "wb") as fh:
            w = Writer(fh, compression=CompressionType.LZ4, chunk_size=1024, use_chunking=kind == "mcap_lz4")
            w.start()
            sid = w.register_schema("roadstream.Suspension", "jsonschema", b"{}")
            cid = w.register_channel("/vehicle/suspension", "json", sid)
            sp = w.register_channel("/vehicle/speed", "json", w.register_schema("roadstream.Speed", "jsonschema",
                                                                                  b"{}"))
            for i, t in enumerate(d.t_ns.tolist()):
                w.add_message(cid, log_time=t, publish_time=t, sequence=i, data=json.dumps(
                    {"acc_sprung": float(d.suspension["acc_sprung"][i]),
                     "acc_unsprung": float(d.suspension["acc_unsprung"][i])}).encode())
            for t, v in zip(d.speed_t_ns.tolist(), d.speed.tolist(), strict=True):
                w.add_message(sp, log_time=t, publish_time=t, data=json.dumps({"speed": v}).encode())
            w.finish()
    elif kind == "csv":
        from roadstream.io.csv_io import write_csv

        path = path.with_suffix(".csv")
        write_csv(d, path)
    else:
        from roadstream.io.can_io import write_can_log

        path = path.with_suffix({"log": ".log", "asc": ".asc", "trc": ".trc", "can_csv": ".csv", "blf": ".blf"}[kind])
        write_can_log(d, path, start_time_s=1_700_000_000.0 if kind == "asc" else 0.0)
    return path.read_bytes()


# -- strategies ---------------------------------------------------------------------------------------------

_EXTREME_U64 = [0, 1, 8, 22, 0x7F, 0xFFFF, 1 << 31, 1 << 32, (1 << 62), (1 << 63) - 5, (1 << 63) - 1, 1 << 63,
                (1 << 64) - 1]

mutation = st.one_of(
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(1, 255)),
    st.tuples(st.just("u64"), st.floats(0, 1), st.sampled_from(_EXTREME_U64) | st.integers(0, (1 << 64) - 1)),
    st.tuples(st.just("u32"), st.floats(0, 1), st.sampled_from([0, 1, 0xFFFF, 1 << 31, (1 << 32) - 1])),
    st.tuples(st.just("cut"), st.floats(0, 1), st.just(0)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.binary(min_size=1, max_size=48)),
    st.tuples(st.just("delete"), st.floats(0, 1), st.integers(1, 64)),
    st.tuples(st.just("dup"), st.floats(0, 1), st.integers(1, 256)),
    st.tuples(st.just("opcode"), st.floats(0, 1), st.sampled_from([0x00, 0x05, 0x06, 0x0F, 0x10, 0x42, 0x7F, 0x80])),
)


def mutate(data: bytes, muts: list[tuple[str, float, Any]]) -> bytes:
    b = bytearray(data)
    for op, frac, arg in muts:
        if not b:
            break
        p = min(len(b) - 1, int(frac * len(b)))
        if op == "flip":
            b[p] ^= arg
        elif op == "u64":
            b[p:p + 8] = struct.pack("<Q", arg)
        elif op == "u32":
            b[p:p + 4] = struct.pack("<I", arg)
        elif op == "cut":
            del b[p:]
        elif op == "insert":
            b[p:p] = arg
        elif op == "delete":
            del b[p:p + arg]
        elif op == "dup":
            b[p:p] = b[p:p + arg]
        elif op == "opcode":
            b[p] = arg
    return bytes(b)


_TEXT = st.text(alphabet=st.sampled_from(list("0123456789abcdefABCDEFxX#()., -+eE:;RrdDTx\"\t") + ["\n"]),
                max_size=60)
_NUMBERISH = st.one_of(
    st.integers(-(1 << 70), 1 << 70).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "nan", "inf", "-inf", "null", "NA", "1e999999999", "1" * 400, "0x10", " 1 ", "1,5",
                     '"', '""', "'"]), _TEXT)


@st.composite
def text_mutations(draw: Any) -> list[tuple[str, float, str]]:
    ops = st.one_of(
        st.tuples(st.just("replace"), st.floats(0, 1), _TEXT),
        st.tuples(st.just("insert"), st.floats(0, 1), _TEXT),
        st.tuples(st.just("insert"), st.floats(0, 1), _NUMBERISH),
        st.tuples(st.just("delete"), st.floats(0, 1), st.just("")),
        st.tuples(st.just("dup"), st.floats(0, 1), st.just("")),
        st.tuples(st.just("field"), st.floats(0, 1), _NUMBERISH),
        st.tuples(st.just("char"), st.floats(0, 1), st.characters(codec="utf-8")),
    )
    return draw(st.lists(ops, min_size=1, max_size=6))


def mutate_lines(text: str, muts: list[tuple[str, float, str]]) -> str:
    lines = text.split("\n")
    for op, frac, arg in muts:
        if not lines:
            lines = [""]
        i = min(len(lines) - 1, int(frac * len(lines)))
        if op == "replace":
            lines[i] = arg
        elif op == "insert":
            lines.insert(i, arg)
        elif op == "delete":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "field":
            parts = lines[i].replace(",", " ").split(" ")
            j = int(frac * 7919) % max(1, len(parts))
            sep = "," if "," in lines[i] else " "
            parts = lines[i].split(sep)
            parts[j % len(parts)] = arg
            lines[i] = sep.join(parts)
        elif op == "char":
            s = lines[i]
            k = int(frac * 104729) % (len(s) + 1)
            lines[i] = s[:k] + arg + s[k + 1:]
    return "\n".join(lines)


# -- targets ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Target:
    name: str
    doc: str
    strategy: Callable[[], Any]
    run: Callable[[Any], None]


def _mcap_random(data: bytes) -> None:
    s = read_file("random.mcap", b"\x89MCAP0\r\n" + data)
    assert s is not None  # the magic is right: it opens, whatever follows


def _mcap_mutated(args: tuple[str, list]) -> None:
    kind, muts = args
    data = mutate(corpus(kind), muts)
    read_file(f"mutated-{kind}.mcap", data)
    from roadstream.io.mcap_io import iter_json_messages, topics_of

    path = _TMP / f"mutated-{kind}.mcap"
    with contextlib.suppress(ValueError):  # ValueError: not an MCAP file (documented)
        topics_of(path)
        for _ in iter_json_messages(path):
            pass


@functools.lru_cache(maxsize=1)
def _inner_records() -> list[bytes]:
    """The uncompressed records of each chunk of the ``mcap`` corpus file."""
    from roadstream.io.inputs import IssueLog
    from roadstream.io.mcap_source import McapSource, chunk_records

    path = _write("inner-corpus.mcap", corpus("mcap"))
    src = McapSource(path)
    src.issues = IssueLog("fuzz", logger=_quiet())
    out = []
    with open(path, "rb") as fh:
        for b in src._scan(fh, path.stat().st_size):
            if b.is_chunk:
                fh.seek(b.offset + 9)
                out.append(chunk_records(fh.read(b.length)))
    return out


def _chunk_rec(records: bytes, compression: str) -> bytes:
    import zlib

    if compression == "zstd":
        import zstandard

        comp = zstandard.compress(records)
    else:
        comp = records
    body = (struct.pack("<QQQI", 0, 1 << 40, len(records), zlib.crc32(records)) + struct.pack("<I", len(compression))
            + compression.encode() + struct.pack("<Q", len(comp)) + comp)
    return struct.pack("<BQ", 0x06, len(body)) + body


def _mcap_inner(args: tuple[int, str, list, bool]) -> None:
    """Records inside a chunk mutated, the chunk rebuilt with a valid CRC and size (so the damage reaches the
    record walk and the decoders, as a 2**63-5 length with a good CRC did)."""
    k, compression, muts, two = args
    chunks = _inner_records()
    i = k % len(chunks)
    recs = mutate(chunks[i], muts)
    header = struct.pack("<BQ", 0x01, 8) + struct.pack("<I", 0) + struct.pack("<I", 0)
    body = _chunk_rec(recs, compression) + (_chunk_rec(chunks[(i + 1) % len(chunks)], compression) if two else b"")
    if i != 0:  # the schema and channel records are in the first chunk
        body = _chunk_rec(chunks[0], compression) + body
    tail = struct.pack("<BQI", 0x0F, 4, 0) + struct.pack("<BQQQI", 0x02, 20, 0, 0, 0)
    read_file("inner.mcap", b"\x89MCAP0\r\n" + header + body + tail + b"\x89MCAP0\r\n", side_topics=("/truth/road",))


def _mcap_records(data: bytes) -> None:
    from roadstream.io.mcap_fast import scan_records

    scan = scan_records(data)
    n = len(data)
    assert scan.end <= n and (scan.complete == (scan.end == n))
    assert np.all(scan.data_start >= 0) and np.all(scan.data_start + scan.data_len <= n)
    for _p in scan.payloads():
        pass


def _json_split(args: tuple[list, list[int]]) -> None:
    """json_rows on payloads cut at random points: a list only when every payload is valid JSON on its own,
    and then equal to decoding each (the join must never make good values of bad payloads)."""
    import orjson

    from roadstream.io.mcap_fast import json_rows

    values, cuts, at_commas = args
    blob = b",".join(orjson.dumps(v) for v in values)
    if at_commas:  # cut where a comma is, and drop it: the join puts one back (the old bug's shape)
        commas = [i for i, c in enumerate(blob) if c == 0x2C]
        picks = sorted({commas[c % len(commas)] for c in cuts}) if commas and cuts else []
        payloads, a = [], 0
        for p in picks:
            payloads.append(blob[a:p])
            a = p + 1
        payloads.append(blob[a:])
    else:
        bounds = sorted({0, len(blob), *[c % (len(blob) + 1) for c in cuts]})
        payloads = [blob[a:b] for a, b in itertools.pairwise(bounds)] or [b""]
    raw = np.frombuffer(b"".join(payloads), np.uint8)
    lens = np.array([len(p) for p in payloads], np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    rows = json_rows(raw, starts, lens)
    each = []
    for p in payloads:
        try:
            each.append(orjson.loads(p))
        except orjson.JSONDecodeError:
            each = None
            break
    if rows is not None:
        assert each is not None, payloads
        assert rows == each


def _chunk_body(args: tuple[str, int, list]) -> None:
    from roadstream.io.mcap_source import ChunkError, chunk_records

    kind, size_delta, muts = args
    rec = struct.pack("<BQ", 0x05, 26) + struct.pack("<HIQQ", 1, 0, 5, 5) + b'{"a":1}'[:4]
    import zlib

    if kind == "zstd":
        import zstandard

        comp = zstandard.compress(rec * 20)
    elif kind == "lz4":
        import lz4.frame

        comp = lz4.frame.compress(rec * 20)
    else:
        comp = rec * 20
    size = max(0, len(rec) * 20 + size_delta)
    body = struct.pack("<QQQI", 0, 10, size, zlib.crc32(rec * 20)) + struct.pack("<I", len(kind)) + kind.encode() + \
        struct.pack("<Q", len(comp)) + comp
    body = mutate(body, muts)
    try:
        out = chunk_records(body, limit=1 << 20)
    except ChunkError:
        return
    assert len(out) <= 1 << 20


def _can_frames(msgs: list) -> None:
    from roadstream.io.can_io import CanDecoder
    from roadstream.io.inputs import IssueLog, SensorStreams, StreamChecker

    db = _dbc()
    issues = IssueLog("fuzz", logger=_quiet())
    dec = CanDecoder(db, issues)
    for m in msgs:
        dec.feed(m, "frame")
    out = dec.take(final=True)
    checker = StreamChecker(issues)
    checked = {ch: checker.check(ch, b) for ch, b in out.items()}
    check_streams(SensorStreams(checked["suspension"], checked["speed"], checked["gps"]))


@functools.lru_cache(maxsize=1)
def _dbc() -> Any:
    from roadstream.io.can_io import load_dbc

    return load_dbc()


@functools.lru_cache(maxsize=1)
def _quiet() -> Any:
    import logging

    lg = logging.getLogger("roadstream.fuzz")
    lg.propagate = False
    lg.addHandler(logging.NullHandler())
    return lg


def _can_frame_strategy() -> Any:
    import can

    ids = st.sampled_from([0x120, 0x130, 0x140, 0x141]) | st.integers(0, 0x1FFFFFFF)
    ts = st.floats(allow_nan=True, allow_infinity=True) | st.floats(0, 1e3) | st.sampled_from([1e10, 9.3e9, -1.0])
    frame = st.builds(can.Message, timestamp=ts, arbitration_id=ids, data=st.binary(max_size=64),
                      is_extended_id=st.booleans(), is_remote_frame=st.booleans(), is_error_frame=st.booleans(),
                      dlc=st.none() | st.integers(0, 64), is_fd=st.booleans())
    return st.lists(frame, max_size=40)


def _can_text(args: tuple[str, list]) -> None:
    kind, muts = args
    text = corpus(kind).decode("utf-8", "replace")
    ext = {"log": ".log", "asc": ".asc", "trc": ".trc", "can_csv": ".csv"}[kind]
    read_file(f"mutated{ext}", mutate_lines(text, muts).encode("utf-8", "surrogatepass"))


def _blf(muts: list) -> None:
    read_file("mutated.blf", mutate(corpus("blf"), muts))


def _csv_rows(rows: list[list[str]]) -> None:
    header = "t_ns,acc_sprung,acc_unsprung,deflection,speed,latitude,longitude,altitude"
    body = "\n".join(",".join(r) for r in rows)
    read_file("rows.csv", (header + "\n" + body + "\n").encode("utf-8", "surrogatepass"))


def _csv_mutated(muts: list) -> None:
    text = corpus("csv").decode()
    read_file("mutated.csv", mutate_lines(text, muts).encode("utf-8", "surrogatepass"))


# ---- what a peer on the network sends: Zenoh link frames (fleet-ingest) and segment messages (fleet) ----------
@functools.lru_cache(maxsize=1)
def _valid_frames() -> tuple[bytes, ...]:
    from roadstream.core.batch import Batch
    from roadstream.io.zenoh_codec import encode_frame

    t = np.arange(6, dtype=np.int64) * 10_000_000
    b = Batch(t, {"iri": np.linspace(1.0, 3.0, 6), "n": np.arange(6, dtype=np.int32)}, {"k": [1]})
    two = Batch(t, {"m": np.arange(12.0).reshape(6, 2)})
    return (encode_frame(4, {"estimate": b}), encode_frame(9, {"estimate": b.slice(0, 2), "x": two}, stream="s1"),
            encode_frame(2, {}, eos=True, reason="end_of_stream"), encode_frame(0, {"estimate": b.slice(0, 0)}))


def _zenoh_frame(args: tuple[int, list, bytes]) -> None:
    """decode_frame and the cached-layout FrameDecoder: FrameError only, the same frame from both, arrays
    within the frame's bytes, seq an int64."""
    from roadstream.io.frame_fast import FrameDecoder
    from roadstream.io.zenoh_codec import FrameError, decode_frame

    which, muts, raw = args
    frames = _valid_frames()
    data = raw if which < 0 else mutate(frames[which % len(frames)], muts)
    try:
        f = decode_frame(data)
    except FrameError as exc:
        f, err = None, str(exc)
    dec = FrameDecoder()
    for v in frames:  # layouts cached: the fast path sees the bytes too
        dec.decode(v)
    try:
        g = dec.decode(data)
    except FrameError as exc:
        assert f is None and str(exc) == err, (str(exc), f)
        return
    assert f is not None and (g.seq, g.eos, g.reason, g.stream, list(g.batches)) == \
        (f.seq, f.eos, f.reason, f.stream, list(f.batches))
    assert -(1 << 63) <= f.seq < 1 << 63
    for b in f.batches.values():
        assert b.t_ns.nbytes <= len(data)
        for name in b.columns:
            assert b[name].nbytes <= len(data) and b[name].shape[0] == len(b)


_SEGMENT = {"iri": 2.4, "iri_sigma": 0.2, "road_class": "B", "confidence": 0.8, "gq_n0": 6e-5,
            "start": {"latitude": 48.0, "longitude": 11.0}, "end": {"latitude": 48.0009, "longitude": 11.0},
            "start_distance": 0.0, "end_distance": 100.0, "samples": 1000, "valid": True}
_JSON = st.recursive(st.none() | st.booleans() | st.integers(-(2 ** 70), 2 ** 70) | st.floats(allow_nan=True)
                     | st.text(max_size=12),
                     lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                     max_leaves=16)


@functools.lru_cache(maxsize=1)
def _store() -> Any:
    from roadstream.fleet.store import MapStore

    return MapStore(_TMP / "fuzz-map.sqlite")


def _zenoh_segment(args: tuple[Any, list, bytes | None, int]) -> None:
    """decode_segment raises SegmentError only; Aggregator.ingest and MapStore.ingest never raise, whatever the
    vehicle id (any text: lone surrogates, NUL) and fields; a fused pass has finite values in range; the store's
    memory and database hold the same counts."""
    from roadstream.fleet.aggregator import Aggregator, SegmentError, decode_segment

    vehicle, fields, raw, t_ns = args
    if raw is not None:
        payload = raw
    else:
        msg = dict(_SEGMENT)
        for name, value in fields:
            msg[name] = value
        try:
            payload = __import__("json").dumps(msg).encode("utf-8", "surrogatepass")
        except (ValueError, TypeError):
            return
    try:
        msg = decode_segment(payload)
    except SegmentError:
        return
    assert isinstance(msg, dict)
    agg = Aggregator()
    r = agg.ingest(vehicle, t_ns, msg)
    assert r.status in ("fused", "rejected", "duplicate"), r
    if r.status == "fused":
        c = agg.cells[r.key]
        assert all(np.isfinite([c.iri, c.start_lat, c.start_lon, c.end_lat, c.end_lon]))
        assert -90 <= c.start_lat <= 90 and -180 <= c.start_lon <= 180
    store = _store()
    before = store.stats()["fused"]
    (res,) = store.ingest([(vehicle, t_ns, msg)])  # never raises: a bad pass is rejected on its own
    assert res.status in ("fused", "rejected", "duplicate"), res
    assert store.stats()["fused"] == before + (res.status == "fused")


_GRAPH_FILES = ("replay.yaml", "live.yaml", "can.yaml", "fleet_vehicle.yaml", "split_vehicle.yaml")
_YAML_TOKENS = st.sampled_from(["{", "}", "[", "]", ": ", "- ", "&a ", "*a", "!!python/object:os.system", "? ",
                                "|", ">", "'", '"', "#", "  ", "\t", "~", "null", ".inf", "-.nan", "1e999",
                                "0x7fffffffffffffffff", "/etc/passwd", "evil.py:Evil", "os:system", "<<: *a",
                                "%YAML 1.1", "---", "...", "\ud800", "on_error: restart", "plugin: recording",
                                "inputs: {in: x.out}", "id: source"])
_YAML_LINE = st.lists(_YAML_TOKENS | _TEXT, max_size=6).map("".join)


@st.composite
def yaml_mutations(draw: Any) -> list[tuple[str, float, str]]:
    ops = st.one_of(
        st.tuples(st.sampled_from(["replace", "insert", "field", "char"]), st.floats(0, 1), _YAML_LINE),
        st.tuples(st.sampled_from(["delete", "dup"]), st.floats(0, 1), st.just("")),
        st.tuples(st.just("char"), st.floats(0, 1), st.characters(codec="utf-8")),
    )
    return draw(st.lists(ops, min_size=1, max_size=6))


@functools.lru_cache(maxsize=None)
def _graph_text(name: str) -> str:
    return (Path(__file__).resolve().parents[1] / "config" / name).read_text()


def _graph_yaml(args: tuple[str, list, bool]) -> None:
    """A shipped graph's YAML, lines mutated -> load_yaml, parse_graph, compile_graph: a RoadstreamError
    (GraphError, ConfigError) or a plan, never another exception; no local plugin is accepted."""
    from roadstream.core.errors import RoadstreamError
    from roadstream.core.graph import compile_graph, load_yaml, parse_graph

    name, muts, as_bytes = args
    text = mutate_lines(_graph_text(name), muts)
    base = Path(__file__).resolve().parents[1] / "config"
    try:
        data = load_yaml(text.encode("utf-8", "surrogatepass") if as_bytes else text, name)
        plan = compile_graph(parse_graph(data, base))
    except RoadstreamError:
        return
    for sp in plan.stages.values():
        assert ":" not in str(sp.spec.plugin), f"a local plugin was accepted: {sp.spec.plugin!r}"


_MCAP_KINDS = st.sampled_from(["mcap", "mcap_lz4", "mcap_plain"])
_muts = st.lists(mutation, min_size=1, max_size=5)

TARGETS: dict[str, Target] = {t.name: t for t in [
    Target("mcap_random", "random bytes after the MCAP magic -> McapSource", lambda: st.binary(max_size=2048),
           _mcap_random),
    Target("mcap_mutated", "valid MCAP files (roadstream zstd, mcap lz4, unchunked) mutated -> McapSource, "
           "topics_of, iter_json_messages", lambda: st.tuples(_MCAP_KINDS, _muts), _mcap_mutated),
    Target("mcap_inner", "records inside a chunk mutated, the chunk rebuilt with a valid CRC -> McapSource",
           lambda: st.tuples(st.integers(0, 100), st.sampled_from(["", "zstd"]), _muts, st.booleans()), _mcap_inner),
    Target("mcap_records", "random bytes -> mcap_fast.scan_records (the compiled record walk)",
           lambda: st.binary(max_size=512) | st.lists(st.sampled_from(_EXTREME_U64), max_size=8).map(
               lambda xs: b"".join(b"\x05" + struct.pack("<Q", x) for x in xs)), _mcap_records),
    Target("mcap_json_split", "JSON payloads cut anywhere -> mcap_fast.json_rows (equals one-by-one decoding)",
           lambda: st.tuples(st.lists(st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6)
                                                   | st.floats(-1e9, 1e9) | st.text(max_size=8),
                                                   lambda c: st.lists(c, max_size=3)
                                                   | st.dictionaries(st.text(max_size=4), c, max_size=3),
                                                   max_leaves=8), min_size=1, max_size=6),
                             st.lists(st.integers(0, 10_000), max_size=6), st.booleans()), _json_split),
    Target("mcap_chunk", "Chunk record bodies (zstd, lz4, none, unknown) mutated -> chunk_records",
           lambda: st.tuples(st.sampled_from(["zstd", "lz4", "", "brotli"]), st.integers(-64, 64),
                             st.lists(mutation, max_size=4)), _chunk_body),
    Target("can_frames", "random python-can frames -> CanDecoder (default DBC) and the stream checks",
           _can_frame_strategy, _can_frames),
    Target("can_text", "valid candump/ASC/TRC/python-can CSV logs, lines mutated -> CanLogReader",
           lambda: st.tuples(st.sampled_from(["log", "asc", "trc", "can_csv"]), text_mutations()), _can_text),
    Target("can_blf", "a valid BLF file mutated -> CanLogReader", lambda: _muts, _blf),
    Target("csv_rows", "random CSV rows under the default header -> CsvSource",
           lambda: st.lists(st.lists(_NUMBERISH, min_size=0, max_size=10), max_size=12), _csv_rows),
    Target("csv_mutated", "a valid CSV recording, lines mutated -> CsvSource", text_mutations, _csv_mutated),
    Target("zenoh_frames", "link frames (fleet-ingest): random bytes, valid frames mutated -> decode_frame, "
           "FrameDecoder", lambda: st.tuples(st.integers(-1, 3), _muts, st.binary(max_size=400)), _zenoh_frame),
    Target("zenoh_segments", "segment messages (fleet): any vehicle id, valid segments with fields replaced by "
           "any JSON, random bytes -> decode_segment, Aggregator.ingest, MapStore.ingest",
           lambda: st.tuples(st.text(max_size=12) | st.sampled_from(["car1", "car\ud800", "a\x00b", ""]),
                             st.lists(st.tuples(st.sampled_from(sorted(_SEGMENT) + ["way", "direction",
                                                                                    "chainage_start", "flags"]),
                                                _JSON), max_size=3),
                             st.none() | st.binary(max_size=300),
                             st.integers(0, 10**6) | st.sampled_from([-1, 1 << 63, (1 << 63) - 1])),
           _zenoh_segment),
    Target("graph_yaml", "the shipped graphs' YAML, lines mutated -> load_yaml, parse_graph, compile_graph",
           lambda: st.tuples(st.sampled_from(_GRAPH_FILES), yaml_mutations(), st.booleans()), _graph_yaml),
]}


def run_target(target: Target, *, examples: int, example_timeout: float = 10.0, rng_seed: int | None = None) -> int:
    """Run ``examples`` hypothesis examples of ``target``; raises on the first failure (shrunk). Returns the count."""
    count = 0

    @settings(max_examples=examples, deadline=None, database=None, derandomize=rng_seed is None,
              suppress_health_check=list(HealthCheck), print_blob=True)
    @given(target.strategy())
    def prop(x: Any) -> None:
        nonlocal count
        count += 1
        t0 = time.perf_counter()
        with example_time_limit(example_timeout):
            target.run(x)
        dt = time.perf_counter() - t0
        assert dt < example_timeout, f"{target.name}: example took {dt:.1f} s"

    if rng_seed is not None:
        prop = seed(rng_seed)(prop)
    prop()
    return count


def warm_up() -> None:
    """Build the corpus and compile/load the kernels before the memory cap (their one-time cost is no bomb)."""
    from roadstream.io import mcap_fast

    mcap_fast.warm_up()
    for kind in ("mcap", "mcap_lz4", "mcap_plain", "log", "asc", "trc", "can_csv", "blf", "csv"):
        corpus(kind)
    _valid_frames()
    _store()
    for name in _GRAPH_FILES:
        with contextlib.suppress(Exception):
            _graph_yaml((name, [("dup", 0.0, "")], False))
    _inner_records()
    _dbc()
    for fn, arg in ((_mcap_mutated, ("mcap", [("dup", 0.5, 8)])), (_csv_mutated, [("dup", 0.5, "")]),
                    (_can_text, ("log", [("dup", 0.5, "")])), (_blf, [("dup", 0.9, 8)])):
        with contextlib.suppress(Exception):  # a failure here is the targets' to find and report
            fn(arg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="total time, shared by the targets (default 60)")
    p.add_argument("--target", action="append", choices=sorted(TARGETS), help="run only these (repeatable)")
    p.add_argument("--list", action="store_true", help="list the targets and exit")
    p.add_argument("--batch", type=int, default=50, help="examples per hypothesis run (a run shrinks its failure)")
    p.add_argument("--example-timeout", type=float, default=10.0, help="seconds one example may take (a hang)")
    p.add_argument("--memory-mb", type=int, default=1024, help="address space allowed above the warmed-up process")
    p.add_argument("--seed", type=int, default=None, help="first random seed (default: from the clock)")
    args = p.parse_args(argv)
    if args.list:
        for t in TARGETS.values():
            print(f"{t.name:16s} {t.doc}")
        return 0
    import logging

    for name in ("roadstream", "can"):  # issues are the point here: do not print them
        logging.getLogger(name).setLevel(logging.CRITICAL)
    names = args.target or list(TARGETS)
    warm_up()
    base = args.seed if args.seed is not None else int(time.time())
    share = args.seconds / len(names)
    total = 0
    t_start = time.monotonic()
    with memory_cap(args.memory_mb << 20):
        for k, name in enumerate(names):
            t_end = time.monotonic() + share
            n = rounds = 0
            while time.monotonic() < t_end:
                s = base + 1000 * k + rounds
                try:
                    n += run_target(TARGETS[name], examples=args.batch, example_timeout=args.example_timeout,
                                    rng_seed=s)
                except Exception as exc:  # noqa: BLE001 - report the finding, exit 1
                    import traceback

                    traceback.print_exc()
                    print(f"FAIL {name} (seed {s}; rerun: --target {name} --seed {s}): "
                          f"{type(exc).__name__}: {exc}", file=sys.stderr)
                    return 1
                rounds += 1
            total += n
            print(f"ok   {name:16s} {n:6d} examples")
    print(f"fuzz: {total} examples over {len(names)} targets in {time.monotonic() - t_start:.0f} s, no failure")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_DISABLE_PERFORMANCE_WARNINGS", "1")
    sys.exit(main())
