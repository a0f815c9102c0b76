"""Per-stage cost of the live graph in one-sample batches, steady state (fast clock, no Zenoh).

config/live.yaml (or ``--config``) runs on the fast clock with ``batch.replay_samples`` = ``--batch``
(1: the live tick's one-sample batches), its zenoh_sink stages removed, the synthetic source cut to
``--duration`` s and the MCAP sink writing to ``--out``. Each stage's own counter (busy ns, samples) is
read when the source's stream passes ``--warm-s`` (numba's first-call loads, the first fits) and at the
end; the difference per sample is the steady-state cost. ``--profile FILE`` writes a cProfile of the
whole run (read it with pstats). ``--compare A B`` compares two MCAP files message by message
(topic, log time, payload bytes) and exits 1 on the first difference.

    .venv/bin/python tools/live_tick_profile.py --duration 120 --out /tmp/live.mcap
    .venv/bin/python tools/live_tick_profile.py --compare /tmp/before.mcap /tmp/after.mcap
"""

from __future__ import annotations

import argparse
import cProfile
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))  # appended: a PYTHONPATH copy of roadstream (a before/after run) wins


def _mutate(duration_s: float, batch: int, out: Path, recording: Path | None) -> Any:
    def mutate(data: dict) -> None:
        data["clock"] = "fast"
        data["batch"] = {**data.get("batch", {}), "replay_samples": batch}
        data.pop("zenoh", None)
        data["stages"] = [st for st in data["stages"] if st["plugin"] != "zenoh_sink"]
        for st in data["stages"]:
            if st["plugin"] == "synthetic":
                st["params"] = {**(st.get("params") or {}), "duration_s": duration_s}
            if st["plugin"] in ("recording", "mcap_source") and recording is not None:
                st["params"] = {**(st.get("params") or {}), "path": str(recording)}
            if st["plugin"] == "mcap_sink":
                st["params"] = {**(st.get("params") or {}), "path": str(out)}
    return mutate


def run(config: Path, duration_s: float, batch: int, warm_s: float, out: Path,
        recording: Path | None = None) -> dict[str, Any]:
    """{'stages': {sid: (samples, us per sample steady, us per sample whole run)}, 'wall_s', 'steady_wall_s',
    'steady_stream_s'} of one run of the graph."""
    from threadpoolctl import threadpool_limits

    import tools.benchlib as bl
    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    threadpool_limits(1, "blas")
    tmp = Path(tempfile.mkdtemp(prefix="rs-live-tick-"))
    graph = bl._graph_yaml(config, _mutate(duration_s, batch, out, recording), tmp / "graph.yaml")
    marks: dict[str, Any] = {}

    class MarkedRuntime(Runtime):
        def _release(self, sid: str, out_: dict) -> None:  # noqa: ANN001
            if "t0" not in marks:
                t = [int(b.t_ns[-1]) for b in out_.values() if len(b)]
                if t:
                    marks.setdefault("first_ns", min(t))
                    if max(t) - marks["first_ns"] >= warm_s * 1e9:
                        marks["t0"] = time.perf_counter()
                        marks["stream0"] = max(t)
                        marks["counters"] = {s: (st.counters.busy_ns, max(st.counters.samples_in,
                                                                          st.counters.samples_out))
                                             for s, st in self.stages.items()}
            super()._release(sid, out_)

    rt = MarkedRuntime(compile_graph(load_graph(graph)))
    rt.open()
    t0 = time.perf_counter()
    summary = rt.run()
    t1 = time.perf_counter()
    if not summary.ok:
        raise RuntimeError(f"graph run failed: {summary.errors}")
    res: dict[str, Any] = {"wall_s": t1 - t0, "stages": {}}
    last_ns = None
    for sid, st in rt.stages.items():
        c = st.counters
        n = max(c.samples_in, c.samples_out)
        b0, n0 = marks.get("counters", {}).get(sid, (0, 0))
        steady = (c.busy_ns - b0) / 1e3 / (n - n0) if n > n0 else float("nan")
        res["stages"][sid] = (n, steady, c.busy_ns / 1e3 / n if n else float("nan"))
    if "t0" in marks:
        res["steady_wall_s"] = t1 - marks["t0"]
        last_ns = summary.stream_s
    res["steady_stream_s"] = None if last_ns is None else max(0.0, summary.stream_s - warm_s)
    return res


def compare(a: Path, b: Path) -> int:
    """0 when the two MCAP files hold the same messages (topic, log time, payload bytes) in the same order."""
    from mcap.reader import make_reader

    def messages(p: Path) -> Any:
        with open(p, "rb") as fh:
            for _schema, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
                yield ch.topic, msg.log_time, bytes(msg.data)

    n = 0
    topics: dict[str, int] = {}
    ia, ib = messages(a), messages(b)
    while True:
        ma, mb = next(ia, None), next(ib, None)
        if ma is None and mb is None:
            break
        if ma != mb:
            print(f"differ at message {n}: {a}: {ma and ma[:2]} vs {b}: {mb and mb[:2]}")
            if ma is not None and mb is not None:
                print(f"  {ma[2][:300]!r}\n  {mb[2][:300]!r}")
            return 1
        topics[ma[0]] = topics.get(ma[0], 0) + 1  # type: ignore[index]
        n += 1
    print(f"identical: {n} messages; " + ", ".join(f"{k} {v}" for k, v in sorted(topics.items())))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=REPO / "config" / "live.yaml")
    ap.add_argument("--duration", type=float, default=120.0, help="synthetic stream, s (default 120)")
    ap.add_argument("--batch", type=int, default=1, help="batch.replay_samples (default 1: the live tick)")
    ap.add_argument("--warm-s", type=float, default=10.0, help="stream s left out of the steady figure")
    ap.add_argument("--out", type=Path, default=None, help="the MCAP sink's file (default: a temporary one)")
    ap.add_argument("--recording", type=Path, default=None, help="replay graphs: the recording to read")
    ap.add_argument("--profile", type=Path, default=None, help="write a cProfile of the run here")
    ap.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"), help="compare two MCAP files, then exit")
    a = ap.parse_args(argv)
    if a.compare:
        return compare(*a.compare)
    out = a.out.resolve() if a.out is not None else Path(tempfile.mkdtemp(prefix="rs-live-tick-")) / "out.mcap"
    recording = None if a.recording is None else a.recording.resolve()  # the graph's own folder is elsewhere
    prof = cProfile.Profile() if a.profile else None
    if prof is not None:
        prof.enable()
    res = run(a.config, a.duration, a.batch, a.warm_s, out, recording)
    if prof is not None:
        prof.disable()
        prof.dump_stats(str(a.profile))
    print(f"{a.config.name}: {a.duration:g} s stream, batches of {a.batch}, wall {res['wall_s']:.2f} s"
          + (f", steady part (after {a.warm_s:g} s of stream) {res['steady_wall_s']:.2f} s wall"
             if "steady_wall_s" in res else ""))
    if res.get("steady_stream_s"):
        print(f"steady wall per 10 ms of stream: {res['steady_wall_s'] * 1e3 / (res['steady_stream_s'] * 100):.3f} ms")
    print(f"{'stage':<12} {'samples':>9} {'us/sample steady':>17} {'us/sample all':>14}")
    for sid, (n, steady, whole) in res["stages"].items():
        print(f"{sid:<12} {n:>9} {steady:>17.1f} {whole:>14.1f}")
    print(f"out: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
