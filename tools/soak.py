"""Soak: the live graph and a 20-vehicle fleet for N minutes in fast mode; memory, queues and counts checked.

    .venv/bin/python tools/soak.py                      # 30 minutes, report out/soak.json
    .venv/bin/python tools/soak.py --minutes 1          # the short version (make soak)

Two workers run side by side, each in its own process:

* ``live``: config/live.yaml with the fast clock; its synthetic vehicle replaced by an endless one (a
  simulated drive of ``--loop-s`` seconds, P2, emitted again and again with the time running on), the
  Zenoh session on a free loopback port, the MCAP sink writing to /dev/null (``--keep-mcap DIR`` keeps
  the file). It stops after N minutes (``Runtime.stop``: drain, flush, close) and reports its counts.
* ``fleet``: the fleet demo's aggregator (FleetService + MapStore, in a temporary folder) and rounds of
  ``--vehicles`` cars (roadstream/fleet/demo.py's graphs, real estimators, a new noise seed each round so
  every pass is new), each car's graph run in turn over Zenoh, until N minutes have passed.

The parent samples each worker's resident memory (``/proc/PID/status`` VmRSS) every ``--sample-s`` seconds
and its status lines (queue depths, counts). Checks, per worker:

* memory flat: after the warm-up (``--warmup-s``, default min(max(30 s, 20 %), 50 %) of the run) the RSS
  floor (the least of the last fifth of the samples minus the least of the first fifth) rises at most
  ``--max-growth-mb``; the medians' difference and the slope of a fitted line are reported too;
* queues bounded: no queue deeper than its size, and the deepest queue of the last third of the run no
  deeper than the first third's + 1;
* counts: live -- every grid sample the resampler emitted reached the NARX, the PASCKF, the arbiter, the
  Zenoh sink and the segments stage, the MCAP sink got every input, estimate and segment, no drop, no loss,
  no error; fleet -- every segment a car published was handled by the aggregator and counted (fused,
  duplicate or rejected), rejections only of segments the car itself flagged (short, low speed, gap).

The JSON report (``--out``, default out/soak.json) holds the samples, the figures and the checks; the exit
code is 0 when every check passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from roadstream.core.batch import Batch  # noqa: E402
from roadstream.core.stage import Stage  # noqa: E402

NS = 1_000_000_000
EXPECTED_REJECTIONS = ("flagged",)  # segments the car itself flagged (short, low speed, gap): refused by design


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size of a process, MB (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def emit(obj: Mapping[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj, default=float) + "\n")
    sys.stdout.flush()


# ---- the endless vehicle ------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopParams:
    scenario: str = field(default="P2", metadata={"doc": "scenario of the drive that is repeated"})
    seed: int = field(default=1, metadata={"doc": "its seed"})
    loop_s: float = field(default=600.0, metadata={"unit": "s", "doc": "length of the repeated drive", "min": 1.0})


class LoopSource(Stage):
    """The synthetic vehicle's ports, endless: one simulated drive emitted again and again, time running on."""

    Params = LoopParams
    inputs: Mapping[str, str] = {}
    outputs = {"suspension": "suspension", "speed": "speed", "gps": "gps", "truth": "truth"}

    def _init(self, state: Any) -> None:
        from roadstream.scenarios import get_scenario, simulate
        from roadstream.stages.synthetic import class_index

        p = self.params
        vehicle = self.context.vehicle_params() if self.context.vehicle_params_path is not None else None
        d = simulate(get_scenario(p.scenario), seed=p.seed, duration_s=p.loop_s, vehicle=vehicle)
        self.streams = {
            "suspension": (d.t_ns, dict(d.suspension)),
            "speed": (d.speed_t_ns, {"speed": d.speed}),
            "gps": (d.gps_t_ns, dict(d.gps)),
            "truth": (d.t_ns, {"elevation": d.truth["elevation"], "distance": d.truth["distance"],
                               "gq_n0": d.truth["gq_n0"], "class_index": class_index(d.truth["road_class"])}),
        }
        self.period = int(d.t_ns[-1]) + 10_000_000  # one loop, ns
        self.t_next = 0 if state is None else int(state)

    def _poll(self) -> dict[str, Batch]:
        span = 10_000_000 * max(1, self.context.batch_samples(100.0))
        t0, t1 = self.t_next, self.t_next + span
        out: dict[str, list[Batch]] = {p: [] for p in self.streams}
        k0, k1 = t0 // self.period, (t1 - 1) // self.period
        for k in range(int(k0), int(k1) + 1):
            off = k * self.period
            lo, hi = max(t0, off) - off, min(t1, off + self.period) - off
            for port, (t, cols) in self.streams.items():
                i0, i1 = np.searchsorted(t, [lo, hi])
                out[port].append(Batch(t[i0:i1] + off, {c: v[i0:i1] for c, v in cols.items()}))
        self.t_next = t1
        return {p: (b[0] if len(b) == 1 else Batch.concat(b)) for p, b in out.items()}

    def _snapshot(self) -> int:
        return self.t_next


# ---- workers ------------------------------------------------------------------------------------
def _status_line(rt: Any, t0: float) -> dict[str, Any]:
    s = rt.status()
    stages = {sid: {k: c.get(k, 0) for k in ("samples_in", "samples_out", "queue_depth", "drops", "lost", "errors")}
              for sid, c in s["stages"].items()}
    depth = {e.name: len(e.queue) for e in rt.edges.values()}
    return {"kind": "status", "t": round(time.monotonic() - t0, 2), "rss_mb": round(rss_mb(), 1),
            "stream_s": round(s["stream_time_s"], 1), "stages": stages, "queues": depth}


def worker_live(args: argparse.Namespace) -> int:
    import dataclasses

    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.core.runtime import Runtime
    from roadstream.io.zenoh_session import SharedSession, free_loopback_port

    spec = load_graph(REPO / "config" / "live.yaml", fast=True)
    stages = []
    for s in spec.stages:
        if s.plugin == "synthetic":
            s = dataclasses.replace(s, plugin="soak_loop", params={"scenario": s.params.get("scenario", "P2"),
                                                                   "seed": s.params.get("seed", 1),
                                                                   "loop_s": args.loop_s})
        elif s.plugin == "mcap_sink":
            path = str(Path(args.keep_mcap) / "soak_live.mcap") if args.keep_mcap else os.devnull
            s = dataclasses.replace(s, params={**s.params, "path": path})
        stages.append(s)
    zen = dataclasses.replace(spec.zenoh, listen=(f"tcp/127.0.0.1:{free_loopback_port()}",), status_period_s=0.0)
    spec = dataclasses.replace(spec, stages=tuple(stages), zenoh=zen)
    plan = compile_graph(spec, preloaded={"soak_loop": LoopSource})
    provider = SharedSession(spec.zenoh)
    t0 = time.monotonic()
    rt = Runtime(plan, zenoh_provider=provider, status_interval_s=args.sample_s)
    rt.status_listeners.append(lambda _s: emit(_status_line(rt, t0)))
    timer = threading.Timer(args.minutes * 60.0, rt.stop, args=("duration",))
    timer.daemon = True
    try:
        timer.start()
        summary = rt.run()
    finally:
        timer.cancel()
        provider.close()
    sizes = {e.name: e.spec.queue_size for e in rt.edges.values()}
    max_depth = {e.name: e.max_depth for e in rt.edges.values()}
    emit({"kind": "final", "t": round(time.monotonic() - t0, 2), "rss_mb": round(rss_mb(), 1), "ok": summary.ok,
          "reason": summary.reason, "stream_s": round(summary.stream_s, 1), "stages": summary.stages,
          "errors": summary.errors[:20], "drops": summary.drops, "queue_size": sizes, "queue_max_depth": max_depth,
          "loop_s": args.loop_s})
    return 0


def worker_fleet(args: argparse.Namespace) -> int:
    import yaml

    from roadstream.core.graph import ZenohSettings, compile_graph, parse_graph
    from roadstream.core.runtime import Runtime
    from roadstream.fleet.demo import DEFAULT_ROAD_SEED, DEFAULT_ROUTE, _handshake, make_fleet, vehicle_graph
    from roadstream.fleet.service import FleetService, query_map
    from roadstream.fleet.store import MapStore
    from roadstream.io.zenoh_session import free_loopback_port, open_session
    from roadstream.physics.vehicle import VehicleParams

    t0 = time.monotonic()
    end = t0 + args.minutes * 60.0
    tmp = Path(tempfile.mkdtemp(prefix="soak_fleet_"))
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    store = MapStore(tmp / "map.sqlite")
    agg = open_session(ZenohSettings(mode="peer", listen=(endpoint,)))
    svc = FleetService(store, agg).start()
    published = runs = rounds = 0
    errors: list[str] = []
    try:
        while time.monotonic() < end:
            for v in make_fleet(args.vehicles, seed=rounds):
                if time.monotonic() >= end:
                    break
                vdir = tmp / "vehicles" / v.vehicle_id
                vdir.mkdir(parents=True, exist_ok=True)
                (vdir / "vehicle.yaml").write_text(yaml.safe_dump(VehicleParams().scaled(**v.scale).to_dict(),
                                                                  sort_keys=False))
                g = vehicle_graph(v, DEFAULT_ROUTE, DEFAULT_ROAD_SEED, endpoint, "vehicle.yaml")
                plan = compile_graph(parse_graph(g, base_dir=vdir, path=vdir / "graph.yaml"))
                session = open_session(ZenohSettings(mode="peer", connect=(endpoint,)))
                try:
                    _handshake(session, query_map)
                    rt = Runtime(plan, zenoh_provider=lambda s=session: s)
                    summary = rt.run()
                finally:
                    session.close()
                n = int(summary.stages["publish"]["samples_in"])  # what the Zenoh sink put
                published += n
                runs += 1
                errors += [e["message"] for e in summary.errors][:5]
                svc.wait_for(published, timeout=10.0)
                del rt, summary, plan
                gc.collect()
                st = store.stats()
                emit({"kind": "status", "t": round(time.monotonic() - t0, 2), "rss_mb": round(rss_mb(), 1),
                      "round": rounds, "vehicle": v.vehicle_id, "published": published, "handled": svc.handled,
                      "fused": st.get("fused"), "duplicate": st.get("duplicate"), "rejected": st.get("rejected"),
                      "cells": st.get("cells")})
            rounds += 1
        arrived = svc.wait_for(published, timeout=30.0)
    finally:
        svc.stop()
        agg.close()
    st = store.stats()
    store.close()
    emit({"kind": "final", "t": round(time.monotonic() - t0, 2), "rss_mb": round(rss_mb(), 1), "rounds": rounds,
          "runs": runs, "published": published, "handled": svc.handled, "all_arrived": arrived,
          "map": {k: st.get(k) for k in ("cells", "fused", "duplicate", "rejected", "rejected_by")},
          "errors": errors[:20], "vehicles": args.vehicles})
    return 0


# ---- the parent: run, sample, check -------------------------------------------------------------
def _median(xs: list[float]) -> float:
    return float(np.median(xs)) if xs else float("nan")


def analyse_memory(samples: list[tuple[float, float]], duration_s: float, warmup_s: float | None,
                   max_growth_mb: float) -> dict[str, Any]:
    ts = np.array([t for t, _ in samples], float)
    mb = np.array([m for _, m in samples], float)
    warm = warmup_s if warmup_s is not None else min(max(30.0, 0.2 * duration_s), 0.5 * duration_s)
    after = ts >= warm
    res: dict[str, Any] = {"warmup_s": round(warm, 1), "samples": int(mb.size), "rss_start_mb": None,
                           "rss_peak_mb": round(float(mb.max()), 1) if mb.size else None}
    if after.sum() < 4:
        res.update(ok=False, reason=f"fewer than 4 samples after the {warm:.0f} s warm-up")
        return res
    ta, ma = ts[after], mb[after]
    k = max(2, ma.size // 5)
    # a process that allocates and frees per batch or per car has a saw-tooth RSS: a leak raises its floor, so
    # the check is on the floor (the least RSS of the first and of the last fifth after the warm-up)
    floor_growth = float(ma[-k:].min() - ma[:k].min())
    median_growth = _median(list(ma[-k:])) - _median(list(ma[:k]))
    slope = float(np.polyfit(ta, ma, 1)[0]) * 60.0
    res.update(rss_start_mb=round(float(mb[0]), 1), rss_after_warmup_mb=round(_median(list(ma[:k])), 1),
               rss_end_mb=round(_median(list(ma[-k:])), 1), growth_floor_mb=round(floor_growth, 2),
               growth_median_mb=round(median_growth, 2), slope_mb_per_min=round(slope, 3),
               max_growth_mb=max_growth_mb, ok=bool(floor_growth <= max_growth_mb))
    if not res["ok"]:
        res["reason"] = f"the RSS floor rose {floor_growth:.1f} MB after the warm-up (bound {max_growth_mb:g} MB)"
    return res


def analyse_queues(statuses: list[dict[str, Any]], final: dict[str, Any]) -> dict[str, Any]:
    sizes, deepest = final.get("queue_size", {}), final.get("queue_max_depth", {})
    over = {q: d for q, d in deepest.items() if d > sizes.get(q, 10**9)}
    n = len(statuses)
    first = [s for s in statuses[: max(1, n // 3)]]
    last = [s for s in statuses[-max(1, n // 3):]]
    fmax = max((max(s["queues"].values(), default=0) for s in first), default=0)
    lmax = max((max(s["queues"].values(), default=0) for s in last), default=0)
    ok = not over and lmax <= fmax + 1
    return {"ok": ok, "max_depth": deepest, "queue_size": sizes, "deepest_first_third": fmax,
            "deepest_last_third": lmax, **({"over": over} if over else {})}


def analyse_live_counts(final: dict[str, Any]) -> dict[str, Any]:
    s = final["stages"]
    grid = s["align"]["samples_out"]
    chain = {"narx_in": s["narx"]["samples_in"], "narx_out": s["narx"]["samples_out"],
             "pasckf_in": s["pasckf"]["samples_in"], "pasckf_out": s["pasckf"]["samples_out"],
             "arbiter_in": s["arbiter"]["samples_in"], "arbiter_out": s["arbiter"]["samples_out"],
             "segments_in": s["segments"]["samples_in"], "publish_in": s["publish"]["samples_in"]}
    src = s["vehicle"]["samples_out"]
    # the source's samples: suspension + speed + gps + truth; the resampler takes the first three
    bad = {k: v for k, v in chain.items() if v != grid}
    drops = sum(int(c.get("drops", 0)) for c in s.values())
    lost = sum(int(c.get("lost", 0)) for c in s.values())
    errors = sum(int(c.get("errors", 0)) for c in s.values())
    record_in = s["record"]["samples_in"]
    expected_record = src + grid + s["segments"]["samples_out"]  # inputs + truth, estimates, segments
    ok = not bad and drops == 0 and lost == 0 and errors == 0 and final["ok"] and record_in == expected_record
    out = {"ok": ok, "grid_samples": grid, "source_samples": src, "segments": s["segments"]["samples_out"],
           "record_in": record_in, "record_expected": expected_record, "drops": drops, "lost": lost,
           "errors": errors, "stream_hours": round(final["stream_s"] / 3600.0, 2)}
    if bad:
        out["mismatch"] = bad
    return out


def _start_workers(args: argparse.Namespace, workers: list[str]) -> dict[str, subprocess.Popen]:
    """One child process of this script per worker (``--worker live|fleet``), JSON lines on its stdout."""
    base = [sys.executable, str(Path(__file__).resolve()), "--minutes", str(args.minutes), "--sample-s",
            str(args.sample_s), "--vehicles", str(args.vehicles), "--loop-s", str(args.loop_s)]
    if args.keep_mcap:
        base += ["--keep-mcap", args.keep_mcap]
    return {w: subprocess.Popen(base + ["--worker", w], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}) for w in workers}


class _Outputs:
    """The workers' stdout JSON lines (others skipped) and the last 20 lines of their stderr, read by threads."""

    def __init__(self, procs: dict[str, subprocess.Popen]) -> None:
        self.procs = procs
        self.lines: dict[str, list[dict[str, Any]]] = {w: [] for w in procs}
        self.stderr_tail: dict[str, list[str]] = {w: [] for w in procs}
        self.readers: list[threading.Thread] = []
        for w in procs:
            for fn in (self._read, self._read_err):
                th = threading.Thread(target=fn, args=(w,), daemon=True)
                th.start()
                self.readers.append(th)

    def _read(self, w: str) -> None:
        for line in self.procs[w].stdout:  # type: ignore[union-attr]
            try:
                self.lines[w].append(json.loads(line))
            except json.JSONDecodeError:
                pass

    def _read_err(self, w: str) -> None:
        for line in self.procs[w].stderr:  # type: ignore[union-attr]
            self.stderr_tail[w] = (self.stderr_tail[w] + [line.rstrip()])[-20:]

    def join(self) -> None:
        for th in self.readers:
            th.join(timeout=10)


def _sample_rss(procs: dict[str, subprocess.Popen], args: argparse.Namespace,
                t0: float) -> dict[str, list[tuple[float, float]]]:
    """(seconds since ``t0``, RSS MB) of each running worker every ``sample_s`` until all exit; past the time
    limit (the run, then 300 s for its flush and the fleet's last car) all are killed."""
    rss: dict[str, list[tuple[float, float]]] = {w: [] for w in procs}
    limit = args.minutes * 60.0 + 300.0  # the run, then its flush and the fleet's last car
    while any(p.poll() is None for p in procs.values()):
        now = time.monotonic() - t0
        for w, p in procs.items():
            if p.poll() is None:
                rss[w].append((round(now, 2), round(rss_mb(p.pid), 1)))
        if now > limit:
            for p in procs.values():
                p.kill()
            break
        time.sleep(args.sample_s)
    return rss


def _fleet_counts(final: dict[str, Any]) -> dict[str, Any]:
    """The fleet worker's message accounting: every published message handled and fused, a duplicate or an
    expected rejection; no errors."""
    counts = {"published": final["published"], "handled": final["handled"],
              "all_arrived": final["all_arrived"], "rejected": final["map"].get("rejected"),
              "rounds_started": final["rounds"], "runs": final["runs"]}
    m = final["map"]
    accounted = int(m.get("fused") or 0) + int(m.get("duplicate") or 0) + int(m.get("rejected") or 0)
    unexpected = {k: v for k, v in (m.get("rejected_by") or {}).items() if k not in EXPECTED_REJECTIONS}
    counts.update(fused=m.get("fused"), duplicate=m.get("duplicate"), rejected_by=m.get("rejected_by"),
                  accounted=accounted)
    counts["ok"] = bool(final["all_arrived"] and final["handled"] == final["published"] == accounted
                        and not unexpected and not final["errors"])
    return counts


def _judge_worker(w: str, returncode: int | None, lines: list[dict[str, Any]], rss: list[tuple[float, float]],
                  stderr_tail: list[str], args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    """(report entry, failures) of one worker from its final report, status lines and RSS samples."""
    finals = [x for x in lines if x.get("kind") == "final"]
    statuses = [x for x in lines if x.get("kind") == "status"]
    entry: dict[str, Any] = {"returncode": returncode, "rss": rss, "status_lines": len(statuses)}
    if not finals:
        entry["ok"] = False
        entry["stderr"] = stderr_tail
        return entry, [f"{w}: no final report (exit {returncode})"]
    final = finals[-1]
    mem = analyse_memory(rss, args.minutes * 60.0, args.warmup_s, args.max_growth_mb)
    entry.update(final=final, memory=mem)
    if w == "live":
        entry["queues"] = analyse_queues(statuses, final)
        entry["counts"] = analyse_live_counts(final)
        checks = {"memory": mem["ok"], "queues": entry["queues"]["ok"], "counts": entry["counts"]["ok"]}
    else:
        entry["counts"] = _fleet_counts(final)
        checks = {"memory": mem["ok"], "counts": entry["counts"]["ok"]}
    entry["checks"] = checks
    entry["ok"] = all(checks.values()) and returncode == 0
    failures: list[str] = []
    if not entry["ok"]:
        failures = [f"{w}: {k} failed" for k, v in checks.items() if not v]
        entry["stderr"] = stderr_tail
    return entry, failures


def _print_report(report: dict[str, Any], out: Path) -> None:
    """One line per worker (memory growth, counts), then the verdict."""
    for w, e in report["workers"].items():
        m = e.get("memory", {})
        print(f"soak {w}: {'ok' if e.get('ok') else 'FAILED'}; RSS {m.get('rss_after_warmup_mb')} -> "
              f"{m.get('rss_end_mb')} MB after the warm-up (floor {m.get('growth_floor_mb'):+} MB, median "
              f"{m.get('growth_median_mb'):+} MB, "
              f"{m.get('slope_mb_per_min')} MB/min); counts {e.get('counts')}")
    ok, failures = report["ok"], report["failures"]
    print(f"soak: {'ok' if ok else 'FAILED: ' + '; '.join(failures)} -> {out}")


def run_parent(args: argparse.Namespace) -> int:
    """Run the workers as child processes, sample their RSS, judge their reports; write ``--out``; 0 if all ok."""
    workers = [w for w in ("live", "fleet") if args.only in (None, w)]
    t0 = time.monotonic()
    procs = _start_workers(args, workers)
    outputs = _Outputs(procs)
    rss = _sample_rss(procs, args, t0)
    outputs.join()
    report: dict[str, Any] = {"minutes": args.minutes, "sample_s": args.sample_s, "host": platform.node(),
                              "cpus": os.cpu_count(), "python": platform.python_version(),
                              "started": time.strftime("%Y-%m-%d %H:%M:%S"), "workers": {}}
    failures: list[str] = []
    for w in workers:
        entry, failed = _judge_worker(w, procs[w].returncode, outputs.lines[w], rss[w], outputs.stderr_tail[w], args)
        report["workers"][w] = entry
        failures += failed
    ok = all(e["ok"] for e in report["workers"].values())
    report["ok"] = ok
    report["failures"] = failures
    report["wall_s"] = round(time.monotonic() - t0, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=float))
    _print_report(report, out)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0, help="how long each worker runs (default 30)")
    p.add_argument("--out", default=str(REPO / "out" / "soak.json"), help="the JSON report")
    p.add_argument("--sample-s", type=float, default=5.0, help="RSS and status sampling period, s")
    p.add_argument("--warmup-s", type=float, default=None, help="memory warm-up (default min(max(30 s, 20 %%), 50 %%))")
    p.add_argument("--max-growth-mb", type=float, default=25.0, help="RSS growth allowed after the warm-up, MB")
    p.add_argument("--vehicles", type=int, default=20, help="fleet size per round")
    p.add_argument("--loop-s", type=float, default=600.0, help="length of the live worker's repeated drive, s")
    p.add_argument("--keep-mcap", default=None, help="write the live worker's MCAP into this folder (else /dev/null)")
    p.add_argument("--only", choices=["live", "fleet"], default=None, help="run one worker only")
    p.add_argument("--worker", choices=["live", "fleet"], default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker == "live":
        return worker_live(args)
    if args.worker == "fleet":
        return worker_fleet(args)
    return run_parent(args)


if __name__ == "__main__":
    sys.exit(main())
