"""``tools/bench.py``: the speed benchmarks of issue 6, measured in one run (not shipped in the wheel).

Every figure is a rate or a ratio against a reference measured side by side in the same
process run (EVALUATION.md section 5: never a lone absolute time). The tool prints a table
and writes ``docs/BENCHMARKS.md`` (machine, command, figures, targets); that file is only
ever written by this tool. A machine-readable copy of every figure sits at its end in an
HTML comment (``<!-- bench-json ... -->``), which the smoke test reads.

Cases (``--case NAME``, repeatable; ``--quick`` shrinks every case to a few seconds):

    filter   us/step of the compiled SCKF, the numpy SCKF and filterpy's UKF (cubature
             rule: alpha 1, beta 0, kappa 0) on the same data; the 5-state configuration
             (the pasckf stage's) is the comparable one
    narx     us/sample of narx_run against a bare compiled loop of the same I/O size
    replay   MCAP in -> MCAP out through config/replay.yaml, against a bare loop that only
             reads the same input messages and writes as many output messages (same mcap
             library, JSON decode / encode)
    live     realtime run of a config/live.yaml-like graph with a Zenoh subscriber in the
             same process: sample release -> estimate on Zenoh and -> MCAP sink
    fleet    N vehicles in one process (1, 10, 100, 1000): vehicle-steps/s, p99 tick time
    memory   RSS at the start and the end of a replay (1 h; quick 10 min), in a subprocess
    startup  ``roadstream run`` (subprocess) to the first estimate on Zenoh, cold and warm numba cache

Code that other work is still adding (the ``mcap_source`` plugin, ``sckf_run_batched``)
is imported lazily; a case whose code is missing reports "not available yet (reason)" or
runs its documented fallback and says so.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from roadstream.io.jsoncodec import BACKEND as JSON_BACKEND
from roadstream.io.jsoncodec import dumps as jdumps
from roadstream.io.jsoncodec import loads as jloads
from roadstream.io.zenoh_session import free_loopback_port as _free_port

__all__ = ["main", "CASES", "run_cases", "CaseResult"]

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"


# ------------------------------------------------------------------------------------------
# results
# ------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One figure: ``value`` (``unit``), with the reference it is compared to in the same run."""

    name: str
    value: float
    unit: str
    ref: str = ""
    ratio: float | None = None  # value / reference, or reference / value (the text says which)
    ratio_text: str = ""


@dataclass
class Target:
    what: str
    target: str
    measured: str
    met: bool | None  # None: not measured


@dataclass
class CaseResult:
    case: str
    title: str
    status: str = "ok"  # ok | unavailable | error
    reason: str = ""
    rows: list[Row] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    extra_md: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def add(self, name: str, value: float, unit: str, ref: str = "", ratio: float | None = None,
            ratio_text: str = "") -> None:
        self.rows.append(Row(name, float(value), unit, ref, None if ratio is None else float(ratio), ratio_text))

    def figures(self) -> dict[str, float]:
        out = {r.name: r.value for r in self.rows}
        out.update({f"{r.name} [ratio]": r.ratio for r in self.rows if r.ratio is not None})
        return out


_MODE = {"quick": False, "tiny": False}


def _pick(full: Any, quick: Any, tiny: Any) -> Any:
    """The size of a case for the current mode (``--tiny``: smoke-test sizes, figures not meaningful)."""
    return tiny if _MODE["tiny"] else quick if _MODE["quick"] else full


def _median_time(fn: Callable[[], Any], repeats: int = 3) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _pct(x: Sequence[float] | np.ndarray, q: float) -> float:
    a = np.asarray(x, dtype=float)
    return float(np.percentile(a, q)) if a.size else math.nan




def _drive(duration_s: float, seed: int = 1) -> Any:
    from roadstream.scenarios import get_scenario, simulate

    return simulate(get_scenario("P2"), seed, duration_s=duration_s)


def _filter_inputs(d: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(d.t_ns, np.int64)
    z = np.stack([d.suspension["acc_sprung"], d.suspension["acc_unsprung"]], axis=1).astype(float)
    v = np.interp(t, d.speed_t_ns, d.speed)
    return t, z, v


def _stage_params() -> tuple[Any, str]:
    """The SckfParams the pasckf stage builds with config/live.yaml's params (sigma_acc 0.001)."""
    try:
        from roadstream.stages.pasckf import Pasckf

        return Pasckf({"sigma_acc": 0.001}).kp.sckf, "built by roadstream/stages/pasckf.py with live.yaml's params"
    except Exception as exc:  # noqa: BLE001 - the stage may be mid-edit; the same params by hand
        from roadstream.kernels.road_model import class_gq
        from roadstream.kernels.sckf import SckfParams

        return (SckfParams(sigma_acc=(0.001, 0.001), gq_nominal=class_gq("C"), estimate_bias=False, lag=0),
                f"built by hand (plugins.pasckf failed: {type(exc).__name__}: {exc})")


# ------------------------------------------------------------------------------------------
# 1. filter kernel
# ------------------------------------------------------------------------------------------


def case_filter(quick: bool) -> CaseResult:
    """Compiled SCKF vs numpy SCKF vs filterpy UKF (cubature rule), same data, median of 3."""
    from roadstream.kernels.sckf import SckfParams, _sq_total, f_numpy, h_numpy, sckf_init, sckf_run_numpy
    from roadstream.kernels.sckf_numba import sckf_run

    r = CaseResult("filter", "Filter kernel (SCKF step)")
    n_c = 20_000
    n_py = _pick(20_000, 500, 100)
    n_ukf = _pick(20_000, 300, 60)
    d = _drive(n_c / 100.0 + 1.0)
    t, z, v = _filter_inputs(d)
    t, z, v = t[:n_c], z[:n_c], v[:n_c]
    p, how = _stage_params()
    r.notes.append(f"Comparable configuration: the pasckf stage's SckfParams ({how}): nx = {p.nx} "
                   f"(estimate_bias={p.estimate_bias}, lag={p.lag}), sigma_acc={p.sigma_acc}; the stage's "
                   "default bias handling is 'highpass', so its default filter *is* this 5-state one.")
    r.notes.append(f"Data: simulated P2 drive (seed 1); compiled over {n_c} steps, numpy and filterpy over "
                   f"the first {n_py} (numpy) / {n_ukf} (filterpy) steps of the same data; median of 3 repeats each.")
    s0 = sckf_init(p)
    sckf_run(s0, t[:5], z[:5], v[:5], p)  # compile / load the cache
    out_c: dict[str, Any] = {}

    def comp() -> None:
        out_c["o"] = sckf_run(s0, t, z, v, p)[1]

    t_c = _median_time(comp) / n_c
    out_n: dict[str, Any] = {}

    def nump() -> None:
        out_n["o"] = sckf_run_numpy(s0, t[:n_py], z[:n_py], v[:n_py], p)[1]

    t_n = _median_time(nump) / n_py
    r.add("compiled SCKF (5 states)", t_c * 1e6, "us/step", "itself")
    r.add("numpy SCKF (5 states)", t_n * 1e6, "us/step", "compiled SCKF", t_n / t_c, "numpy / compiled")

    t_u = math.nan
    try:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

        veh = p.vehicle
        gq = p.gq_nominal
        Qs = []
        for k in range(n_ukf):
            SQ = _sq_total(p, float(min(abs(v[k]), p.v_max)), gq)
            Qs.append(SQ @ SQ.T)
        S0 = np.asarray(s0.S)

        def fx(x: np.ndarray, dt: float, v: float = 0.0) -> np.ndarray:
            return f_numpy(veh, x.reshape(-1, 1), v, p)[:, 0]

        def hx(x: np.ndarray) -> np.ndarray:
            return h_numpy(veh, x.reshape(-1, 1), False)[:, 0]

        xs = np.zeros((n_ukf, p.nx))

        usable = np.all(np.isfinite(z[:n_ukf]), axis=1) & np.all(np.abs(z[:n_ukf]) < p.sat_limit, axis=1)

        def ukf_run() -> None:
            pts = MerweScaledSigmaPoints(p.nx, alpha=1.0, beta=0.0, kappa=0.0)
            ukf = UnscentedKalmanFilter(dim_x=p.nx, dim_z=2, dt=p.dt, hx=hx, fx=fx, points=pts)
            ukf.x = np.array(s0.x, float)
            ukf.P = S0 @ S0.T
            ukf.R = p.R
            # filterpy's update() reuses sigmas_f, zeros until the first predict(): draw them from the
            # initial (x, P) as the SCKF does (tests/kernels/test_sckf.py does the same)
            ukf.sigmas_f = pts.sigma_points(ukf.x, ukf.P)
            for k in range(n_ukf):
                if k:
                    ukf.Q = Qs[k]
                    ukf.predict(v=float(v[k]))
                if usable[k]:  # the SCKF's input check, applied to the UKF too: saturated samples skip the update
                    ukf.update(z[k])
                xs[k] = ukf.x

        t_u = _median_time(ukf_run) / n_ukf
        r.add("filterpy UKF, alpha 1 beta 0 kappa 0 (5 states)", t_u * 1e6, "us/step", "compiled SCKF",
              t_u / t_c, "UKF / compiled")
        xc = out_c["o"].x[:n_ukf]
        diff_u = float(np.max(np.abs(xs[:, 4] - xc[:, 4])))
        r.add("agreement |zr UKF - zr compiled| max", diff_u * 1e3, "mm", "same data")
        # the absolute level (a common ramp of car and road) is unobservable: the two filters' rounding
        # differences integrate along it unchecked; what the accelerations determine must agree
        defl = float(np.max(np.abs((xs[:, 4] - xs[:, 2]) - (xc[:, 4] - xc[:, 2]))))
        vel = float(np.max(np.abs(xs[:, [1, 3]] - xc[:, [1, 3]])))
        r.add("agreement |tyre deflection zr - zu| max, UKF vs compiled", defl * 1e3, "mm", "same data")
        r.add("agreement |zs', zu'| max, UKF vs compiled", vel * 1e3, "mm/s", "same data")
        r.notes.append(f"filterpy's UKF skips the update on the {int((~usable).sum())} samples the SCKF's input "
                       "check rejects (|a| >= sat_limit, saturated on the rough road; before this the full-run "
                       "comparison differed by ~1 m from the first such sample on, and was reported as such)")
    except Exception as exc:  # noqa: BLE001
        r.notes.append(f"filterpy UKF not measured: {type(exc).__name__}: {exc}")
    diff_n = float(np.max(np.abs(out_n["o"].x[:, 4] - out_c["o"].x[:n_py, 4])))
    r.add("agreement |zr numpy - zr compiled| max", diff_n * 1e3, "mm", "same data")

    # the live path: one sample per call (10 ms batches at 100 Hz)
    n1 = 300 if quick else 2000
    st = s0

    def one_by_one() -> None:
        nonlocal st
        st = s0
        for k in range(n1):
            st, _ = sckf_run(st, t[k:k + 1], z[k:k + 1], v[k:k + 1], p)

    t_1 = _median_time(one_by_one) / n1
    r.add("compiled SCKF, one sample per call (live 10 ms batches)", t_1 * 1e6, "us/call", "compiled, bulk",
          t_1 / t_c, "per-call / bulk")
    # the kernel's own default (bias states: 7 states)
    pk = SckfParams()
    sk = sckf_init(pk)
    sckf_run(sk, t[:5], z[:5], v[:5], pk)
    t_k = _median_time(lambda: sckf_run(sk, t, z, v, pk)) / n_c
    r.add(f"compiled SCKF, kernel default SckfParams() ({pk.nx} states)", t_k * 1e6, "us/step",
          "compiled, 5 states", t_k / t_c, "7-state / 5-state")
    ratio = t_u / t_c if math.isfinite(t_u) else math.nan
    r.targets.append(Target("filter step", "<= 2 us/step", f"{t_c * 1e6:.2f} us/step", t_c * 1e6 <= 2.0))
    r.targets.append(Target("filter vs filterpy UKF", ">= 150x", f"{ratio:.0f}x",
                            None if not math.isfinite(ratio) else ratio >= 150))
    return r


# ------------------------------------------------------------------------------------------
# 2. NARX step
# ------------------------------------------------------------------------------------------

_BARE: dict[str, Any] = {}


def _bare_kernels() -> dict[str, Any]:
    if not _BARE:
        import numba as nb

        @nb.njit(cache=False, nogil=True)
        def bare_io(a: np.ndarray, u: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
            out = np.empty(a.shape[0])
            y1 = 0.0
            for k in range(a.shape[0]):
                y1 = 0.5 * a[k] + 0.25 * u[k] + 0.125 * y1  # a recursion, so it is not vectorised away
                out[k] = y1
            return out

        @nb.njit(cache=False, nogil=True)
        def exp_floor(a: np.ndarray, u: np.ndarray, n_h: int) -> np.ndarray:  # pragma: no cover - compiled
            out = np.empty(a.shape[0])
            y1 = 0.0
            for k in range(a.shape[0]):
                acc = 0.0
                zz = a[k] + u[k] + 0.1 * y1
                for i in range(n_h):
                    acc += 1.0 / (1.0 + math.exp(-(zz + i)))
                y1 = acc
                out[k] = acc
            return out

        _BARE["io"] = bare_io
        _BARE["exp"] = exp_floor
    return _BARE


def case_narx(quick: bool) -> CaseResult:
    from roadstream.kernels.narx import load_model, narx_init_state, narx_run

    r = CaseResult("narx", "NARX step")
    n = _pick(2_000_000, 200_000, 50_000)
    rng = np.random.default_rng(0)
    a = rng.normal(0, 0.5, n)
    u = rng.normal(0, 3.0, n)
    m = load_model()
    s0 = narx_init_state(m)
    narx_run(m, s0, a[:10], u[:10])
    k = _bare_kernels()
    k["io"](a[:10], u[:10])
    k["exp"](a[:10], u[:10], m.n_hidden)
    t_n = _median_time(lambda: narx_run(m, s0, a, u)) / n
    t_b = _median_time(lambda: k["io"](a, u)) / n
    t_e = _median_time(lambda: k["exp"](a, u, m.n_hidden)) / n
    r.notes.append(f"{n} samples per call, median of 3. Net: {m.n_inputs} inputs, {m.n_hidden} logsig units. "
                   "Bare loop: the same 2 inputs in / 1 output out with a one-tap recursion (so it is not "
                   f"vectorised away); exp floor: only the {m.n_hidden} math.exp + divide per sample.")
    r.add("narx_run", t_n * 1e6, "us/sample", "bare compiled loop, same I/O", t_n / t_b, "narx / bare")
    r.add("bare compiled loop (2 in, 1 out)", t_b * 1e6, "us/sample", "itself")
    r.add(f"exp floor ({m.n_hidden} logsig / sample)", t_e * 1e6, "us/sample", "narx_run", t_n / t_e,
          "narx / exp floor")
    n1 = 500 if quick else 5000
    st = s0

    def one() -> None:
        nonlocal st
        for i in range(n1):
            st, _ = narx_run(m, st, a[i:i + 1], u[i:i + 1])

    t_1 = _median_time(one) / n1
    r.add("narx_run, one sample per call (live 10 ms batches)", t_1 * 1e6, "us/call", "narx_run bulk",
          t_1 / t_n, "per-call / bulk")
    r.targets.append(Target("NARX step", "<= 0.5 us/sample", f"{t_n * 1e6:.3f} us/sample", t_n * 1e6 <= 0.5))
    return r


# ------------------------------------------------------------------------------------------
# 3. replay end to end, and the bare I/O loop
# ------------------------------------------------------------------------------------------


def _plugin_error(name: str) -> str | None:
    """None when the plugin imports, else why not."""
    try:
        from roadstream.core.registry import resolve

        resolve(name)
        return None
    except Exception as exc:  # noqa: BLE001
        return f"{type(exc).__name__}: {exc}"


def _graph_yaml(base: Path, mutate: Callable[[dict], None], dest: Path) -> Path:
    import yaml

    data = yaml.safe_load(base.read_text())
    veh = data.get("vehicle", {})
    if isinstance(veh, dict) and veh.get("params"):
        veh["params"] = str((base.parent / veh["params"]).resolve())
    mutate(data)
    dest.write_text(yaml.safe_dump(data, sort_keys=False))
    return dest


_RECORDING_PLUGINS = ("recording", "mcap_source", "can_source", "csv_source")


def _recording_error() -> str | None:
    """None when a recording (MCAP replay) source plugin imports, else why not."""
    errs = []
    for name in ("recording", "mcap_source"):
        e = _plugin_error(name)
        if e is None:
            return None
        errs.append(f"{name}: {e}")
    return "; ".join(errs)


def _replay_graph(in_path: Path, out_path: Path, tmp: Path, duration_s: float) -> tuple[Path, str]:
    """The replay graph as ``roadstream replay`` builds it (config/replay.yaml, the recording source's and
    the mcap sink's paths set), or, while no recording source imports, the same chain fed by the
    synthetic source with the same drive, fast clock."""
    err = _recording_error()

    def mutate(data: dict) -> None:
        data["clock"] = "fast"
        for s in data["stages"]:
            if s["plugin"] in _RECORDING_PLUGINS:
                if err is None:
                    s["plugin"] = "recording" if _plugin_error("recording") is None else "mcap_source"
                    s["params"] = {**(s.get("params") or {}), "path": str(in_path)}
                else:
                    s["plugin"] = "synthetic"
                    s["params"] = {"scenario": "P2", "seed": 1, "duration_s": duration_s}
            elif s["plugin"] == "mcap_sink":
                s["params"] = {**(s.get("params") or {}), "path": str(out_path)}

    g = _graph_yaml(CONFIG / "replay.yaml", mutate, tmp / "replay_bench.yaml")
    how = ("config/replay.yaml as `roadstream replay` runs it (recording source -> resampler -> narx -> pasckf "
           "-> arbiter -> segments -> mcap_sink), fast clock" if err is None else
           f"FALLBACK: no MCAP replay source yet ({err}); the config/replay.yaml chain fed by the synthetic "
           "source (the same P2 drive, simulated at open, not timed), fast clock")
    return g, how


def _run_graph(graph: Path, *, timed_open: bool) -> tuple[Any, float, float]:
    """(RunSummary, open_s, run_s) of a graph run in this process (no status, no control)."""
    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    spec = load_graph(graph)
    rt = Runtime(compile_graph(spec))
    t0 = time.perf_counter()
    rt.open()
    t1 = time.perf_counter()
    summary = rt.run()
    t2 = time.perf_counter()
    if not summary.ok:
        raise RuntimeError(f"graph run failed: {summary.errors}")
    return summary, t1 - t0, t2 - t1


def _output_profile(path: Path, keep: int = 500) -> dict[str, tuple[int, str, list[dict]]]:
    """{topic: (count, schema, first `keep` decoded messages)} of an MCAP file."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    samples: dict[str, list[dict]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, ch, msg in reader.iter_messages():
            c = counts.get(ch.topic, 0)
            counts[ch.topic] = c + 1
            if c < keep:
                schemas[ch.topic] = schema.name if schema is not None else ""
                samples.setdefault(ch.topic, []).append(json.loads(msg.data))
    return {k: (counts[k], schemas[k], samples[k]) for k in counts}


def _bare_io(in_path: Path, out_profile: dict[str, tuple[int, str, list[dict]]], tmp: Path) -> dict[str, float]:
    """Read every input message (mcap reader, JSON decode) and write as many output messages per topic
    (mcap writer, zstd, 1 MiB chunks, JSON encode of payloads of the same shape); times each half.
    The JSON library is the pipeline's own (roadstream.io.jsoncodec), so the comparison stays fair."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from roadstream.io.schemas import schema_bytes

    t0 = time.perf_counter()
    n_in = 0
    with open(in_path, "rb") as fh:
        for _s, _c, msg in make_reader(fh).iter_messages(log_time_order=True):
            jloads(msg.data)
            n_in += 1
    t1 = time.perf_counter()
    n_out = 0
    with open(tmp / "bare_out.mcap", "wb") as fo:
        w = Writer(fo, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench")
        for topic, (count, schema, samples) in out_profile.items():
            try:
                data = schema_bytes(schema)
            except Exception:  # noqa: BLE001
                data = b"{}"
            sid = w.register_schema(name=schema, encoding="jsonschema", data=data)
            cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            ns = len(samples)
            for i in range(count):
                t = i * 10_000_000
                w.add_message(channel_id=cid, log_time=t, publish_time=t,
                              data=jdumps(samples[i % ns]), sequence=i)
                n_out += 1
        w.finish()
    t2 = time.perf_counter()
    return {"read_s": t1 - t0, "write_s": t2 - t1, "n_in": n_in, "n_out": n_out}


def _bare_io_fast(in_path: Path, out_profile: dict[str, tuple[int, str, list[dict]]], tmp: Path) -> dict[str, float]:
    """The same bare loop on roadstream's own MCAP codec (roadstream/io/mcap_fast.py): every chunk
    decompressed, its records walked, every message's JSON decoded (per topic, in one call); as many
    output messages per topic written through McapJsonWriter.write_packed (zstd, 1 MiB chunks)."""
    from roadstream.io.mcap_fast import Packed, json_rows, scan_records, warm_up
    from roadstream.io.mcap_io import McapJsonWriter
    from roadstream.io.mcap_source import McapSource

    warm_up()
    t0 = time.perf_counter()
    n_in = 0
    src = McapSource(in_path)
    with open(in_path, "rb") as fh:
        size = fh.seek(0, 2)
        for block in src._scan(fh, size):
            data = src._chunk_data(fh, block) if block.is_chunk else None
            if data is None:
                continue
            scan = scan_records(data)
            for c in np.unique(scan.channel_id).tolist():
                idx = np.flatnonzero(scan.channel_id == c)
                rows = json_rows(scan.raw, scan.data_start[idx], scan.data_len[idx])
                n_in += len(rows or [])
    t1 = time.perf_counter()
    n_out = 0
    schemas = {topic: schema for topic, (_c, schema, _m) in out_profile.items()}
    with McapJsonWriter(tmp / "bare_fast_out.mcap") as w:
        for topic, (count, _schema, samples) in out_profile.items():
            pay = [jdumps(m) for m in samples]
            lens = np.array([len(x) for x in pay], np.int64)
            offs = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
            buf = np.frombuffer(b"".join(pay), np.uint8)
            for a in range(0, count, 2000):
                m = min(2000, count - a)
                i = np.arange(a, a + m) % len(pay)
                w.write_packed(Packed((topic,), np.zeros(m, np.int64), np.arange(a, a + m, dtype=np.int64) * 10_000_000,
                                      buf, offs[i], lens[i]), schemas)
                n_out += m
    t2 = time.perf_counter()
    return {"read_s": t1 - t0, "write_s": t2 - t1, "n_in": n_in, "n_out": n_out}


def _stage_table(summary: Any, n_samples: int, wall_s: float) -> list[str]:
    lines = ["| stage | samples in | us/sample (stage's own counter) | share of wall |", "|---|---:|---:|---:|"]
    for sid, c in summary.stages.items():
        us = c.get("ns_per_sample", 0.0) / 1000.0
        n = c.get("samples_in", 0) or c.get("samples_out", 0)
        busy = us * 1e-6 * n
        lines.append(f"| {sid} | {n} | {us:.2f} | {100 * busy / wall_s:.0f} % |")
    return lines


def _replay_process_s(in_path: Path, out_path: Path) -> float:
    """Wall seconds of ``python -m roadstream replay IN --out OUT`` as a whole process (interpreter start,
    imports, numba cache loads, graph open, run, close), the numba cache as this run left it (warm)."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "roadstream", "replay", str(in_path), "--out", str(out_path)]
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=str(REPO),
                          timeout=1800)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"roadstream replay exited {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return wall


def case_replay(quick: bool) -> CaseResult:
    from roadstream.io.drive_mcap import write_drive

    r = CaseResult("replay", "Replay end to end (MCAP in -> MCAP out)")
    dur = _pick(3600.0, 300.0, 30.0)
    with tempfile.TemporaryDirectory(prefix="rs-bench-replay-") as td:
        tmp = Path(td)
        d = _drive(dur)
        in_path = tmp / "drive.mcap"
        n_msgs = write_drive(d, in_path)
        n_samples = int(d.t_ns.size)
        del d
        out_path = tmp / "replay_out.mcap"
        graph, how = _replay_graph(in_path, out_path, tmp, dur)
        r.notes.append(f"Graph: {how}. Input: write_drive of a simulated P2 drive, {dur / 60:.0f} min, "
                       f"{n_samples} suspension samples, {n_msgs} messages (suspension, speed, gps, truth).")
        summary, t_open, t_run = _run_graph(graph, timed_open=True)
        fallback = "FALLBACK" in how
        wall = t_run if fallback else t_open + t_run
        prof = _output_profile(out_path)
        n_out = sum(c for c, _s, _m in prof.values())
        bare = _bare_io(in_path, prof, tmp)
        bare_s = bare["read_s"] + bare["write_s"]
        rtf = dur / wall
        r.add("replay", n_samples / wall, "samples/s", "bare I/O loop", wall / bare_s, "replay wall / bare wall")
        r.add("replay real-time factor", rtf, "x real time", "bare I/O loop's real-time factor",
              (dur / bare_s) / rtf, "bare RTF / replay RTF")
        r.add("bare I/O loop (mcap library) real-time factor", dur / bare_s, "x real time", "itself")
        r.add(f"mcap reader + {JSON_BACKEND} loads", bare["n_in"] / bare["read_s"], "messages/s", "input file")
        r.add(f"mcap writer + {JSON_BACKEND} dumps", bare["n_out"] / bare["write_s"], "messages/s",
              "as many as the replay wrote")
        fast = _bare_io_fast(in_path, prof, tmp)
        fast_s = fast["read_s"] + fast["write_s"]
        r.add("replay vs the same bare loop on roadstream's codec", wall / fast_s, "x its wall time",
              "bare loop, roadstream codec (mcap_fast)", wall / fast_s, "replay wall / bare wall")
        r.add("bare loop on roadstream's codec, real-time factor", dur / fast_s, "x real time",
              "bare loop, mcap library", bare_s / fast_s, "mcap-library loop / roadstream-codec loop")
        r.notes.append(f"Replay wrote {n_out} messages on {len(prof)} topics "
                       f"({', '.join(f'{k} {c}' for k, (c, _s, _m) in sorted(prof.items()))}); the bare loop "
                       f"read {bare['n_in']} and wrote {bare['n_out']}. "
                       f"Replay wall {'excludes' if fallback else 'includes'} "
                       f"opening the graph ({t_open:.2f} s{', the simulation' if fallback else ''}).")
        r.notes.append("Codec: the replay reads and writes MCAP through roadstream/io/mcap_fast.py (a chunk's "
                       "records walked and packed by compiled loops, a topic's JSON payloads decoded in one orjson "
                       "call and encoded column by column); the mcap library frames the file-level records. The "
                       "issue's bare loop uses the mcap library per message (its reader costs 11-20 us a message), "
                       "so the replay now runs faster than that loop; the loop on roadstream's own codec is the I/O "
                       "floor of this file, and the replay's ratio to it is what the estimators and the stage "
                       "plumbing cost.")
        r.extra_md.append("Where the replay's time goes (each stage's own ns/sample counter, same run):")
        r.extra_md.append("")
        r.extra_md.extend(_stage_table(summary, n_samples, wall))
        proc_s = math.nan
        if not fallback:
            proc_s = statistics.median(_replay_process_s(in_path, tmp / f"replay_proc_{i}.mcap")
                                       for i in range(_pick(3, 1, 1)))
            r.add("replay real-time factor, whole process (start-up included)", dur / proc_s, "x real time",
                  "replay real-time factor, in-process (graph open + run)", rtf / (dur / proc_s),
                  "in-process RTF / whole-process RTF")
            r.notes.append(f"Whole process: `python -m roadstream replay IN.mcap --out OUT.mcap` in "
                           f"a subprocess (interpreter start, imports, numba cache loads, graph open, run, "
                           f"close), warm numba cache, median of {_pick(3, 1, 1)}: {proc_s:.2f} s wall for "
                           f"{dur:.0f} s of stream.")
        r.targets.append(Target("replay real-time factor", ">= 500x", f"{rtf:.0f}x", rtf >= 500))
        if math.isfinite(proc_s):
            r.targets.append(Target("replay real-time factor, whole process", ">= 500x (issue 14)",
                                    f"{dur / proc_s:.0f}x", dur / proc_s >= 500))
        r.targets.append(Target("replay vs bare I/O loop", "<= 1.5x", f"{wall / bare_s:.2f}x", wall / bare_s <= 1.5))
        if fallback:
            r.notes.append("Not the MCAP-in replay of the issue: mcap_source is missing, so the input side of "
                           "this replay is the synthetic source's array slicing, not the mcap decoder.")
    return r


# ------------------------------------------------------------------------------------------
# 4. live latency
# ------------------------------------------------------------------------------------------


def _subscriber_child(port: int, key: str) -> None:
    """Runs in a subprocess: subscribe to ``key`` and bench/ping, stamp each receipt with
    CLOCK_MONOTONIC; print "ready", wait for stdin to close, print the receipts as JSON."""
    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    sess = open_session(ZenohSettings(mode="peer", listen=(), connect=(f"tcp/127.0.0.1:{port}",)))
    got: list[tuple[str, int, str]] = []

    def cb(kind: str) -> Callable[[Any], None]:
        def f(sample: Any) -> None:
            now = time.monotonic_ns()
            att = sample.attachment
            got.append((kind, now, bytes(att.to_bytes()).decode() if att is not None else "0"))
        return f

    subs = [sess.declare_subscriber(key, cb("est")), sess.declare_subscriber("bench/ping", cb("ping"))]
    print("ready", flush=True)
    sys.stdin.read()
    time.sleep(0.2)
    for sub in subs:
        sub.undeclare()
    sess.close()
    print(json.dumps(got))


def _warm_tick_ms(duration_s: float, warm_s: float = 5.0) -> float:
    """Wall ms per 10 ms of stream of config/live.yaml on the fast clock in one-sample batches, without Zenoh,
    in the steady state: timed from the first source release ``warm_s`` of stream after the first one to the
    end (the first seconds, with the first calls of each kernel and the first fits, left out), divided by the
    stream after that point. tools/live_tick_profile.py gives the same run per stage."""
    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    with tempfile.TemporaryDirectory(prefix="rs-bench-warm-") as td:
        tmp = Path(td)

        def mutate(data: dict) -> None:
            data["clock"] = "fast"
            data["batch"] = {**data.get("batch", {}), "replay_samples": 1}
            data.pop("zenoh", None)
            data["stages"] = [st for st in data["stages"] if st["plugin"] != "zenoh_sink"]
            for st in data["stages"]:
                if st["plugin"] == "synthetic":
                    st["params"] = {**(st.get("params") or {}), "duration_s": duration_s + warm_s}
                if st["plugin"] == "mcap_sink":
                    st["params"] = {**(st.get("params") or {}), "path": str(tmp / "warm.mcap")}

        mark: dict[str, float] = {}

        class MarkedRuntime(Runtime):
            def _release(self, sid: str, out: dict) -> None:  # noqa: ANN001
                if "wall" not in mark:
                    t = [int(b.t_ns[-1]) for b in out.values() if len(b)]
                    if t:
                        mark.setdefault("t_first", float(min(t)))
                        if max(t) - mark["t_first"] >= warm_s * 1e9:
                            mark["wall"], mark["t_ns"] = time.perf_counter(), float(max(t))
                super()._release(sid, out)

        try:
            rt = MarkedRuntime(compile_graph(load_graph(_graph_yaml(CONFIG / "live.yaml", mutate,
                                                                    tmp / "warm.yaml"))))
            rt.open()
            summary = rt.run()
            t_end = time.perf_counter()
            if not summary.ok or "wall" not in mark:
                return math.nan
            stream_s = summary.stream_s - (mark["t_ns"] - mark["t_first"]) * 1e-9
        except Exception:  # noqa: BLE001 - a reference figure only
            return math.nan
    return (t_end - mark["wall"]) * 1e3 / (stream_s * 100.0) if stream_s > 0 else math.nan


def case_live(quick: bool) -> CaseResult:
    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    r = CaseResult("live", "Live latency (realtime clock, Zenoh out, MCAP sink)")
    dur = _pick(60.0, 8.0, 3.0)
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="rs-bench-live-") as td:
        tmp = Path(td)

        def mutate(data: dict) -> None:
            data["clock"] = "realtime"
            data["zenoh"] = {**data.get("zenoh", {}), "listen": [f"tcp/127.0.0.1:{port}"], "connect": [],
                             "scouting_multicast": False, "control": False}
            for s in data["stages"]:
                if s["plugin"] == "synthetic":
                    s["params"] = {**(s.get("params") or {}), "duration_s": dur + 1.0}
                if s["plugin"] == "mcap_sink":
                    s["params"] = {**(s.get("params") or {}), "path": str(tmp / "live.mcap")}

        graph = _graph_yaml(CONFIG / "live.yaml", mutate, tmp / "live_bench.yaml")
        spec = load_graph(graph)
        from roadstream.io.zenoh_session import SharedSession

        provider = SharedSession(spec.zenoh)
        rel_mono: list[int] = []
        rel_t: list[int] = []

        class TimedRuntime(Runtime):
            def _release(self, sid: str, out: dict) -> None:  # noqa: ANN001
                b = out.get("suspension")
                if b is not None and len(b):
                    rel_mono.append(time.monotonic_ns())
                    rel_t.append(int(b.t_ns[-1]))
                super()._release(sid, out)

        rt = TimedRuntime(compile_graph(spec), zenoh_provider=provider)
        sink_log: dict[str, list[tuple[np.ndarray, int, int]]] = {"publish": [], "record": []}
        recv: list[tuple[int, int]] = []
        sub_proc: Any = None
        try:
            rt.open()
            for sid, st in rt.stages.items():
                plugin = rt.plan.stages[sid].spec.plugin
                key = "publish" if plugin == "zenoh_sink" else "record" if plugin == "mcap_sink" else None
                if key is None:
                    continue

                def wrap(orig: Callable, log: list) -> Callable:
                    def proc(inputs: Any) -> Any:
                        trig = len(rel_mono) - 1
                        res = orig(inputs)
                        done = time.monotonic_ns()
                        b = inputs.get("estimate")
                        if b is not None and len(b):
                            log.append((np.asarray(b.t_ns).copy(), trig, done))
                        return res
                    return proc

                st.process = wrap(st.process, sink_log[key])
            key = f"roadstream/@v1/vehicle/{spec.vehicle_id}/estimate/road"
            sub_proc = subprocess.Popen(
                [sys.executable, "-c", "import sys; sys.path.insert(0, 'tools'); "
                 f"from benchlib import _subscriber_child; "
                 f"_subscriber_child({port}, {key!r})"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, cwd=str(REPO))
            line = sub_proc.stdout.readline() if sub_proc.stdout else ""
            if not line.startswith("ready"):
                raise RuntimeError(f"subscriber process did not start: {line!r}")
            time.sleep(0.5)
            # the bare reference on the same link: small puts from the runtime's own session, 1 ms apart
            pub = provider().declare_publisher("bench/ping")
            payload = b'{"t_ns": 0, "elevation": 0.001, "sigma": 0.0001, "source": "pasckf"}'
            for _ in range(_pick(2000, 300, 100)):
                pub.put(payload, attachment=str(time.monotonic_ns()).encode())
                time.sleep(0.001)
            pub.undeclare()
            summary = rt.run(dur)
            time.sleep(0.3)
            out_text, _err = sub_proc.communicate(timeout=30)
            sub_proc = None
            got = json.loads(out_text.strip().splitlines()[-1])
            recv = [(int(now), int(t)) for kind, now, t in got if kind == "est"]
            floor = np.array([(int(now) - int(t)) / 1e6 for kind, now, t in got if kind == "ping"][10:])
        finally:
            if sub_proc is not None:
                sub_proc.kill()
                sub_proc.wait(5)
            provider.close()
        if not summary.ok:
            raise RuntimeError(f"live graph failed: {summary.errors}")
    clock = rt.clock
    late_all: list[float] = []
    if getattr(clock, "_t0", None) is not None:
        w0, t0, sp = clock._wall0, clock._t0, getattr(clock, "speed", 1.0)
        late_all = [(m - (w0 + (t - t0) / sp)) / 1e6 for m, t in zip(rel_mono, rel_t, strict=True)]
    warm = 100  # at least the first second (numba loads, the Q table is built, Zenoh routes) is left out
    while warm < len(late_all) and late_all[warm] > 10.0:
        warm += 1  # ... and the catch-up after it: steady state starts when releases are on time again
    caught_up = warm < len(late_all) - 50
    if not caught_up:
        warm = min(100, len(late_all) // 2)  # never on time again: measure everything after the first second
    stall = max(late_all[:warm]) if late_all[:warm] else math.nan
    lateness = late_all[warm:]
    trig_of: dict[int, tuple[int, int]] = {}
    for ts, trig, done in sink_log["publish"]:
        for t in ts.tolist():
            trig_of[t] = (trig, done)
    z_proc, z_age = [], []
    for now, t in recv:
        tr = trig_of.get(t)
        i_own = bisect.bisect_left(rel_t, t)
        if tr is None or tr[0] < warm or i_own >= len(rel_t):
            continue
        z_proc.append((now - rel_mono[tr[0]]) / 1e6)
        z_age.append((now - rel_mono[i_own]) / 1e6)
    m_proc = [(done - rel_mono[trig]) / 1e6 for ts, trig, done in sink_log["record"] if trig >= warm]
    put_done = [(done - rel_mono[trig]) / 1e6 for ts, trig, done in sink_log["publish"] if trig >= warm]
    done_of = {t: done for ts, trig, done in sink_log["publish"] for t in ts.tolist()}
    wire = [(now - done_of[t]) / 1e6 for now, t in recv if t in done_of and trig_of[t][0] >= warm]
    n_rel = len(rel_mono)
    r.notes.append(
        f"{dur:.0f} s of config/live.yaml at 100 Hz, realtime clock (10 ms batches: one sample each), Zenoh peer "
        f"on tcp/127.0.0.1:{port} with scouting off; the subscriber is a separate process (an in-process one "
        f"measures the GIL: its callback waits for the runtime thread), connected to it; control/status "
        f"services off. {n_rel} batches released, {len(recv)} /estimate/road messages received; the first "
        f"{warm} batches are left out (1 s, plus the catch-up after the start-up stall: releases up to "
        f"{stall:.0f} ms late). Times: CLOCK_MONOTONIC (time.monotonic_ns), system-wide, so comparable "
        f"across the two processes.")
    r.notes.append(
        "Definitions. *release*: the runtime hands the source's batch to the graph (the instant a sample "
        "'arrives' in a live system). *input -> Zenoh*: from the release of the newest input whose tick "
        "produced the estimate to its receipt by the subscriber (software latency: the runtime tick, every "
        "stage, JSON encode, Zenoh). *sample age on Zenoh*: from the release of the estimate's own sample to "
        "its receipt; it adds the estimator's alignment hold (pasckf measurement_delay = 1 sample: the estimate "
        "of sample k needs sample k+1, so >= 10 ms by design). *input -> MCAP sink*: release to the sink's "
        "write call returning (into the chunk buffer; the file write is at chunk flush).")
    if not caught_up:
        r.notes.append("The source never got back on time after the start (releases stayed > 10 ms late): the "
                       "pipeline does not keep up with 100 Hz on this machine in this run; figures after 1 s.")
    ok = len(z_proc) > 10
    if ok:
        r.add("input -> Zenoh p50", _pct(z_proc, 50), "ms", "bare Zenoh put->callback p50",
              _pct(z_proc, 50) / _pct(floor, 50), "pipeline / bare Zenoh")
        r.add("input -> Zenoh p99", _pct(z_proc, 99), "ms", "bare Zenoh put->callback p99",
              _pct(z_proc, 99) / _pct(floor, 99), "pipeline / bare Zenoh")
        r.add("sample age on Zenoh p50", _pct(z_age, 50), "ms", "sample period 10 ms", _pct(z_age, 50) / 10.0,
              "age / sample period")
        r.add("sample age on Zenoh p99", _pct(z_age, 99), "ms", "sample period 10 ms", _pct(z_age, 99) / 10.0,
              "age / sample period")
    else:
        r.notes.append(f"too few estimates matched on Zenoh ({len(z_proc)}): no Zenoh latency figure")
    if m_proc:
        r.add("input -> MCAP sink p50", _pct(m_proc, 50), "ms", "input -> Zenoh p50",
              _pct(m_proc, 50) / _pct(z_proc, 50) if ok else None, "MCAP / Zenoh")
        r.add("input -> MCAP sink p99", _pct(m_proc, 99), "ms", "input -> Zenoh p99",
              _pct(m_proc, 99) / _pct(z_proc, 99) if ok else None, "MCAP / Zenoh")
    if put_done:
        r.add("input -> zenoh_sink puts returned p50", _pct(put_done, 50), "ms", "input -> Zenoh p50",
              _pct(put_done, 50) / _pct(z_proc, 50) if ok else None, "put-returned / received")
        r.add("input -> zenoh_sink puts returned p99", _pct(put_done, 99), "ms", "input -> Zenoh p99",
              _pct(put_done, 99) / _pct(z_proc, 99) if ok else None, "put-returned / received")
    if wire:
        r.add("puts returned -> subscriber callback p99", max(_pct(wire, 99), 1e-6), "ms", "bare Zenoh one-way p99",
              max(_pct(wire, 99), 1e-6) / _pct(floor, 99), "pipeline's / bare")
    r.add("bare Zenoh one-way p50 (same link, same processes)", _pct(floor, 50), "ms", "itself")
    r.add("bare Zenoh one-way p99 (same link, same processes)", _pct(floor, 99), "ms", "itself")
    if lateness:
        r.add("source release lateness p99 (release - due)", _pct(lateness, 99), "ms", "sample period 10 ms",
              _pct(lateness, 99) / 10.0, "lateness / period")
    warm = _warm_tick_ms(_pick(30.0, 10.0, 2.0))
    if put_done and math.isfinite(warm):
        r.add("the same graph's whole work per estimate cycle (20 ms of stream), fast clock", 2 * warm, "ms",
              "input -> zenoh_sink puts returned p50 (realtime)", _pct(put_done, 50) / (2 * warm),
              "realtime / warm (a lower bound)")
        ratio = _pct(put_done, 50) / (2 * warm)
        r.notes.append("Warm vs realtime: the fast-clock figure runs the same graph (no Zenoh) with one-sample batches "
                       "back to back, timed in the steady state (after its first 5 s of stream). An estimate cycle is "
                       "20 ms: the resampler releases rows when the 50 Hz speed sample comes. The fast-clock figure "
                       "holds all of a cycle's work (also the segments and the MCAP sink, which in realtime run after "
                       "the put), so 'realtime / warm' is a lower bound of how much longer the same work takes when "
                       "every tick starts after ~8 ms idle. "
                       + (f"Here it is {ratio:.2f} (< 1): the realtime tick takes no longer than the same work back to "
                          "back, so the amount of work per cycle, not idle caches, holds the latency up "
                          "(per-stage costs: tools/live_tick_profile.py)." if ratio < 1.0 else
                          f"Here it is {ratio:.2f}: the same work takes that much longer after the idle wait than back "
                          "to back (per-stage costs of the work itself: tools/live_tick_profile.py)."))
    p99 = _pct(z_proc, 99) if ok else math.nan
    r.targets.append(Target("live latency p99, sample in -> Zenoh out", "<= 5 ms",
                            f"{p99:.2f} ms (input -> Zenoh); sample age p99 "
                            f"{_pct(z_age, 99) if ok else math.nan:.1f} ms",
                            None if not ok else p99 <= 5.0))
    return r


# ------------------------------------------------------------------------------------------
# 5. fleet mode
# ------------------------------------------------------------------------------------------


def _batched_kernel() -> tuple[Any, Any, str]:
    """(sckf_run_batched, batch_init or None, why-not text) -- imported lazily."""
    try:
        import importlib

        mod = importlib.import_module("roadstream.kernels.sckf_batched")
    except Exception as exc:  # noqa: BLE001
        return None, None, f"roadstream.kernels.sckf_batched not available yet ({type(exc).__name__}: {exc})"
    fn = getattr(mod, "sckf_run_batched", None)
    if fn is None:
        return None, None, "roadstream.kernels.sckf_batched has no sckf_run_batched yet"
    return fn, getattr(mod, "batch_init", None), ""


def case_fleet(quick: bool) -> CaseResult:
    from roadstream.kernels.sckf import sckf_init
    from roadstream.kernels.sckf_numba import sckf_run

    r = CaseResult("fleet", "Fleet mode (N vehicles in one process, 100 Hz each)")
    p, how = _stage_params()
    d = _drive(60.0)
    t, z, v = _filter_inputs(d)
    L = t.shape[0]
    sckf_run(sckf_init(p), t[:5], z[:5], v[:5], p)
    bulk = _median_time(lambda: sckf_run(sckf_init(p), t[:20000], z[:20000], v[:20000], p)) / 20000
    fn, binit, why = _batched_kernel()
    r.notes.append(f"Filter: the pasckf stage's 5-state SckfParams ({how}). Vehicle i filters its own window "
                   "(offset 37 i samples) of a simulated P2 drive, all vehicles stamped with the same tick time; one "
                   "tick = one new sample for every vehicle (10 ms at 100 Hz), one kernel call per tick; the first "
                   "tick is left out. Kernel only: no Zenoh ingest, decode, resampler or NARX (the issue's "
                   "end-to-end fleet target includes Zenoh ingest).")
    if fn is None:
        r.notes.append(f"Batched kernel: {why}; measured with N separate sckf_run calls per tick instead.")
    if (REPO / "tools" / "fleet_bench.py").exists():
        r.notes.append("tools/fleet_bench.py exists: the fleet aggregator's own benchmark (segments/s through "
                       "Aggregator, SQLite and Zenoh); not run here.")
    rate_best = 0.0
    for n_veh in (1, 10, 100, 1000):
        budget = _pick(100_000, 4_000, 1_000)
        n_ticks = int(max(4, min(200 if quick else 3000, budget // n_veh)))
        idx0 = (np.arange(n_veh) * 37) % (L - n_ticks - 8)

        def inputs(k: int, idx0: np.ndarray = idx0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            j = idx0 + k
            return t[k:k + 1], z[j][None, :, :], v[j][None, :]

        loop_states = [sckf_init(p) for _ in range(n_veh)]

        def loop_step(k: int, n_veh: int = n_veh, loop_states: list = loop_states) -> np.ndarray:
            tk, zk, vk = inputs(k)
            zr = np.empty(n_veh)
            for i in range(n_veh):
                loop_states[i], o = sckf_run(loop_states[i], tk, zk[0, i:i + 1], vk[0, i:i + 1], p)
                zr[i] = o.x[0, 4]
            return zr

        kind = "N x sckf_run"
        step = loop_step
        if fn is not None:
            bstate = [binit(p, n_veh) if binit is not None else [sckf_init(p) for _ in range(n_veh)]]

            def batched_step(k: int, bstate: list = bstate) -> np.ndarray:
                tk, zk, vk = inputs(k)
                bstate[0], o = fn(bstate[0], tk, zk, vk, p)
                return o.x[0, :, 4]

            # agreement with N separate sckf_run calls over the first ticks (fresh states both)
            n_chk = min(n_veh, 100)
            diff = 0.0
            for k in range(3):
                zb = batched_step(k)
                zl = loop_step(k)
                diff = max(diff, float(np.max(np.abs(zb[:n_chk] - zl[:n_chk]))))
            if n_veh == 1000:
                r.add("agreement |zr batched - zr sckf_run| max (3 ticks)", diff * 1e3, "mm", "same inputs")
            kind = "sckf_run_batched"
            step = batched_step
        ticks = []
        for k in range(3, n_ticks + 4):
            t0 = time.perf_counter()
            step(k)
            ticks.append(time.perf_counter() - t0)
        ticks = ticks[1:]
        rate = n_veh * len(ticks) / sum(ticks)
        rate_best = max(rate_best, rate)
        p99 = _pct(ticks, 99) * 1e3
        r.add(f"N={n_veh} ({kind}) throughput", rate, "vehicle-steps/s", "compiled single-vehicle bulk rate",
              rate * bulk, "fleet / bulk")
        r.add(f"N={n_veh} p99 tick", p99, "ms", "10 ms tick budget", p99 / 10.0,
              f"p99 / 10 ms, {len(ticks)} ticks")
        if fn is not None and n_veh in (100, 1000):
            n_l = max(4, min(50, 2000 // n_veh))
            tl = []
            for k in range(n_l):
                t0 = time.perf_counter()
                loop_step(k + 3)
                tl.append(time.perf_counter() - t0)
            rate_l = n_veh * len(tl) / sum(tl)
            r.add(f"N={n_veh} (N x sckf_run) throughput", rate_l, "vehicle-steps/s", "sckf_run_batched, same N",
                  rate / rate_l, "batched / loop")
    r.notes.append(f"Reference: the compiled single-vehicle kernel in bulk (20 000 samples per call) does "
                   f"{1 / bulk:,.0f} steps/s.")
    e2e = None if _MODE["tiny"] else _fleet_ingest_e2e(quick)
    if e2e is None:
        r.targets.append(Target("fleet throughput", ">= 100 000 vehicle-steps/s (Zenoh ingest included)",
                                f"{rate_best:,.0f} vehicle-steps/s (filter kernel only, 1 sample/vehicle/tick; "
                                "end to end not run)", rate_best >= 100_000))
        return r
    cpu = e2e["cpu_us_per_step"]
    r.add("N=1000 end to end (roadstream fleet-ingest, Zenoh in and out)", e2e["achieved"], "vehicle-steps/s",
          "offered (1000 vehicles x 100 Hz)", e2e["achieved"] / e2e["offered"], "achieved / offered")
    r.add("N=1000 end to end, ingest CPU per vehicle-step", cpu, "us", "one core's budget at 100 000 steps/s (10 us)",
          cpu / 10.0, "CPU / budget")
    r.add("N=1000 end to end, latency p99 (frame published -> its estimate received)", e2e["lat_p99_ms"], "ms",
          "latency p50", e2e["lat_p99_ms"] / max(e2e["lat_p50_ms"], 1e-9), "p99 / p50")
    r.notes.append(f"End to end: tools/fleet_ingest_bench.py's run_one(1000, {e2e['duration_s']:.0f} s) in this run "
                   "(publisher process emulating 1000 vehicles, frames of 100 ms; the ingest service pinned to one "
                   f"CPU; keeps up: {e2e['keeps_up']}; max backlog {e2e['max_backlog_frames']} frames). The full "
                   "N sweep is docs/FLEET_INGEST.md.")
    met = bool(e2e["keeps_up"])  # real time: every row out, backlog bounded (rows in the last ~0.3 s may land
    # after the counting window, so 'achieved' reads a little under 'offered' in a short run)
    r.targets.append(Target("fleet throughput", ">= 100 000 vehicle-steps/s (Zenoh ingest included)",
                            f"{e2e['achieved']:,.0f} of {e2e['offered']:,.0f} offered, end to end, keeps up: "
                            f"{e2e['keeps_up']} ({cpu:.1f} us CPU per step)", met))
    return r


def _fleet_ingest_e2e(quick: bool) -> dict | None:
    """tools/fleet_ingest_bench.py's end-to-end run at N = 1000 (None when the tool is not there)."""
    tools = REPO / "tools"
    if not (tools / "fleet_ingest_bench.py").is_file():
        return None
    if str(tools) not in sys.path:
        sys.path.insert(0, str(tools))
    import fleet_ingest_bench

    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        return fleet_ingest_bench.run_one(1000, 4.0 if quick else 20.0)
    finally:  # run_one pins this (the measuring) process to a CPU of its own: undo it for the cases after
        if cpus is not None:
            os.sched_setaffinity(0, cpus)


# ------------------------------------------------------------------------------------------
# 6. memory
# ------------------------------------------------------------------------------------------


def _memory_child(graph: str) -> None:
    """Runs in a subprocess: RSS before, during and after one graph run; prints JSON."""
    import psutil

    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    rt = Runtime(compile_graph(load_graph(graph)))
    rt.open()
    samples: list[tuple[float, int]] = []
    stop = threading.Event()

    def sampler() -> None:
        while not stop.is_set():
            samples.append((time.perf_counter(), proc.memory_info().rss))
            stop.wait(0.1)

    rss_start = proc.memory_info().rss
    th = threading.Thread(target=sampler, daemon=True)
    t0 = time.perf_counter()
    th.start()
    summary = rt.run()
    t1 = time.perf_counter()
    stop.set()
    th.join()
    rss_end = proc.memory_info().rss
    rss_trim = math.nan
    try:  # what of the growth is the C allocator holding freed memory (glibc), not live objects
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
        rss_trim = proc.memory_info().rss
    except (OSError, AttributeError):
        pass
    half = [s for s in samples if s[0] >= t0 + 0.5 * (t1 - t0)]
    slope = math.nan
    if len(half) > 5:
        x = np.array([s[0] for s in half])
        y = np.array([s[1] for s in half], float)
        slope = float(np.polyfit(x - x[0], y, 1)[0])  # bytes per wall second
    early = [s_[1] for s_ in samples if s_[0] >= t0 + 0.05 * (t1 - t0)]
    # the same replay again in the same process (the first runtime released): what a long-running
    # process adds per hour once warm
    stream_s, ok = summary.stream_s, summary.ok
    del rt, summary
    import gc

    gc.collect()
    rt2 = Runtime(compile_graph(load_graph(graph)))
    rt2.open()
    rss2_start = proc.memory_info().rss
    rt2.run()
    rss2_end = proc.memory_info().rss
    print(json.dumps({"rss_import": rss0, "rss_start": rss_start, "rss_end": rss_end, "rss_trim": rss_trim,
                      "rss2_start": rss2_start, "rss2_end": rss2_end,
                      "rss_5pct": early[0] if early else rss_start,
                      "rss_peak": max([s[1] for s in samples] + [rss_end]), "wall_s": t1 - t0,
                      "stream_s": stream_s, "slope_b_per_s": slope, "ok": ok}))


def case_memory(quick: bool) -> CaseResult:
    from roadstream.io.drive_mcap import write_drive

    r = CaseResult("memory", "Memory (RSS over a replay)")
    dur = _pick(3600.0, 600.0, 60.0)
    with tempfile.TemporaryDirectory(prefix="rs-bench-mem-") as td:
        tmp = Path(td)
        in_path = tmp / "drive.mcap"
        if _recording_error() is None:
            write_drive(_drive(dur), in_path)
        graph, how = _replay_graph(in_path, tmp / "out.mcap", tmp, dur)
        cp = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, 'tools'); "
                             f"from benchlib import _memory_child; "
                             f"_memory_child({str(graph)!r})"], capture_output=True, text=True, timeout=3000,
                            cwd=str(REPO))
        if cp.returncode != 0:
            raise RuntimeError(f"memory child failed: {cp.stderr.strip().splitlines()[-1:]}")
        m = json.loads(cp.stdout.strip().splitlines()[-1])
    mb = 1 / (1024 * 1024)
    growth = (m["rss_end"] - m["rss_start"]) * mb
    per_h = growth * 3600.0 / max(m["stream_s"], 1e-9)
    r.notes.append(f"Graph: {how}. {dur / 60:.0f} min drive ({m['stream_s']:.0f} s of stream) replayed in a "
                   f"fresh subprocess in {m['wall_s']:.1f} s; RSS sampled every 0.1 s (psutil). Start = after "
                   "the graph opened (imports, numba, source ready), end = after the run (stages flushed, "
                   "closed).")
    r.add("RSS of the bare interpreter (python + psutil)", m["rss_import"] * mb, "MB", "itself")
    r.add("RSS at start of run", m["rss_start"] * mb, "MB", "bare interpreter", m["rss_start"] / m["rss_import"],
          "start / bare")
    r.add("RSS at end of run", m["rss_end"] * mb, "MB", "RSS at start", m["rss_end"] / m["rss_start"], "end / start")
    r.add("RSS peak", m["rss_peak"] * mb, "MB", "RSS at start", m["rss_peak"] / m["rss_start"], "peak / start")
    if "rss_5pct" in m:
        r.add("RSS growth from 5 % of the run to its end", (m["rss_end"] - m["rss_5pct"]) * mb, "MB",
              "RSS growth over the run", (m["rss_end"] - m["rss_5pct"]) / max(m["rss_end"] - m["rss_start"], 1),
              "after warm-up / all")
        r.notes.append("The runtime warms every operator at open (Runtime(warmup=True): its example input through "
                       "a throwaway copy), so numba's machinery and the kernels' cached code (~55 MB, which used to "
                       "load inside the first seconds of the run) are in 'RSS at start'. What the run still adds is "
                       "the allocator reaching its high-water mark with the replay's real batch and chunk sizes: "
                       "'second replay' runs the same replay again in the same process. 'After malloc_trim' shows how "
                       "much is freed memory the C allocator keeps. The target is judged on the first run.")
    if isinstance(m.get("rss_trim"), (int, float)) and math.isfinite(m["rss_trim"]):
        r.add("RSS at end after malloc_trim(0)", m["rss_trim"] * mb, "MB", "RSS at end", m["rss_trim"] / m["rss_end"],
              "trimmed / end")
    r.add("RSS growth over the run", growth, "MB", f"{m['stream_s'] / 60:.0f} min of stream")
    if "rss2_end" in m:
        r.add("RSS growth over a second replay, same process", (m["rss2_end"] - m["rss2_start"]) * mb, "MB",
              "RSS growth over the first run",
              (m["rss2_end"] - m["rss2_start"]) / max(m["rss_end"] - m["rss_start"], 1),
              "second / first")
    r.add("RSS growth per hour of stream", per_h, "MB/h", "extrapolated linearly" if dur < 3600 else "measured")
    if math.isfinite(m["slope_b_per_s"]):
        r.add("RSS slope, second half of run", m["slope_b_per_s"] * mb * m["wall_s"] / max(m["stream_s"], 1) * 3600,
              "MB/h of stream", "linear fit")
    r.targets.append(Target("RSS growth over a 1 h replay", "<= 10 MB",
                            f"{per_h:.1f} MB/h" + (" (from 10 min, extrapolated)" if dur < 3600 else ""),
                            per_h <= 10.0))
    return r


# ------------------------------------------------------------------------------------------
# 7. start-up
# ------------------------------------------------------------------------------------------


def _first_estimate_s(graph: Path, env: dict[str, str], sub_sess: Any, vehicle_id: str, timeout: float = 60.0
                      ) -> float:
    got = threading.Event()
    stamp: list[float] = []

    def cb(sample: Any) -> None:
        if not stamp:
            stamp.append(time.perf_counter())
            got.set()

    sub = sub_sess.declare_subscriber(f"roadstream/@v1/vehicle/{vehicle_id}/estimate/**", cb)
    try:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "roadstream", "run", str(graph), "--duration", "30"],
                                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=str(REPO))
        try:
            ok = got.wait(timeout)
            if not ok:
                raise RuntimeError(f"no estimate within {timeout} s")
            return stamp[0] - t0
        finally:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
    finally:
        sub.undeclare()


def case_startup(quick: bool) -> CaseResult:
    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    r = CaseResult("startup", "Start-up (roadstream run -> first estimate)")
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="rs-bench-start-") as td:
        tmp = Path(td)
        vid = "bench-start"

        def mutate(data: dict) -> None:
            data["vehicle"]["id"] = vid
            data["zenoh"] = {**data.get("zenoh", {}), "listen": [], "connect": [f"tcp/127.0.0.1:{port}"],
                             "scouting_multicast": False, "control": False}
            for s in data["stages"]:
                if s["plugin"] == "mcap_sink":
                    s["params"] = {**(s.get("params") or {}), "path": str(tmp / "start.mcap")}

        graph = _graph_yaml(CONFIG / "live.yaml", mutate, tmp / "start.yaml")
        sess = open_session(ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), connect=()))
        try:
            cache = tmp / "numba_cache"
            cache.mkdir()
            env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONDONTWRITEBYTECODE": "0"}
            env.pop("ROADSTREAM_DEBUG", None)
            cold = _first_estimate_s(graph, env, sess, vid)
            warm = [_first_estimate_s(graph, env, sess, vid) for _ in range(1 if quick else 3)]
        finally:
            sess.close()
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import numpy, scipy.signal, numba, zenoh, mcap, yaml, jsonschema"],
                       check=True, cwd=str(REPO))
        t_imp = time.perf_counter() - t0
    w = statistics.median(warm)
    r.notes.append("Subprocess `python -m roadstream run <config/live.yaml with its Zenoh peer connected to this "
                   "process's listener>` (realtime clock); the clock stops at the first "
                   "roadstream/@v1/vehicle/<id>/estimate/** sample received here. Cold: NUMBA_CACHE_DIR an empty "
                   "temp dir; warm: the same dir again (filled by the cold run)"
                   + ("" if quick else ", median of 3") + ". Reference: a subprocess that only imports numpy, "
                   "scipy.signal, numba, zenoh, mcap, yaml, jsonschema.")
    r.add("first estimate, cold numba cache", cold, "s", "import-only subprocess", cold / t_imp, "cold / imports")
    r.add("first estimate, warm numba cache", w, "s", "import-only subprocess", w / t_imp, "warm / imports")
    r.add("import-only subprocess", t_imp, "s", "itself")
    r.targets.append(Target("first estimate, warm", "<= 5 s", f"{w:.2f} s (cold {cold:.2f} s)", w <= 5.0))
    r.targets.append(Target("first estimate, cold numba cache", "<= 5 s (issue 14)",
                            f"{cold:.2f} s (warm {w:.2f} s)", cold <= 5.0))
    return r


# ------------------------------------------------------------------------------------------
# driver, table, markdown
# ------------------------------------------------------------------------------------------

CASES: dict[str, Callable[[bool], CaseResult]] = {
    "filter": case_filter,
    "narx": case_narx,
    "replay": case_replay,
    "live": case_live,
    "fleet": case_fleet,
    "memory": case_memory,
    "startup": case_startup,
}

_MISSING_HINTS = ("No module named", "not available", "cannot import")


def run_cases(names: Sequence[str], quick: bool, echo: Callable[[str], None] = print) -> list[CaseResult]:
    _MODE["quick"] = bool(quick or _MODE["tiny"])
    results = []
    for name in names:
        echo(f"bench: {name}{' (quick)' if quick else ''} ...")
        t0 = time.perf_counter()
        try:
            res = CASES[name](quick or _MODE['tiny'])
        except Exception as exc:  # noqa: BLE001 - one broken case never stops the others
            text = f"{type(exc).__name__}: {exc}"
            status = "unavailable" if any(h in text for h in _MISSING_HINTS) or isinstance(exc, ImportError) \
                else "error"
            res = CaseResult(name, name, status=status, reason=text)
        res.wall_s = time.perf_counter() - t0
        echo(f"bench: {name} {res.status} in {res.wall_s:.1f} s" + (f" ({res.reason})" if res.reason else ""))
        results.append(res)
    return results


def _fmt(x: float | None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    ax = abs(x)
    if ax >= 10000:
        return f"{x:,.0f}"
    if ax >= 100:
        return f"{x:.0f}"
    if ax >= 10:
        return f"{x:.1f}"
    if ax >= 0.1:
        return f"{x:.2f}"
    return f"{x:.3g}"


def machine_info() -> dict[str, str]:
    info: dict[str, str] = {}
    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    info["CPU"] = cpu or "unknown"
    try:
        import psutil

        info["cores"] = (f"{len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()} "
                         f"usable ({psutil.cpu_count(logical=False)} physical, {psutil.cpu_count()} logical)")
        info["RAM"] = f"{psutil.virtual_memory().total / 2**30:.1f} GiB"
    except Exception:  # noqa: BLE001
        info["cores"] = str(os.cpu_count())
    info["OS"] = platform.platform()
    info["Python"] = platform.python_version()
    for mod in ("numpy", "numba", "scipy", "mcap", "zenoh", "filterpy"):
        try:
            from importlib.metadata import version

            info[mod] = version({"zenoh": "eclipse-zenoh"}.get(mod, mod))
        except Exception:  # noqa: BLE001
            info[mod] = "not installed"
    return info


def table_text(results: Sequence[CaseResult]) -> str:
    rows = [("case", "figure", "value", "unit", "vs (same run)", "ratio")]
    for res in results:
        if res.status != "ok":
            rows.append((res.case, "not available yet" if res.status == "unavailable" else "ERROR", "-", "-",
                         res.reason[:70], "-"))
            continue
        for r in res.rows:
            rows.append((res.case, r.name, _fmt(r.value), r.unit, r.ref,
                         "" if r.ratio is None else f"{_fmt(r.ratio)} ({r.ratio_text})"))
    widths = [min(max(len(str(row[i])) for row in rows), 60) for i in range(len(rows[0]))]
    lines = []
    for j, row in enumerate(rows):
        lines.append("  ".join(str(c)[:60].ljust(widths[i]) for i, c in enumerate(row)))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def targets_of(results: Sequence[CaseResult]) -> list[Target]:
    order = [("filter", "filter step"), ("filter", "filter vs filterpy UKF"), ("narx", "NARX step"),
             ("replay", "replay real-time factor"), ("replay", "replay vs bare I/O loop"),
             ("live", "live latency p99, sample in -> Zenoh out"), ("fleet", "fleet throughput"),
             ("memory", "RSS growth over a 1 h replay"), ("startup", "first estimate, warm"),
             ("replay", "replay real-time factor, whole process"),
             ("startup", "first estimate, cold numba cache")]
    targets_default = {"filter step": "<= 2 us/step", "filter vs filterpy UKF": ">= 150x",
                       "NARX step": "<= 0.5 us/sample", "replay real-time factor": ">= 500x",
                       "replay vs bare I/O loop": "<= 1.5x",
                       "live latency p99, sample in -> Zenoh out": "<= 5 ms",
                       "fleet throughput": ">= 100 000 vehicle-steps/s (Zenoh ingest included)",
                       "RSS growth over a 1 h replay": "<= 10 MB", "first estimate, warm": "<= 5 s",
                       "replay real-time factor, whole process": ">= 500x (issue 14)",
                       "first estimate, cold numba cache": "<= 5 s (issue 14)"}
    by = {res.case: res for res in results}
    out = []
    for case, what in order:
        res = by.get(case)
        t = next((t for t in res.targets if t.what == what), None) if res is not None else None
        if t is None:
            why = "not run" if res is None else (res.reason or res.status)
            t = Target(what, targets_default[what], f"not measured ({why[:80]})", None)
        out.append(t)
    return out


def _status(t: Target) -> str:
    return "-" if t.met is None else ("met" if t.met else "MISSED")


def _mode_note(quick: bool) -> str:
    if not quick:
        return ""
    if _MODE["tiny"]:
        return " (TINY smoke-test sizes: figures NOT meaningful)"
    return " (quick mode: small inputs, short runs)"


def markdown(results: Sequence[CaseResult], command: str, quick: bool, total_s: float) -> str:
    m = machine_info()
    L = ["# Benchmarks", "",
         "<!-- Written by tools/bench.py --out docs/BENCHMARKS.md (make bench); do not edit by hand: "
         "rerun the tool. -->", "",
         f"Command: `{command}`{_mode_note(quick)}; "
         f"written {time.strftime('%Y-%m-%d %H:%M:%S %Z')}, {total_s:.0f} s.", "",
         "Every figure is a rate or a ratio against a reference measured in the same run "
         "(EVALUATION.md section 5); absolute times are only meaningful next to their reference.", "",
         "## Machine", "", "| | |", "|---|---|"]
    L += [f"| {k} | {v} |" for k, v in m.items()]
    L += ["", "## Targets (issues 6 and 14) and where we stand", "", "| what | target | measured | status |",
          "|---|---|---|---|"]
    L += [f"| {t.what} | {t.target} | {t.measured} | {_status(t)} |" for t in targets_of(results)]
    L += ["", "## Figures", ""]
    for res in results:
        L.append(f"### {res.title} (`--case {res.case}`, {res.wall_s:.1f} s)")
        L.append("")
        if res.status != "ok":
            L.append(("**Not available yet**: " if res.status == "unavailable" else "**Error**: ") + res.reason)
            L.append("")
            continue
        L += ["| figure | value | unit | reference (same run) | ratio |", "|---|---:|---|---|---|"]
        for r in res.rows:
            L.append(f"| {r.name} | {_fmt(r.value)} | {r.unit} | {r.ref} | "
                     f"{'' if r.ratio is None else _fmt(r.ratio) + ' (' + r.ratio_text + ')'} |")
        L.append("")
        for n in res.notes:
            L += [f"- {n}"]
        if res.notes:
            L.append("")
        if res.extra_md:
            L += res.extra_md + [""]
    payload = {"command": command, "quick": quick, "machine": m,
               "cases": {res.case: {"status": res.status, "reason": res.reason, "wall_s": res.wall_s,
                                    "figures": res.figures()} for res in results}}
    L += [f"<!-- bench-json {json.dumps(payload, default=float, allow_nan=True)} -->", ""]
    return "\n".join(L)


def read_json(md_text: str) -> dict[str, Any]:
    """The machine-readable figures embedded in a BENCHMARKS.md written by this tool."""
    start = md_text.index("<!-- bench-json ") + len("<!-- bench-json ")
    return json.loads(md_text[start:md_text.index(" -->", start)])


def build_parser(prog: str = "tools/bench.py") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="roadstream speed benchmarks (issue 6)")
    add_arguments(ap)
    return ap


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The bench options of tools/bench.py."""
    ap.add_argument("--quick", action="store_true", help="small inputs: every case in a few seconds")
    ap.add_argument("--case", action="append", choices=list(CASES), metavar="NAME",
                    help=f"run only this case (repeatable): {', '.join(CASES)}")
    ap.add_argument("--out", help="markdown report to write (the Makefile's `make bench` writes docs/BENCHMARKS.md); "
                    "required unless --no-write")
    ap.add_argument("--tiny", action="store_true",
                    help="smoke-test sizes (the unit test): every code path, figures not meaningful")
    ap.add_argument("--no-write", action="store_true", help="print the table only")
    ap.add_argument("--readme", action="store_true", help="also rewrite README.md's speed table from the "
                    "report (--out); alone with --readme-only, without running anything")
    ap.add_argument("--readme-only", action="store_true", help="only rewrite README.md's speed table from --out")


README_START, README_END = "<!-- bench-table: tools/bench.py --readme -->", "<!-- /bench-table -->"


def readme_table(fig: Mapping[str, Mapping[str, Any]]) -> str:
    """README's speed summary from a report's bench-json figures (every case of a full run)."""
    def f(case: str, name: str) -> float:
        return float(fig.get(case, {}).get("figures", {}).get(name, math.nan))

    rows = [
        ("SCKF filter step (compiled)", f"{f('filter', 'compiled SCKF (5 states)'):.2f} us",
         f"{f('filter', 'filterpy UKF, alpha 1 beta 0 kappa 0 (5 states) [ratio]'):.0f}x faster than filterpy's UKF, "
         f"{f('filter', 'numpy SCKF (5 states) [ratio]'):.0f}x the numpy SCKF"),
        ("NARX step", f"{f('narx', 'narx_run'):.2f} us", ""),
        ("replay, MCAP in -> MCAP out (1 h of drive)", f"{f('replay', 'replay real-time factor'):.0f}x real time",
         f"{f('replay', 'replay [ratio]'):.2f}x the wall time of a bare loop doing the same I/O with the mcap "
         f"library ({f('replay', 'bare I/O loop (mcap library) real-time factor'):.0f}x real time); "
         f"{f('replay', 'replay vs the same bare loop on roadstream' + chr(39) + 's codec'):.1f}x that loop on "
         f"roadstream's own codec"),
        ("live, sample in -> Zenoh out", f"p50 {f('live', 'input -> Zenoh p50'):.1f} ms, p99 "
         f"{f('live', 'input -> Zenoh p99'):.1f} ms",
         "bare Zenoh on the same link: one-way p99 "
         f"{f('live', 'bare Zenoh one-way p99 (same link, same processes)'):.1f} ms"),
        ("fleet kernel (1000 vehicles side by side)",
         f"{f('fleet', 'N=1000 (sckf_run_batched) throughput') / 1e6:.2f} M vehicle-steps/s",
         f"{f('fleet', 'N=1000 (N x sckf_run) throughput [ratio]'):.0f}x separate per-vehicle calls"),
        ("fleet-ingest, Zenoh in and out, 1000 vehicles at 100 Hz",
         f"{f('fleet', 'N=1000 end to end (roadstream fleet-ingest, Zenoh in and out)'):,.0f} vehicle-steps/s",
         f"{f('fleet', 'N=1000 end to end, ingest CPU per vehicle-step'):.1f} us CPU per vehicle-step on one core"),
        ("start-up to the first estimate", f"{f('startup', 'first estimate, warm numba cache'):.1f} s warm, "
         f"{f('startup', 'first estimate, cold numba cache'):.1f} s cold", ""),
        ("memory, 1 h replay", f"+{f('memory', 'RSS growth over the run'):.1f} MB",
         "a second 1 h replay in the same process: "
         f"+{f('memory', 'RSS growth over a second replay, same process'):.1f} MB"),
    ]
    out = ["| what | measured | reference, same run |", "|---|---|---|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(out)


def write_readme_table(report: Path, readme: Path) -> None:
    text = report.read_text()
    m = re.search(r"<!-- bench-json (.*) -->", text)
    if m is None:
        raise SystemExit(f"{report}: no bench-json block")
    from roadstream.report import rewrite_marked

    rewrite_marked(readme, README_START, README_END, readme_table(json.loads(m.group(1))["cases"]))


def run_from_args(args: argparse.Namespace, command: str) -> int:
    if not args.out and (args.readme_only or args.readme or not args.no_write):
        raise SystemExit("tools/bench.py: give --out FILE.md (make bench writes docs/BENCHMARKS.md), or --no-write")
    if args.readme_only:
        write_readme_table(Path(args.out), REPO / "README.md")
        print(f"wrote README.md's speed table from {args.out}", file=sys.stderr)
        return 0
    names = args.case or list(CASES)
    _MODE["tiny"] = bool(args.tiny)
    _MODE["quick"] = bool(args.quick or args.tiny)
    if args.tiny:
        args.quick = True
    t0 = time.perf_counter()
    results = run_cases(names, args.quick, echo=lambda s: print(s, file=sys.stderr, flush=True))
    total = time.perf_counter() - t0
    print(table_text(results))
    print()
    for t in targets_of([r for r in results]):
        print(f"target  {t.what:<42} {t.target:<24} {t.measured:<48} {_status(t)}")
    if not args.no_write:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(markdown(results, command, args.quick, total))
        print(f"\nwrote {out}", file=sys.stderr)
        if args.readme:
            write_readme_table(out, REPO / "README.md")
            print("wrote README.md's speed table", file=sys.stderr)
    return 1 if any(r.status == "error" for r in results) else 0


def main(argv: Sequence[str] | None = None, prog: str = "tools/bench.py") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(prog).parse_args(argv)
    return run_from_args(args, " ".join(["python", prog] + argv))


if __name__ == "__main__":
    sys.exit(main())
