"""A whole graph gives the same estimates and segments, byte for byte, however its input is chunked (issue 13 item 5).

config/replay.yaml on a simulated P1 drive (40 s, ``roadstream simulate --scenario P1 --duration 40``):

* written with different MCAP chunk sizes (1 MiB, 256 bytes, one message per chunk) and replayed;
* fed in random batches: the drive's messages in log-time order, cut at random points (hypothesis).

/estimate/road, /estimate/narx, /estimate/pasckf and /segments must be equal payload for payload,
log_time for log_time. The finding: with one message per chunk every segment position was null, with
256-byte chunks the first latitude differed (the resampler emitted grid points before the first GPS
fix had arrived, then dropped the fixes as late: roadstream/stages/resampler.py, see docs/RELIABILITY.md).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, Phase, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from roadstream.core.batch import Batch  # noqa: E402
from roadstream.core.graph import compile_graph, load_graph  # noqa: E402
from roadstream.core.runtime import Runtime  # noqa: E402
from roadstream.core.stage import Stage  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
REPLAY = REPO / "config" / "replay.yaml"
COMPARED = ("/estimate/road", "/estimate/narx", "/estimate/pasckf", "/segments")
CLASS_LETTERS = "ABCDEFGH"


def payloads(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Every message of ``path`` by topic: (log_time, payload), read by the mcap library (with its summary)."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((msg.log_time, bytes(msg.data)))
    return out


def first_difference(a: dict, b: dict, topics: tuple[str, ...] = COMPARED) -> str | None:
    for t in topics:
        x, y = a.get(t, []), b.get(t, [])
        if len(x) != len(y):
            return f"{t}: {len(x)} vs {len(y)} messages"
        for i, (p, q) in enumerate(zip(x, y, strict=True)):
            if p != q:
                return f"{t}[{i}]: {p!r:.300} vs {q!r:.300}"
    return None


@pytest.fixture(scope="module")
def drive():
    from roadstream.scenarios import get_scenario, simulate

    return simulate(get_scenario("P1"), seed=0, duration_s=40.0)


def write(drive: Any, path: Path, chunk_size: int) -> Path:
    from roadstream.io.drive_mcap import drive_metadata, write_drive_to
    from roadstream.io.mcap_io import McapJsonWriter

    with McapJsonWriter(path, chunk_size=chunk_size, metadata={"roadstream.simulation": drive_metadata(drive)}) as w:
        write_drive_to(w, drive)
    return path


def replay_spec(out: Path, source: dict[str, Any] | None = None, src_path: Path | None = None):
    spec = load_graph(REPLAY, fast=True)
    stages = []
    for s in spec.stages:
        if s.plugin == "recording":
            s = replace(s, plugin=source["plugin"], params=source["params"]) if source else \
                replace(s, params={**s.params, "path": str(src_path)})
        elif s.plugin == "mcap_sink":
            s = replace(s, params={**s.params, "path": str(out)})
        stages.append(s)
    return replace(spec, stages=tuple(stages))


def run(spec: Any, preloaded: Mapping[str, type] | None = None) -> None:
    rt = Runtime(compile_graph(spec, preloaded=preloaded), warmup=False, status_stream=io.StringIO())
    s = rt.run()
    assert s.ok, s.format()


@pytest.fixture(scope="module")
def reference(drive, tmp_path_factory):
    d = tmp_path_factory.mktemp("det")
    src = write(drive, d / "in_1MiB.mcap", 1 << 20)
    run(replay_spec(d / "out_1MiB.mcap", src_path=src))
    ref = payloads(d / "out_1MiB.mcap")
    assert len(ref["/segments"]) == 4 and len(ref["/estimate/road"]) == 4001
    return ref


CHUNKED: dict[int, dict] = {}

def chunked(drive: Any, tmp: Path, chunk_size: int) -> dict:
    """The replay of the drive written with ``chunk_size`` (once per module)."""
    if chunk_size not in CHUNKED:
        src = write(drive, tmp / f"in_{chunk_size}.mcap", chunk_size)
        run(replay_spec(tmp / f"out_{chunk_size}.mcap", src_path=src))
        CHUNKED[chunk_size] = payloads(tmp / f"out_{chunk_size}.mcap")
    return CHUNKED[chunk_size]


@pytest.mark.parametrize("chunk_size", [256, 1])
def test_mcap_chunk_size_does_not_change_the_output(drive, reference, tmp_path_factory, chunk_size):
    got = chunked(drive, tmp_path_factory.mktemp("chunked"), chunk_size)
    assert first_difference(reference, got) is None
    # positions are there: the finding was null positions with one message per chunk
    assert b'"start":{"latitude":null' not in got["/segments"][0][1]


# ---- random batches -----------------------------------------------------------------------------
SPLITS: dict[str, tuple[Any, list[int]]] = {}


@dataclass(frozen=True)
class SplitParams:
    key: str = field(default="", metadata={"doc": "which prepared drive and cut points (test registry)"})


class SplitSource(Stage):
    """The drive's messages merged in log-time order (suspension, truth, speed, gps at equal times, as the
    MCAP writer interleaves them), emitted in batches cut at the given message indexes."""

    Params = SplitParams
    inputs: Mapping[str, str] = {}
    outputs = {"suspension": "suspension", "speed": "speed", "gps": "gps", "truth": "truth"}

    def _init(self, state: Any) -> None:
        drive, cuts = SPLITS[self.params.key]
        streams = {
            "suspension": (drive.t_ns, {k: drive.suspension[k] for k in ("acc_sprung", "acc_unsprung", "deflection")}),
            "truth": (drive.t_ns, {"elevation": drive.truth["elevation"], "distance": drive.truth["distance"],
                                   "gq_n0": drive.truth["gq_n0"],
                                   "class_index": np.array([float(CLASS_LETTERS.index(c)) if c in CLASS_LETTERS
                                                            else np.nan for c in drive.truth["road_class"]])}),
            "speed": (drive.speed_t_ns, {"speed": drive.speed}),
            "gps": (drive.gps_t_ns, dict(drive.gps)),
        }
        order = {"suspension": 0, "truth": 1, "speed": 2, "gps": 3}
        ev_t = np.concatenate([t for t, _ in streams.values()])
        ev_port = np.concatenate([np.full(t.size, order[p]) for p, (t, _) in streams.items()])
        ev_i = np.concatenate([np.arange(t.size) for t, _ in streams.values()])
        o = np.lexsort((ev_port, ev_t))
        self.ev_port, self.ev_i = ev_port[o], ev_i[o]
        self.streams = streams
        self.names = list(order)
        n = o.size
        self.edges = [0, *sorted({c for c in cuts if 0 < c < n}), n]
        self.k = 0 if state is None else int(state)

    def _poll(self) -> dict[str, Batch] | None:
        if self.k >= len(self.edges) - 1:
            return None
        a, b = self.edges[self.k], self.edges[self.k + 1]
        self.k += 1
        out = {}
        for j, port in enumerate(self.names):
            idx = self.ev_i[a:b][self.ev_port[a:b] == j]
            t, cols = self.streams[port]
            out[port] = Batch(t[idx], {c: v[idx] for c, v in cols.items()})
        return out

    def _snapshot(self) -> int:
        return self.k


def run_split(drive: Any, cuts: list[int], out: Path) -> dict:
    key = f"{out}"
    SPLITS[key] = (drive, cuts)
    try:
        run(replay_spec(out, source={"plugin": "test_split_source", "params": {"key": key}}),
            preloaded={"test_split_source": SplitSource})
    finally:
        SPLITS.pop(key, None)
    return payloads(out)


def test_one_batch_equals_the_mcap_replay(drive, reference, tmp_path):
    """The split source itself is faithful: without cuts it gives the MCAP replay's output."""
    assert first_difference(reference, run_split(drive, [], tmp_path / "one.mcap")) is None


@settings(max_examples=6, deadline=None, database=None, phases=[Phase.explicit, Phase.generate],  # no shrinking:
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])  # a run is seconds
@given(st.lists(st.floats(min_value=0.0, max_value=1.0), min_size=1, max_size=40),
       st.integers(min_value=0, max_value=3))
@example(where=[0.0], fine=1)  # one message per batch at the start: the GPS fix at t=0 after its grid point
def test_random_batches_do_not_change_the_output(drive, reference, tmp_path, where, fine):
    """Cut anywhere; ``fine`` adds a run of one-message batches after the first cut (the per-message case)."""
    n = drive.t_ns.size * 2 + drive.speed_t_ns.size + drive.gps_t_ns.size
    cuts = [int(w * n) for w in where]
    if fine:
        cuts += list(range(cuts[0], min(n, cuts[0] + 50 * fine)))
    got = run_split(drive, cuts, tmp_path / f"split_{abs(hash(tuple(cuts)))}.mcap")
    assert first_difference(reference, got) is None


def test_vehicle_identified_does_not_depend_on_batches(drive, reference, tmp_path_factory):
    got = chunked(drive, tmp_path_factory.mktemp("chunked"), 256)
    assert len(reference.get("/vehicle/identified", [])) == 1
    assert first_difference(reference, got, ("/vehicle/identified",)) is None
