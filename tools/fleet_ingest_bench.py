"""End-to-end fleet ingest benchmark: N vehicles at 100 Hz over Zenoh -> FleetIngestService (one core) -> estimates.

Three processes on loopback Zenoh:

* publisher (pinned to the last CPU): emulates N vehicles; each publishes one link frame of 10
  grid rows (100 ms at 100 Hz) every 100 ms, paced in real time, on
  roadstream/@v1/vehicle/<id>/link/main; the frames are pre-encoded from K simulated drives (P2),
  so the publisher is cheap;
* ingest (pinned to CPU 0): FleetIngestService, tick 100 ms, publishes the estimate frames;
* this process (last CPU): subscribes to roadstream/@v1/vehicle/*/estimate/fleet, measures the
  latency from a frame's scheduled publish time to the estimate frame it completed.

Reported per N: vehicle-steps/s achieved (estimate rows received during the stream / stream
time) vs offered (N x 100), whether it keeps up (backlog bounded, every row out within 1 s of
the end), p50/p99 latency, and the ingest process's CPU time per vehicle-step split into
receive (taking samples off Zenoh), decode (cached-layout headers, sequence numbers), collect
(input tables), kernels (narx, road_class, pasckf, arbiter, assemble) and encode+publish, plus
its whole CPU time (incl. Zenoh's threads; per thread name in the JSON). Also the kernel-only
rate (FleetEstimator.step without Zenoh) for the same N in this run. ``--md PATH`` writes the
table as markdown with the machine, the exact command and the date (docs/FLEET_INGEST.md).

    .venv/bin/python tools/fleet_ingest_bench.py [--quick] [--n 10 100 1000] [--json out.json] \
        [--md docs/FLEET_INGEST.md]

``--shard I/N``: the ingest runs ``--shard I/N`` while the publisher still sends ALL N vehicles, as
one of N shards sees them (docs/FLEET_INGEST.md, "Sharding"): offered, achieved and the CPU per
vehicle-step are then the shard's own vehicles', and ``foreign_frames`` counts the others' frames it
dropped by their key. ``--md`` keeps a hand-written "## Sharding" section of the file it rewrites.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import threading
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from roadstream.io.zenoh_session import free_loopback_port as free_port

ROWS = 10  # rows per frame: 100 ms of 100 Hz




def _pin(cpu: int) -> None:
    try:
        os.sched_setaffinity(0, {cpu % os.cpu_count()})
    except (AttributeError, OSError):
        pass


def drives(k: int, dur: float) -> list:
    from roadstream.core.batch import Batch
    from roadstream.scenarios import get_scenario, simulate

    out = []
    for s in range(k):
        d = simulate(get_scenario("P2"), seed=s + 1, duration_s=dur)
        n = d.t_ns.size
        out.append(Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"],
                                  "acc_unsprung": d.suspension["acc_unsprung"],
                                  "speed": d.truth["speed"], "distance": d.truth["distance"],
                                  "latitude": d.gps["latitude"][0] + 0 * d.truth["speed"],
                                  "longitude": d.gps["longitude"][0] + 0 * d.truth["speed"], "gap": [0.0] * n}))
    return out


def _threads_cpu() -> dict[str, float]:
    """CPU seconds (user + system) of this process's threads, summed by thread name (Linux /proc)."""
    out: dict[str, float] = {}
    tck = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/stat") as f:
                st = f.read()
            name = st[st.index("(") + 1:st.rindex(")")]
            fields = st[st.rindex(")") + 2:].split()
            base = name.rstrip("0123456789-_")
            out[base or name] = out.get(base or name, 0.0) + (int(fields[11]) + int(fields[12])) / tck
    except (OSError, ValueError, IndexError):
        pass
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def ingest_proc(ep: str, q: mp.Queue, stop: mp.Event, handler: str = "fifo", publish: str = "session",
                shard: str | None = None) -> None:
    _pin(0)
    from roadstream.core.graph import ZenohSettings
    from roadstream.fleet.ingest import FleetIngestService
    from roadstream.fleet.ingest.shard import ShardSpec
    from roadstream.io.zenoh_session import open_session

    s = open_session(ZenohSettings(mode="peer", listen=(ep,)))
    svc = FleetIngestService(s, link="main", tick_s=0.1, handler=handler, publish=publish,
                             shard=ShardSpec.parse(shard) if shard else None).start()
    c_ready = time.process_time()
    q.put(("ready", None))
    stop.wait()
    c0 = time.process_time() - c_ready
    threads = _threads_cpu()  # before stop(): the tick thread still runs (Python threads are all 'python')
    svc.stop()
    rep = svc.report()
    rep["cpu_s"] = c0
    rep["threads_cpu_s"] = threads
    q.put(("report", rep))
    s.close()


def publisher_proc(ep: str, n: int, dur: float, q: mp.Queue) -> None:
    _pin(os.cpu_count() - 1)
    import zenoh

    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_codec import encode_frame
    from roadstream.io.zenoh_session import open_session

    k = min(n, 10)
    ds = drives(k, dur + 1.0)
    n_frames = int(round(dur / 0.1))
    frames = [[encode_frame(f, {"estimate": d.slice(f * ROWS, (f + 1) * ROWS)}) for f in range(n_frames)] for d in ds]
    eos = encode_frame(n_frames, {}, eos=True)
    s = open_session(ZenohSettings(mode="peer", connect=(ep,)))
    pubs = [s.declare_publisher(f"roadstream/@v1/vehicle/v{i:04d}/link/main",
                                congestion_control=zenoh.CongestionControl.BLOCK,
                                reliability=zenoh.Reliability.RELIABLE) for i in range(n)]
    t_end = time.monotonic() + 10
    while not pubs[-1].matching_status.matching and time.monotonic() < t_end:
        time.sleep(0.01)
    time.sleep(0.5)
    t0 = time.time() + 0.2
    q.put(("t0", t0))
    lateness = []
    for f in range(n_frames):
        target = t0 + f * 0.1
        now = time.time()
        if now < target:
            time.sleep(target - now)
        lateness.append(time.time() - target)
        for i, p in enumerate(pubs):
            p.put(frames[i % k][f])
        lateness[-1] = (lateness[-1], time.time() - target)
    for p in pubs:
        p.put(eos)
    q.put(("done", {"frames": n_frames, "start_late_max_s": max(a for a, _ in lateness),
                    "round_end_late_p99_s": sorted(b for _, b in lateness)[int(0.99 * (len(lateness) - 1))],
                    "round_end_late_max_s": max(b for _, b in lateness)}))
    time.sleep(1.0)
    s.close()


def kernel_only(n: int, ticks: int = 60) -> float:
    """vehicle-steps/s of FleetEstimator.step alone (10 rows per vehicle per step) after a 12 s warm-up (fits on)."""
    from roadstream.fleet.ingest import FleetEstimator

    k = min(n, 10)
    ds = drives(k, 12.0 + ticks * 0.1 + 1)
    est = FleetEstimator(capacity=n)
    warm = 120  # 12 s: past the road-class window, so fits run
    for f in range(warm):
        est.step({f"v{i}": ds[i % k].slice(f * ROWS, (f + 1) * ROWS) for i in range(n)})
    inputs = [{f"v{i}": ds[i % k].slice(f * ROWS, (f + 1) * ROWS) for i in range(n)} for f in range(warm, warm + ticks)]
    t0 = time.perf_counter()
    for x in inputs:
        est.step(x)
    return n * ROWS * ticks / (time.perf_counter() - t0)


def run_one(n: int, dur: float, handler: str = "fifo", publish: str = "session",
            shard: str | None = None) -> dict:
    import numpy as np

    from roadstream.core.graph import ZenohSettings
    from roadstream.fleet.ingest.shard import ShardSpec
    from roadstream.io.zenoh_session import open_session

    ctx = mp.get_context("spawn")
    ep = f"tcp/127.0.0.1:{free_port()}"
    q_i, q_p = ctx.Queue(), ctx.Queue()
    stop = ctx.Event()
    ing = ctx.Process(target=ingest_proc, args=(ep, q_i, stop, handler, publish, shard), daemon=True)
    ing.start()
    assert q_i.get(timeout=60)[0] == "ready"
    _pin(os.cpu_count() - 1)
    sub_s = open_session(ZenohSettings(mode="peer", connect=(ep,)))
    recs: list[tuple[float, int, int]] = []  # (recv wall, last row t_ns, rows)
    lock = threading.Lock()

    from roadstream.io.frame_fast import FrameDecoder

    dec = FrameDecoder()  # the measuring side must stay cheap: it shares a CPU with the publisher

    def on(sample) -> None:
        now = time.time()
        _, lay, data = dec.layout(sample.payload.to_bytes())
        p = lay.port("estimate")
        if p is not None and p.rows:
            last = int.from_bytes(data[p.t_off + 8 * (p.rows - 1):p.t_off + 8 * p.rows], "little", signed=True)
            with lock:
                recs.append((now, last, p.rows))

    sub = sub_s.declare_subscriber("roadstream/@v1/vehicle/*/estimate/fleet", on)
    pub = ctx.Process(target=publisher_proc, args=(ep, n, dur, q_p), daemon=True)
    pub.start()
    kind, t0 = q_p.get(timeout=120)
    assert kind == "t0"
    kind, pinfo = q_p.get(timeout=dur + 120)
    time.sleep(1.0)  # drain
    stop.set()
    kind, rep = q_i.get(timeout=60)
    ing.join(10)
    pub.join(10)
    sub.undeclare()
    sub_s.close()
    r = np.array(recs, dtype=float) if recs else np.zeros((0, 3))
    t_stream_end = t0 + dur
    in_time = r[r[:, 0] <= t_stream_end + 0.3] if r.size else r
    achieved = float(in_time[:, 2].sum()) / dur if r.size else 0.0
    # latency: the estimate's last row q was completed by the frame that carried row q + 2
    q_row = np.round(r[:, 1] / 1e7).astype(np.int64) if r.size else np.zeros(0, np.int64)
    frame = (q_row + 2) // ROWS
    ok = frame < pinfo["frames"]
    lat = r[ok, 0] - (t0 + frame[ok] * 0.1)
    st, tm = rep["stats"], rep["timers"]
    steps = max(1, st["samples_out"])
    own = n if not shard else sum(ShardSpec.parse(shard).owns(f"v{i:04d}") for i in range(n))
    offered = own * 100.0
    total_rows = own * pinfo["frames"] * ROWS
    keeps = (st["samples_out"] == total_rows and achieved >= 0.97 * offered and st["max_backlog"] <= 3 * own
             and (float(np.percentile(lat, 99)) < 1.0 if lat.size else False))
    return {
        "n": n, "duration_s": dur, "offered": offered, "achieved": achieved, "keeps_up": bool(keeps),
        "rows_out": st["samples_out"], "rows_expected": total_rows, "max_backlog_frames": st["max_backlog"],
        "late_ticks": st["late_ticks"], "errors": st["errors"], "lost": st["lost"],
        "lat_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
        "lat_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else None,
        "tick_p50_ms": rep["tick_p50_s"] * 1e3, "tick_p99_ms": rep["tick_p99_s"] * 1e3,
        "handler": handler, "publish": publish, "shard": shard, "own_vehicles": own,
        "frames_decoded": st["frames"], "foreign_frames": st.get("foreign_frames", 0),
        "us_per_step": {k: tm.get(k, 0.0) / steps * 1e6 for k in ("receive", "decode", "collect", "kernels",
                                                                 "encode_publish", "narx",
                                                           "road_class", "pasckf", "arbiter", "assemble")},
        "cpu_us_per_step": rep["cpu_s"] / steps * 1e6,
        "threads_us_per_step": {k: v / steps * 1e6 for k, v in rep.get("threads_cpu_s", {}).items() if v > 0},
        "fits": rep["fits"], "publisher": pinfo,
    }


def _machine() -> str:
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numpy as np
    import zenoh

    zv = getattr(zenoh, "__version__", None)
    if zv is None:
        try:
            from importlib.metadata import version

            zv = version("eclipse-zenoh")
        except Exception:  # noqa: BLE001
            zv = "?"
    return (f"{cpu}, {os.cpu_count()} CPUs ({platform.system()} {platform.release()}); Python "
            f"{platform.python_version()}, numpy {np.__version__}, zenoh {zv}")


def markdown(rows: list[dict], command: str, baseline: list[dict] | None = None) -> str:
    """The benchmark's table as markdown: the machine, the exact command and the date on top."""
    import datetime

    def f(v, fmt="{:.1f}") -> str:
        return "-" if v is None else fmt.format(v)

    setup = ("- setup: one publisher process emulating N vehicles (10 frames/s each of 10 rows at 100 Hz) on "
             "loopback Zenoh (tcp/127.0.0.1); FleetIngestService pinned to CPU 0, tick 100 ms; the measuring "
             "subscriber and the publisher share the last CPU.")
    head = ("| N | offered steps/s | achieved steps/s | keeps up | latency p50 ms | latency p99 ms | tick p99 ms (CPU) "
            "| receive | decode | collect | kernels | encode+publish | CPU us/step (process) | kernel-only steps/s "
            "| backlog (frames) |")
    out = ["# Fleet ingest benchmark", "",
           "Generated by `tools/fleet_ingest_bench.py --md` (do not edit by hand).", "",
           f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
           f"- machine: {_machine()}",
           f"- command: `{command}`",
           setup, "", head,
           "|---:|---:|---:|:---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        u = r["us_per_step"]
        out.append(f"| {r['n']} | {r['offered']:.0f} | {r['achieved']:.0f} | {'yes' if r['keeps_up'] else 'no'} "
                   f"| {f(r['lat_p50_ms'])} | {f(r['lat_p99_ms'])} | {f(r['tick_p99_ms'])} "
                   f"| {u['receive']:.2f} | {u['decode']:.2f} | {u['collect']:.2f} | {u['kernels']:.2f} "
                   f"| {u['encode_publish']:.2f} | {r['cpu_us_per_step']:.2f} | {r['kernel_only']:.0f} "
                   f"| {r['max_backlog_frames']} |")
    notes = ("CPU columns are CPU microseconds of the ingest process per vehicle-step (estimate row): receive "
             "(taking samples off Zenoh), decode (cached-layout header parse, sequence numbers), collect (input "
             "tables), kernels (NARX, road class, PASCKF, arbiter, assembly), encode+publish; 'process' is the "
             "whole process's CPU time incl. Zenoh's own threads. Latency runs from a frame's scheduled publish "
             "time to the estimate frame it completed; with a 100 ms tick it includes up to one tick of waiting "
             "(the phase between the publisher's rounds and the ticks is arbitrary).")
    by_thread = ("Process CPU by thread name since the process started, so with imports and warm-up (us per "
                 "vehicle-step; 'python': the Python threads, i.e. the tick "
                 "thread and the idle main thread; rx/tx/net/acc: Zenoh's runtime):")
    out += ["", notes, "", by_thread, ""]
    for r in rows:
        th = ", ".join(f"{k} {v:.2f}" for k, v in r.get("threads_us_per_step", {}).items())
        out.append(f"- N={r['n']}: {th or '-'}")
    if baseline:
        out += ["", "Baseline (the `--baseline` JSON, an earlier run of this tool):", "",
                "| N | offered | achieved | keeps up | latency p50 ms | latency p99 ms | CPU us/step (process) |",
                "|---:|---:|---:|:---:|---:|---:|---:|"]
        for r in baseline:
            out.append(f"| {r['n']} | {r['offered']:.0f} | {r['achieved']:.0f} | {'yes' if r['keeps_up'] else 'no'} "
                       f"| {f(r['lat_p50_ms'])} | {f(r['lat_p99_ms'])} | {r['cpu_us_per_step']:.2f} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--duration", type=float, default=20.0, help="stream seconds per N (quick: 4, 12 for N >= 1000)")
    ap.add_argument("--quick", action="store_true", help="short streams, under 60 s in all")
    ap.add_argument("--handler", choices=("fifo", "callback"), default="fifo",
                    help="the ingest's Zenoh subscriber: FIFO channel drained by the tick (default) or a callback")
    ap.add_argument("--publish", choices=("session", "publisher"), default="session",
                    help="the ingest's output: session.put per frame (default) or one declared publisher per vehicle")
    ap.add_argument("--shard", default=None, metavar="I/N",
                    help="the ingest runs this shard (the publisher sends all vehicles, as N shards see "
                         "them)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--md", default=None, metavar="PATH",
                    help="write the table as markdown here (with the machine, the command and the date)")
    ap.add_argument("--baseline", default=None, metavar="JSON", help="an earlier --json to show under the table")
    a = ap.parse_args(argv)
    command = " ".join([".venv/bin/python", "tools/fleet_ingest_bench.py", *(sys.argv[1:] if argv is None else argv)])
    rows = []
    for n in a.n:
        dur = (12.0 if n >= 1000 else 4.0) if a.quick else a.duration
        res = run_one(n, dur, a.handler, a.publish, a.shard)
        res["kernel_only"] = kernel_only(n, ticks=20 if a.quick else 60)
        rows.append(res)
        u = res["us_per_step"]
        print(f"N={n:5d} offered {res['offered']:9.0f} achieved {res['achieved']:9.0f} steps/s "
              f"keeps_up={res['keeps_up']!s:5} lat p50 {res['lat_p50_ms'] or float('nan'):7.1f} ms "
              f"p99 {res['lat_p99_ms'] or float('nan'):7.1f} ms | us/step recv {u['receive']:.2f} decode "
              f"{u['decode']:.2f} collect {u['collect']:.2f} "
              f"kernels {u['kernels']:.2f} (narx {u['narx']:.2f} class {u['road_class']:.2f} pasckf {u['pasckf']:.2f} "
              f"arb {u['arbiter']:.2f} asm {u['assemble']:.2f}) enc+pub {u['encode_publish']:.2f} "
              f"cpu {res['cpu_us_per_step']:.2f} | kernel-only {res['kernel_only']:.0f} "
              f"steps/s | backlog {res['max_backlog_frames']} late ticks {res['late_ticks']}"
              + (f" | shard {a.shard}: {res['own_vehicles']} own vehicles, frames decoded "
                 f"{res['frames_decoded']}, foreign frames dropped {res['foreign_frames']}"
                 if a.shard else ""),
              flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    if a.md:
        base = None
        if a.baseline:
            with open(a.baseline) as f:
                base = json.load(f)
        keep = ""
        if os.path.exists(a.md):  # a hand-written "## Sharding" section (and what follows it) is kept
            with open(a.md) as f:
                old = f.read()
            if "\n## Sharding" in old:
                keep = "\n" + old[old.index("\n## Sharding") + 1:]
        with open(a.md, "w") as f:
            f.write(markdown(rows, command, base) + keep)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
