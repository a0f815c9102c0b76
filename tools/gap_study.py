#!/usr/bin/env python3
"""Gaps and jitter on an independent truth (roadstream issue 13, item 4): clean vs degraded input.

    .venv/bin/python tools/gap_study.py                          # 4 held-out cars, 60 s each (~4 min)
    .venv/bin/python tools/gap_study.py --cars 2 --duration 40   # quicker
    .venv/bin/python tools/gap_study.py --set pasckf.filled=skip # a variant of the shipped graph
    .venv/bin/python tools/gap_study.py --json out/gap_study.json

Each car of the population (tools/population/: its own quarter car, road, speed and sensors, integrated
on the independent truth path; seeds from the held-out set 770000.. by default) is recorded twice:

* **clean**: every suspension sample, on time;
* **degraded**: ``--null`` (2 %) of the values of each acceleration channel null (NaN, as a null in a
  JSON message or an SNA on CAN; drawn independently per channel), and ``--late`` (1 %) of the
  suspension samples delivered ``--late-ms`` (25 ms) after their time, i.e. after later samples.

Both go through the shipped replay graph (config/replay.yaml: resampler, NARX stage, PASCKF, arbiter,
segments), with its recording source replaced by a source that delivers the messages in *arrival*
order, in batches of ``--batch-ms`` (10 ms, the live graphs' batch) of arrival time: an MCAP recording
cannot carry a late arrival (its log_time is the sample time and the reader merges in log_time order),
a live bus can. The clean run goes through the same source. Its sinks are replaced by in-memory ones.

Printed per car and over all cars: the in-band R^2 (M2 of docs/EVALUATION.md: tools/population/scoring.py's
``score_estimate``, the population report's metric) of the fused estimate (/estimate/road), of the NARX
stage's (the inverse) and of the PASCKF's, clean and degraded; the ISO class accuracy per 100 m of the
fused estimate (M3); and the online identification (runs, accepted, skipped; kt/mu and cs_l/ms against
the truth) of the PASCKF stage. Exit code 0; 1 when ``--check`` is given and a car's fused R^2 lost more
than ``--max-loss`` (0.01), the issue's target.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from roadstream.core.batch import Batch  # noqa: E402
from roadstream.core.stage import Stage  # noqa: E402

REPLAY = REPO / "config" / "replay.yaml"
MAX_BATCH_MS = 10_000.0
SOURCES: dict[str, "Arrivals"] = {}  # the prepared arrival streams, by key (the source stage's param)
MS = 1_000_000


@dataclass(frozen=True)
class Degradation:
    """What is done to the suspension channel: null values and late deliveries (fractions of samples)."""

    null: float = 0.02
    late: float = 0.01
    late_ms: float = 25.0
    channels: tuple[str, ...] = ("acc_sprung", "acc_unsprung")

    def __post_init__(self) -> None:
        for name in ("null", "late"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 0.5):
                raise ValueError(f"gap_study: --{name} must be a fraction in [0, 0.5], got {v!r}")
        if not (math.isfinite(self.late_ms) and 0.0 <= self.late_ms <= 1000.0):
            raise ValueError(f"gap_study: --late-ms must be in [0, 1000] ms, got {self.late_ms!r}")


@dataclass
class Arrivals:
    """Per port: sample times, columns and arrival times (ns); delivered in ``batch_ns`` of arrival time."""

    ports: dict[str, tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]]
    batch_ns: int


def recording_arrivals(
    rec: Any, deg: Degradation | None, rng: np.random.Generator, batch_ms: float
) -> Arrivals:
    """The recording's channels as arrivals: on time (``deg`` None) or degraded."""
    a_s, a_u = rec.acc_sprung.copy(), rec.acc_unsprung.copy()
    t = rec.acc_t_ns
    arrive = t.copy()
    if deg is not None:
        cols = {"acc_sprung": a_s, "acc_unsprung": a_u}
        for c in deg.channels:
            cols[c][rng.random(t.size) < deg.null] = np.nan
        late = rng.random(t.size) < deg.late
        arrive[late] += int(round(deg.late_ms * MS))
    return Arrivals(
        {
            "suspension": (t, {"acc_sprung": a_s, "acc_unsprung": a_u}, arrive),
            "speed": (rec.speed_t_ns, {"speed": rec.speed}, rec.speed_t_ns),
            "gps": (
                rec.gps_t_ns,
                {"latitude": rec.latitude, "longitude": rec.longitude, "altitude": rec.altitude},
                rec.gps_t_ns,
            ),
        },
        int(round(batch_ms * MS)),
    )


@dataclass(frozen=True)
class ArrivalParams:
    key: str = field(default="", metadata={"doc": "which prepared arrival stream (gap_study's registry)"})


class ArrivalSource(Stage):
    """Delivers a prepared stream in arrival order, a batch per ``batch_ns`` of arrival time (a live bus)."""

    Params = ArrivalParams
    inputs: Mapping[str, str] = {}
    outputs = {"suspension": "suspension", "speed": "speed", "gps": "gps", "truth": "truth"}

    def _init(self, state: Any) -> None:
        arr = SOURCES[self.params.key]
        self.streams = {}
        t_min = min(int(a[2].min()) for a in arr.ports.values() if a[2].size)
        t_max = max(int(a[2].max()) for a in arr.ports.values() if a[2].size)
        for port, (t, cols, arrive) in arr.ports.items():
            order = np.lexsort((t, arrive))  # arrival order; equal arrivals in time order
            slot = (arrive[order] - t_min) // arr.batch_ns
            self.streams[port] = (t[order], {c: v[order] for c, v in cols.items()}, slot)
        self.n_slots = int((t_max - t_min) // arr.batch_ns) + 1
        self.k = 0 if state is None else int(state)

    def _poll(self) -> dict[str, Batch] | None:
        while self.k < self.n_slots:
            k, self.k = self.k, self.k + 1
            out = {}
            for port, (t, cols, slot) in self.streams.items():
                lo, hi = np.searchsorted(slot, [k, k + 1])
                if hi > lo:
                    out[port] = Batch(t[lo:hi], {c: v[lo:hi] for c, v in cols.items()})
            if out:
                return out
        return None

    def _snapshot(self) -> int:
        return self.k


@dataclass
class RunResult:
    estimate: Batch  # the arbiter's output rows (elevation, narx_elevation, pasckf_elevation, ...)
    identification: dict[str, Any]
    resampler: dict[str, int]
    seconds: float


def run_graph(arr: Arrivals, overrides: list[str] | None = None, graph: Path = REPLAY) -> RunResult:
    """The replay graph on ``arr`` (source replaced, sinks replaced by memory sinks)."""
    from roadstream.core.graph import InputSpec, StageSpec, compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    key = f"gap_study_{id(arr)}"
    SOURCES[key] = arr
    try:
        spec = load_graph(graph, fast=True, overrides=overrides or None)
        spec = replace(spec, zenoh=None)
        roles = {sid: p.role for sid, p in compile_graph(spec).stages.items()}
        stages = []
        for s in spec.stages:
            if s.plugin in ("recording", "mcap_source", "can_source", "csv_source"):
                stages.append(replace(s, plugin="gap_study_source", params={"key": key}))
            elif roles[s.id] != "sink":
                stages.append(s)
        stages.append(
            StageSpec("_estimate", "memory_sink", {}, (InputSpec("in", "arbiter", "out", 1000, "block"),))
        )
        t0 = time.perf_counter()
        rt = Runtime(
            compile_graph(replace(spec, stages=tuple(stages)), preloaded={"gap_study_source": ArrivalSource}),
            warmup=False,
            status_stream=io.StringIO(),
        )
        summary = rt.run()
        if not summary.ok:
            raise RuntimeError(summary.format())
        seconds = time.perf_counter() - t0
        est = rt.stage("_estimate").result()  # type: ignore[attr-defined]
        pas = rt.stage("pasckf")
        online = getattr(pas, "online", None)
        ident: dict[str, Any] = {"runs": 0, "accepted": 0, "skipped": 0, "current": None}
        if online is not None:
            cur = online.current
            ident = {
                "runs": online.runs,
                "accepted": online.switches,
                "skipped": online.skipped,
                "current": None if cur is None else {k: float(v) for k, v in cur.coefficients.items()},
            }
        rs = dict(getattr(rt.stage("align"), "issues", {}))
        return RunResult(est, ident, rs, seconds)
    finally:
        SOURCES.pop(key, None)


def make_drive(seed: int, duration_s: float | None) -> tuple[Any, Any, Any, dict[str, float]]:
    """(truth, recording, plan, truth ratios) of population car ``seed`` (tools/population)."""
    from tools.population.cars import car_params, check_evaluation_seed, truth_ratios
    from tools.population.drives import drive_plan, plan_road, rng_for
    from tools.population.sensors import measure
    from tools.population.truth import simulate

    check_evaluation_seed(seed)
    car = car_params(seed)
    plan = drive_plan(seed, duration_s)
    truth = simulate(car, plan_road(plan), plan.speed, plan.duration_s, plan.lead_s)
    rec = measure(truth, plan.sensors, rng_for(seed, 4), plan.duration_s)
    return truth, rec, plan, truth_ratios(car)


ESTIMATES = {"fused": "elevation", "narx": "narx_elevation", "pasckf": "pasckf_elevation"}


def score(res: RunResult, truth: Any, duration_s: float, ratios: dict[str, float]) -> dict[str, Any]:
    """In-band R^2 per estimate, the fused estimate's class accuracy, and the identification's errors."""
    from tools.population.scoring import score_estimate
    from tools.population.sensors import EPOCH_NS

    out: dict[str, Any] = {}
    for name, col in ESTIMATES.items():
        s = score_estimate(res.estimate.t_ns, res.estimate[col], truth, EPOCH_NS, duration_s)
        out[f"r2_{name}"] = (s.get("inband") or {}).get("r2")
        if name == "fused":
            out["class_accuracy"] = (s.get("iso_class") or {}).get("accuracy")
    ident = dict(res.identification)
    cur = ident.get("current")
    if cur:
        ident["rel_error"] = {
            k: cur[k] / ratios[k] - 1.0 for k in ("kt/mu", "cs_l/ms", "ks_l/ms") if k in cur
        }
    out["identification"] = ident
    out["resampler"] = res.resampler
    out["filled"] = float(np.nansum(res.estimate["filled"])) if "filled" in res.estimate else None
    out["seconds"] = res.seconds
    return out


def stored_car_graph(seed: int, duration_s: float | None, work: Path) -> tuple[Path, dict[str, Any]]:
    """``--later-drive``: the car drives another plan first (clean, ``roadstream replay`` of the causal graph
    with a vehicle_store stage); the replay graph with vehicle.start_from = the car it stored."""
    from tools.population.cars import car_params
    from tools.population.chain import graph_variant
    from tools.population.harness import Options, earlier_drive, later_plan_seed

    stored, info = earlier_drive(seed, car_params(seed), Options(duration_s=duration_s), work,
                                 plan_seed=later_plan_seed(seed))
    return graph_variant(REPLAY, work / "later_replay.yaml", start_from=stored), info


def study_car(
    seed: int, duration_s: float | None, deg: Degradation, batch_ms: float, overrides: list[str],
    later_drive: bool = False,
) -> dict[str, Any]:
    import tempfile

    from tools.population.drives import rng_for

    truth, rec, plan, ratios = make_drive(seed, duration_s)
    row: dict[str, Any] = {"seed": seed, "drive": plan.describe()}
    graph = REPLAY
    if later_drive:
        graph, row["earlier_drive"] = stored_car_graph(seed, duration_s, Path(tempfile.mkdtemp(prefix="gapstudy-")))
    for name, d in (("clean", None), ("degraded", deg)):
        arr = recording_arrivals(rec, d, rng_for(seed, 77), batch_ms)
        row[name] = score(run_graph(arr, overrides, graph), truth, plan.duration_s, ratios)
    return row


def _f(x: Any, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def _ident(d: dict[str, Any]) -> str:
    i = d["identification"]
    err = i.get("rel_error") or {}
    e = ", ".join(f"{k} {100 * v:+.1f} %" for k, v in err.items() if k != "ks_l/ms")
    return f"{i['accepted']}/{i['runs']} accepted, {i['skipped']} skipped" + (f" ({e})" if e else "")


def report(rows: list[dict[str, Any]], max_loss: float) -> str:
    lines = [
        "| seed | drive | fused R^2 clean | degraded | loss | inverse clean / degr. | PASCKF clean / degr. "
        "| class acc. clean / degr. | identification clean | identification degraded |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c, d = r["clean"], r["degraded"]
        loss = None if c["r2_fused"] is None or d["r2_fused"] is None else c["r2_fused"] - d["r2_fused"]
        lines.append(
            f"| {r['seed']} | {r['drive']} | {_f(c['r2_fused'], 4)} | {_f(d['r2_fused'], 4)} | {_f(loss, 4)} "
            f"| {_f(c['r2_narx'])} / {_f(d['r2_narx'])} | {_f(c['r2_pasckf'])} / {_f(d['r2_pasckf'])} "
            f"| {_f(c['class_accuracy'], 2)} / {_f(d['class_accuracy'], 2)} | {_ident(c)} | {_ident(d)} |"
        )
    losses = [
        r["clean"]["r2_fused"] - r["degraded"]["r2_fused"]
        for r in rows
        if r["clean"]["r2_fused"] is not None and r["degraded"]["r2_fused"] is not None
    ]
    if losses:
        lines.append(
            f"\nfused in-band R^2 loss: mean {np.mean(losses):.4f}, worst {max(losses):.4f} "
            f"(target <= {max_loss})"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from tools.population.cars import HELDOUT_BASE

    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[1])
    p.add_argument("--cars", type=int, default=4, help="number of cars (default 4)")
    p.add_argument(
        "--seed-base",
        type=int,
        default=HELDOUT_BASE,
        help="first seed (default the held-out set "
        f"{HELDOUT_BASE}..; 900000.. the shared set; < 100000 is refused)",
    )
    p.add_argument(
        "--duration", type=float, default=60.0, help="drive length, s (default 60; 0: each its own)"
    )
    p.add_argument(
        "--null", type=float, default=0.02, help="fraction of null values per acceleration channel"
    )
    p.add_argument("--late", type=float, default=0.01, help="fraction of suspension samples delivered late")
    p.add_argument("--late-ms", type=float, default=25.0, help="how late, ms")
    p.add_argument("--channels", default="acc_sprung,acc_unsprung", help="channels that get null values")
    p.add_argument("--batch-ms", type=float, default=10.0, help="delivery batches, ms of arrival time")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="STAGE.PARAM=VALUE",
        help="override a param of the replay graph (both runs)",
    )
    p.add_argument("--later-drive", action="store_true",
                   help="a vehicle's later drive: the car first drives another plan (clean) and stores the car it "
                        "identifies; both runs then start on that car (vehicle.start_from)")
    p.add_argument("--max-loss", type=float, default=0.01, help="the target: fused R^2 loss at most this")
    p.add_argument("--check", action="store_true", help="exit 1 when a car misses the target")
    p.add_argument("--json", default=None, help="write all figures here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from tools.population.cars import check_evaluation_seed

    try:
        if not 1 <= args.cars <= 100:
            raise ValueError(f"--cars must be in 1..100, got {args.cars}")
        if not (math.isfinite(args.batch_ms) and 0.1 <= args.batch_ms <= MAX_BATCH_MS):
            raise ValueError(f"--batch-ms must be in [0.1, {MAX_BATCH_MS:.0f}], got {args.batch_ms}")
        if not (math.isfinite(args.duration) and (args.duration == 0 or 20.0 <= args.duration <= 600.0)):
            raise ValueError(f"--duration must be 0 or in [20, 600] s, got {args.duration}")
        channels = tuple(c.strip() for c in args.channels.split(",") if c.strip())
        bad = [c for c in channels if c not in ("acc_sprung", "acc_unsprung")]
        if bad:
            raise ValueError(f"--channels: unknown channel(s) {bad}; known: acc_sprung, acc_unsprung")
        deg = Degradation(args.null, args.late, args.late_ms, channels)
        seeds = list(range(args.seed_base, args.seed_base + args.cars))
        for s in (seeds[0], seeds[-1]):
            check_evaluation_seed(s)
    except ValueError as exc:
        print(f"gap_study: {exc}", file=sys.stderr)
        return 2
    rows = []
    for s in seeds:
        rows.append(study_car(s, args.duration or None, deg, args.batch_ms, args.overrides, args.later_drive))
        print(
            f"car {s}: fused R^2 {_f(rows[-1]['clean']['r2_fused'], 4)} -> "
            f"{_f(rows[-1]['degraded']['r2_fused'], 4)}",
            file=sys.stderr,
            flush=True,
        )
    cmd = "tools/gap_study.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"# {cmd}\n")
    print(report(rows, args.max_loss))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps({"command": cmd, "degradation": deg.__dict__, "cars": rows}, indent=1, default=float)
        )
    worst = max(
        (
            r["clean"]["r2_fused"] - r["degraded"]["r2_fused"]
            for r in rows
            if r["clean"]["r2_fused"] is not None and r["degraded"]["r2_fused"] is not None
        ),
        default=math.inf,
    )
    return 1 if args.check and not worst <= args.max_loss else 0


if __name__ == "__main__":
    sys.exit(main())
