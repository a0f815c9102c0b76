"""The compiled MCAP paths against the mcap library and the per-message paths they replace.

* the writer (McapJsonWriter on mcap_fast.pack_records) read back by the library, CRCs on;
* encode_packed (column by column) byte-equal to encode (row by row), in the same order;
* McapSource's bulk chunk decode equal to its per-message path, with bad values falling back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from roadstream.core.batch import Batch
from roadstream.io.contract import encode, encode_packed
from roadstream.io.drive_mcap import write_drive
from roadstream.io.inputs import IssueKind, SensorStreams
from roadstream.io.mcap_fast import float_field, interleave, json_objects, pack_messages, scan_records
from roadstream.io.mcap_io import McapJsonWriter
from roadstream.io.mcap_source import McapSource
from roadstream.scenarios import get_scenario, simulate


def _read_all(path: Path) -> tuple[list[tuple], object]:
    with open(path, "rb") as fh:
        r = make_reader(fh, validate_crcs=True)
        msgs = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, c, m in r.iter_messages(log_time_order=False)]
        summary = r.get_summary()
    with open(path, "rb") as fh:
        n_records = sum(1 for _ in StreamReader(fh, validate_crcs=True).records)
    assert n_records > len(msgs) > 0 or not msgs
    return msgs, summary


def test_writer_round_trip_through_the_library(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    path = tmp_path / "w.mcap"
    sent = []
    with McapJsonWriter(path, chunk_size=3000, metadata={"m": {"k": "v"}}) as w:
        for i in range(300):
            topic = ("/a", "/b", "/c")[i % 3]
            data = json.dumps({"x": float(rng.normal()), "i": i, "pad": "p" * int(rng.integers(0, 90))}).encode()
            t = int(i * 1000 + rng.integers(0, 500))
            if i % 2:
                w.write_encoded(topic, "roadstream.Speed", t, data)
            else:
                w.write_many([(topic, t, data)], {topic: "roadstream.Speed"})
            sent.append((topic, t, data))
    msgs, summary = _read_all(path)
    assert [(m[0], m[1], m[4]) for m in msgs] == sent  # file order kept
    assert all(m[1] == m[2] for m in msgs)  # publish_time = log_time
    for topic in ("/a", "/b", "/c"):  # per-channel sequences 0, 1, 2 ...
        assert [m[3] for m in msgs if m[0] == topic] == list(range(100))
    st = summary.statistics
    assert st.message_count == 300 and st.channel_count == 3 and st.schema_count == 1 and st.metadata_count == 1
    assert st.chunk_count == len(summary.chunk_indexes) > 5  # 3000-byte chunks
    assert st.message_start_time == min(t for _x, t, _d in sent) and st.message_end_time == max(t for _x, t, _d in sent)
    with open(path, "rb") as fh:  # the indexes serve time-ordered and windowed reads
        r = make_reader(fh, validate_crcs=True)
        ordered = [m.log_time for _s, _c, m in r.iter_messages(log_time_order=True)]
        window = [m.log_time for _s, _c, m in r.iter_messages(starting_at=100_000, ending_before=200_000)]
        meta = [(x.name, x.metadata) for x in r.iter_metadata()]
    assert ordered == sorted(t for _x, t, _d in sent)
    assert window == sorted(t for _x, t, _d in sent if 100_000 <= t < 200_000)
    assert meta == [("m", {"k": "v"})]


def test_packed_writes_the_same_file_as_per_message(tmp_path: Path) -> None:
    n = 2000
    t = np.arange(n, dtype=np.int64) * 10_000_000
    x = np.random.default_rng(1).normal(size=n)
    packed = interleave(["/p", "/q"], t, [json_objects(["x"], [float_field(x)]),
                                          json_objects(["y", "x"], [float_field(-x), float_field(x * 2)])])
    schemas = {"/p": "roadstream.Speed", "/q": "roadstream.Speed"}
    with McapJsonWriter(tmp_path / "a.mcap", chunk_size=10_000) as w:
        w.write_encoded("/p", "roadstream.Speed", 0, b'{"x":0.0}')
        assert w.write_packed(packed, schemas) == 2 * n
    with McapJsonWriter(tmp_path / "b.mcap", chunk_size=10_000) as w:
        w.write_encoded("/p", "roadstream.Speed", 0, b'{"x":0.0}')
        for topic_i, ti, payload in zip(packed.topic.tolist(), packed.t_ns.tolist(), packed.payloads(), strict=True):
            w.write_encoded(packed.topics[topic_i], "roadstream.Speed", ti, payload)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    msgs, summary = _read_all(tmp_path / "a.mcap")
    assert len(msgs) == 2 * n + 1 and summary.statistics.chunk_count > 10
    assert json.loads(msgs[1][4]) == {"x": x[0]} and json.loads(msgs[2][4]) == {"y": -x[0], "x": x[0] * 2}


def _estimate_batch(n: int, rng: np.random.Generator, drop: tuple[str, ...] = ()) -> Batch:
    def noisy(scale: float = 1.0) -> np.ndarray:
        v = rng.normal(size=n) * scale
        v[rng.random(n) < 0.05] = np.nan
        v[rng.random(n) < 0.02] = np.inf
        return v

    cols = {"distance": np.cumsum(rng.random(n)), "elevation": noisy(1e-2), "sigma": noisy(1e-3),
            "source": rng.integers(-1, 6, n).astype(float), "road_class": rng.integers(-1, 10, n).astype(float),
            "narx_elevation": noisy(), "narx_class": rng.integers(0, 5, n).astype(float),
            "pasckf_elevation": noisy(), "pasckf_sigma": noisy(), "eta": noisy(), "converged": rng.random(n),
            "gamma": noisy(), "sckf_elevation": noisy(), "sckf_sigma": noisy(), "smoother_elevation": noisy()}
    cols["source"][:3] = np.nan
    cols["road_class"][3] = np.nan
    cols["converged"][4] = np.nan
    return Batch(np.arange(n, dtype=np.int64) * 10_000_000 + 7, {k: v for k, v in cols.items() if k not in drop})


@pytest.mark.parametrize("drop", [(), ("sigma", "source", "road_class", "narx_class", "eta", "converged"),
                                  ("elevation", "distance", "sckf_elevation", "pasckf_sigma", "gamma")])
def test_encode_packed_equals_encode(drop: tuple[str, ...]) -> None:
    rng = np.random.default_rng(len(drop))
    b = _estimate_batch(500, rng, drop)
    p = encode_packed("estimate", b)
    assert p is not None
    rows = list(encode("estimate", b))
    assert [(p.topics[i], t, d)
            for i, t, d in zip(p.topic.tolist(), p.t_ns.tolist(), p.payloads(), strict=True)] == rows


def test_encode_packed_other_kinds() -> None:
    rng = np.random.default_rng(5)
    n = 300
    t = np.arange(n, dtype=np.int64)
    gq = rng.random(n) * 1e-5
    gq[::7] = np.nan
    cases = {"truth": Batch(t, {"elevation": rng.normal(size=n), "distance": np.arange(n) * 0.1, "gq_n0": gq,
                                "class_index": rng.integers(-2, 9, n).astype(float)}),
             "speed": Batch(t, {"speed": rng.random(n) * 30}),
             "suspension": Batch(t, {"acc_sprung": rng.normal(size=n), "acc_unsprung": rng.normal(size=n),
                                     "deflection": rng.normal(size=n)})}
    for kind, b in cases.items():
        p = encode_packed(kind, b)
        assert p is not None, kind
        got = [(p.topics[i], ti, d) for i, ti, d in zip(p.topic.tolist(), p.t_ns.tolist(), p.payloads(), strict=True)]
        assert got == list(encode(kind, b)), kind
    holes = Batch(t, {"acc_sprung": np.where(t % 5 == 0, np.nan, 1.0), "acc_unsprung": np.ones(n)})
    assert encode_packed("suspension", holes) is None  # per-row keys differ: encode() writes those
    assert encode_packed("gps", Batch(t, {"latitude": np.ones(n), "longitude": np.ones(n)})) is None


def test_scan_records_stops_at_a_cut_record() -> None:
    records, offsets = pack_messages(np.array([1, 2, 1], np.uint16), np.zeros(3, np.uint32),
                                     np.array([5, 6, 7], np.int64), [b"{}", b'{"a":1}', b"[1,2]"])
    assert offsets.tolist() == [0, 33, 71]
    whole = scan_records(records)
    assert whole.complete and len(whole) == 3 and whole.log_time.tolist() == [5, 6, 7]
    cut = scan_records(records[:-2])
    assert not cut.complete and len(cut) == 2


@pytest.fixture(scope="module")
def drive_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fast") / "drive.mcap"
    write_drive(simulate(get_scenario("P2"), seed=3, duration_s=20), path)
    return path


def _per_message(path: Path, **kw: object) -> SensorStreams:
    src = McapSource(path, **kw)  # type: ignore[arg-type]
    src._bulk_plan = lambda: None  # type: ignore[method-assign]
    return SensorStreams.concat(src.chunks())


def _same(a: SensorStreams, b: SensorStreams) -> None:
    for ch in ("suspension", "speed", "gps"):
        assert a.channel(ch).equals(b.channel(ch)), ch
    assert dict(a.counts) == dict(b.counts)


@pytest.mark.parametrize("chunk_size", [1, 97, 10_000])
def test_bulk_decode_equals_per_message(drive_file: Path, chunk_size: int) -> None:
    src = McapSource(drive_file, chunk_size=chunk_size, side_topics=("/truth/road",))
    chunks = list(src.chunks())
    assert src.fast_chunks > 0
    assert max(len(c) for c in chunks) <= chunk_size
    _same(SensorStreams.concat(chunks), _per_message(drive_file, chunk_size=chunk_size))
    t, rows = src.take_side("/truth/road")
    assert len(rows) == t.size == 2001 and set(rows[0]) == {"elevation", "distance", "road_class", "gq_n0"}


def test_bulk_decode_with_a_scaled_mapping(drive_file: Path) -> None:
    from roadstream.io.mcap_source import McapMapping

    m = McapMapping.from_dict({"acc_sprung": {"topic": "/vehicle/suspension", "field": "acc_sprung", "scale": 2.0,
                                              "offset": -1.0}, "altitude": None})
    bulk = McapSource(drive_file, m)
    _same(bulk.read(), _per_message(drive_file, mapping=m))
    assert bulk.fast_chunks > 0


def test_a_bad_value_falls_back_to_the_checked_path(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with McapJsonWriter(path, chunk_size=600) as w:
        for i in range(60):
            body = {"acc_sprung": 0.1 * i, "acc_unsprung": -0.1 * i}
            if i == 25:
                body["acc_sprung"] = None
            if i == 40:
                body["acc_unsprung"] = "x"
            w.write_encoded("/vehicle/suspension", "roadstream.Suspension", i * 10_000_000, json.dumps(body).encode())
    bulk = McapSource(path)
    s = bulk.read()
    assert 0 < bulk.fast_chunks < 10  # the clean chunks in bulk, the two bad ones message by message
    assert s.count(IssueKind.MISSING_VALUE) == 1 and s.count(IssueKind.MALFORMED_RECORD) == 1
    _same(s, _per_message(path))
    assert len(s.suspension) == 60 and np.isnan(s.suspension["acc_sprung"][25])
