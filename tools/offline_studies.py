#!/usr/bin/env python3
"""Offline studies of gaps and identification (roadstream issue 13, item 4), as documented in docs/.

The figures of docs/RELIABILITY.md ("Complementary inverse, wired") and docs/identification.md ("Filled
samples", "Off the tick"). Times on the 2-core machine, cached recordings, under load:

    .venv/bin/python tools/offline_studies.py inverse                  # dev cars 600000, 600001 (~10 s)
    .venv/bin/python tools/offline_studies.py idgaps                   # dev cars 600000-600009 (~30 s)
    .venv/bin/python tools/offline_studies.py apply-delay              # P4, P2, P2 with ms +30 % (~10-30 s)
    .venv/bin/python tools/offline_studies.py inverse --json out/inverse.json

Population cars (``inverse``, ``idgaps``) are development seeds only (600 000-600 999, as tools/iri_study.py:
the evaluation sets 900 000.. and 770 000.. are refused). Their recordings come from tools/iri_study.py's cache
(``--cache``, default /tmp/iri_cache: ``car_SEED/input.mcap``, the drive of tools/population/ through its
sensors); a missing one is generated there (the truth simulation: about 1 min per car). ``--duration D``
(with ``--lead-s``) generates a shorter drive instead (``input_Ds_leadLs.mcap``; the smoke test's tiny input).

Degradation (``--null``, ``--late``, ``--channels``): tools/gap_study.py's, the same random stream per car
(``inverse`` nulls a_u only by default, the documented "2 % null a_u"; ``idgaps`` both channels, as gap_study).
The recording is delivered in arrival order, in batches of ``--batch-ms`` of arrival time (1000 ms: the
estimates are bit-identical whatever the batch boundaries, docs/RELIABILITY.md "Determinism", and the same
figures came out with tools/gap_study.py's 10 ms, which costs 40x the time), through the resampler
(config/replay.yaml's ``align`` stage, 6-point Lagrange interpolation and fill, the ``filled`` mask), and its
output is captured.

``inverse``: the road inverse kernel (roadstream/kernels/road_inverse.py) run on the captured resampler output,
as the NARX stage runs it (reset at a ``gap`` row; the sample k + 1 output is the road at row k), with the car and
force law that online identification (roadstream/kernels/online_id.py, the stages' settings) ends with on the
*clean* capture, used from the first sample. Printed per car: the in-band R^2 (tools/population/scoring.py
``score_estimate``, M2) of the plain inverse clean and degraded, of the complementary mode (``blend_hz``) on the
degraded capture (gated: it opens at the first filled a_u sample), of the mode always on (``blend_always``) on the
clean capture (its cost to clean input) and of the mode always on with the paper's nominal force law instead of
the identified one.

``idgaps``: online identification on the clean and on the degraded capture: the degraded one with the resampler's
``filled`` mask passed (identify(..., filled=): refill_unsprung) and without it (as before the mask existed). Per
car: the first window (at ``--identify-s``, 30 s: the stages' first run) accepted or not (``ok``: the fit's own
gate) and its ks_l/ms, cs_l/ms and kt/mu errors against the truth; then the counts and mean errors.

``apply-delay``: the shipped replay graph (tools/gap_study.py's run) on roadstream's own scenario drives (P4, P2,
and P2 driven by a car 30 % heavier in ms than the vehicle file says), once per ``identify_apply_delay_s``
(3 s, the default: the fit applied 3 s after it falls due; 0: applied at n), and the in-band R^2 (M2,
roadstream.analysis.metrics.m2_inband) of the fused, NARX-stage and PASCKF estimates. Scenario seeds are
roadstream's simulator's (not the population's), so the development-seed rule does not apply to them.

Every sub-command prints a markdown table; ``--json`` writes all figures.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.gap_study import (  # noqa: E402
    REPLAY,
    SOURCES,
    Arrivals,
    ArrivalSource,
    Degradation,
    recording_arrivals,
    run_graph,
)
from tools.iri_study import CACHE, parse_seeds  # noqa: E402

VEHICLE = REPO / "config" / "vehicle.yaml"  # the replay graph's vehicle file (what the chain is told)
DEGRADE_STREAM = 77  # tools/gap_study.py's random stream of the degradation
FS = 100.0


# ------------------------------------------------------------------------------------------ inputs


def _recording_path(cache: Path, seed: int, duration_s: float | None, lead_s: float) -> Path:
    from tools.population.drives import LEAD_S

    if duration_s is None and lead_s == LEAD_S:
        return cache / f"car_{seed}" / "input.mcap"  # tools/iri_study.py's name: the drawn drive
    d = "drawn" if duration_s is None else f"{duration_s:g}s"
    return cache / f"car_{seed}" / f"input_{d}_lead{lead_s:g}s.mcap"


def population_drive(seed: int, cache: Path, duration_s: float | None, lead_s: float) -> tuple[Any, Any, Any]:
    """(recording, truth for scoring, plan) of development car ``seed``: read from the cache, generated if absent."""
    from roadstream.io.mcap_io import read_columns
    from tools.population.cars import car_params
    from tools.population.drives import drive_plan, plan_road, rng_for

    plan = drive_plan(seed, duration_s, lead_s)
    path = _recording_path(cache, seed, duration_s, lead_s)
    if not path.is_file():
        from tools.population.sensors import measure, write_mcap
        from tools.population.truth import simulate

        print(f"offline_studies: generating {path} (the truth simulation)", file=sys.stderr, flush=True)
        truth = simulate(car_params(seed), plan_road(plan), plan.speed, plan.duration_s, plan.lead_s)
        rec = measure(truth, plan.sensors, rng_for(seed, 4), plan.duration_s)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        write_mcap(rec, tmp, {"seed": str(seed), "tool": "tools/offline_studies.py"})
        tmp.replace(path)
    sus = read_columns(path, "/vehicle/suspension", ["acc_sprung", "acc_unsprung"])
    spd = read_columns(path, "/vehicle/speed", ["speed"])
    gps = read_columns(path, "/vehicle/gps", ["latitude", "longitude", "altitude"])
    rec = SimpleNamespace(acc_t_ns=sus["t_ns"], acc_sprung=sus["acc_sprung"], acc_unsprung=sus["acc_unsprung"],
                          speed_t_ns=spd["t_ns"], speed=spd["speed"], gps_t_ns=gps["t_ns"],
                          latitude=gps["latitude"], longitude=gps["longitude"], altitude=gps["altitude"])
    truth = SimpleNamespace(road=plan_road(plan), speed=plan.speed)  # all score_estimate reads of the truth
    return rec, truth, plan


def capture(arr: Arrivals, overrides: list[str] | None = None) -> tuple[Any, dict[str, int]]:
    """The resampler's output rows (config/replay.yaml's ``align`` stage) on ``arr``, and its issue counters."""
    from roadstream.core.graph import InputSpec, StageSpec, compile_graph, load_graph
    from roadstream.core.runtime import Runtime

    key = f"offline_studies_{id(arr)}"
    SOURCES[key] = arr
    try:
        spec = replace(load_graph(REPLAY, fast=True, overrides=overrides or None), zenoh=None)
        stages = []
        for s in spec.stages:
            if s.plugin in ("recording", "mcap_source", "can_source", "csv_source"):
                stages.append(replace(s, plugin="gap_study_source", params={"key": key}))
            elif s.plugin == "resampler":
                stages.append(s)
                align = s.id
        stages.append(StageSpec("_align", "memory_sink", {}, (InputSpec("in", align, "out", 1000, "block"),)))
        rt = Runtime(compile_graph(replace(spec, stages=tuple(stages)), preloaded={"gap_study_source": ArrivalSource}),
                     warmup=False, status_stream=io.StringIO())
        summary = rt.run()
        if not summary.ok:
            raise RuntimeError(summary.format())
        return rt.stage("_align").result(), dict(getattr(rt.stage(align), "issues", {}))  # type: ignore[attr-defined]
    finally:
        SOURCES.pop(key, None)


def captures(rec: Any, seed: int, deg: Degradation, batch_ms: float) -> dict[str, tuple[Any, dict[str, int]]]:
    from tools.population.drives import rng_for

    return {name: capture(recording_arrivals(rec, d, rng_for(seed, DEGRADE_STREAM), batch_ms))
            for name, d in (("clean", None), ("degraded", deg))}


def nominal_vehicle() -> Any:
    from roadstream.physics.vehicle import VehicleParams

    return VehicleParams.from_yaml(VEHICLE)


def online_params(first_s: float, apply_delay_s: float = 0.0) -> Any:
    """The stages' identification settings (roadstream/stages/pasckf.py IdentifyParams, online_id_params)."""
    from roadstream.kernels.online_id import OnlineIdParams
    from roadstream.stages.pasckf import FilterParams

    p = FilterParams()
    return OnlineIdParams(first_s=first_s, window_s=max(p.identify_window_s, first_s), every_s=p.identify_every_s,
                          antialias_hz=p.identify_antialias_hz, noise_sigma=None if p.sigma_acc_auto else p.sigma_acc,
                          apply_delay_s=apply_delay_s)


def online_runs(cap: Any, first_s: float, with_mask: bool) -> tuple[Any, list[tuple[int, Any, bool]]]:
    """online_id_step over the whole capture in one pass: (final state, events (offset, result, accepted))."""
    from roadstream.kernels.online_id import online_id_init, online_id_step

    params = online_params(first_s)
    filled = cap["filled"] if with_mask and "filled" in cap else None
    return online_id_step(params, online_id_init(params), cap["acc_sprung"], cap["acc_unsprung"], nominal_vehicle(),
                          filled=filled)


def _finite(x: Any) -> float | None:
    return float(x) if x is not None and isinstance(x, (int, float)) and math.isfinite(x) else None


def _f(x: Any, nd: int = 3) -> str:
    return "-" if _finite(x) is None else f"{x:.{nd}f}"


# ----------------------------------------------------------------------------------------- inverse


def run_inverse(cap: Any, car: tuple[float, float], params: Any, law: Any = None, mask: bool = False) -> np.ndarray:
    """The road inverse on the capture as the NARX stage runs it: one state, reset at each ``gap`` row."""
    from roadstream.kernels.road_inverse import road_inverse_init, road_inverse_run

    n = len(cap)
    gap = cap["gap"] if "gap" in cap else np.zeros(n)
    bounds = sorted({0, n, *np.flatnonzero(gap > 0).tolist()})
    out = []
    for i0, i1 in zip(bounds[:-1], bounds[1:], strict=True):
        filled = cap["filled"][i0:i1] if mask else None
        _, y = road_inverse_run(params, road_inverse_init(params), cap["acc_sprung"][i0:i1],
                                cap["acc_unsprung"][i0:i1], car, filled=filled, law=law)
        out.append(y)
    return np.concatenate(out) if out else np.zeros(0)


def inband_r2(cap: Any, y: np.ndarray, truth: Any, duration_s: float) -> float | None:
    """M2 of the inverse output: sample k + 1 is the road at row k (measurement_delay 1, the NARX stage's)."""
    from tools.population.scoring import score_estimate
    from tools.population.sensors import EPOCH_NS

    s = score_estimate(cap.t_ns[:-1], y[1:], truth, EPOCH_NS, duration_s)
    return _finite((s.get("inband") or {}).get("r2"))


def study_inverse_car(seed: int, args: argparse.Namespace, deg: Degradation) -> dict[str, Any]:
    from roadstream.kernels.road_inverse import RoadInverseParams, suspension_law
    from tools.population.cars import car_params, truth_ratios

    t0 = time.perf_counter()
    rec, truth, plan = population_drive(seed, Path(args.cache), args.duration, args.lead_s)
    caps = captures(rec, seed, deg, args.batch_ms)
    clean, degr = caps["clean"][0], caps["degraded"][0]
    state, events = online_runs(clean, args.identify_s, with_mask=True)
    cur = state.current
    row: dict[str, Any] = {"seed": seed, "drive": plan.describe(), "runs": state.runs, "accepted": state.switches,
                           "law_accepted": cur is not None}
    if cur is None:  # none accepted (a short drive): the last fit, refused by its own gate, flagged in the table
        cur = next((res for _o, res, _a in reversed(events) if res is not None), None)
    if cur is None:
        row["error"] = "no identification on the clean capture"
        return row
    co = cur.coefficients
    car = (co["ms/mu"], co["kt/mu"])
    law, nominal_law = suspension_law(cur), suspension_law(None)
    tr = truth_ratios(car_params(seed))
    row["law_error"] = {k: co[k] / tr[k] - 1.0 for k in ("ks_l/ms", "cs_l/ms", "kt/mu", "ms/mu")}
    row["cs_a_sign_right"] = bool(np.sign(co["cs_a/ms"]) == np.sign(tr["cs_a/ms"]))
    row["filled_unsprung"] = int(np.count_nonzero(degr["filled"].astype(np.int64) & 2))
    row["filled_sprung"] = int(np.count_nonzero(degr["filled"].astype(np.int64) & 1))
    row["gaps"] = int(np.count_nonzero(degr["gap"] > 0)) if "gap" in degr else 0
    dur = plan.duration_s
    plain = RoadInverseParams()
    row["plain_clean"] = inband_r2(clean, run_inverse(clean, car, plain), truth, dur)
    row["plain_degraded"] = inband_r2(degr, run_inverse(degr, car, plain), truth, dur)
    row["blend"] = {}
    for hz in args.blend_hz:
        gated = RoadInverseParams(blend_hz=hz)
        always = RoadInverseParams(blend_hz=hz, blend_always=True)
        row["blend"][f"{hz:g}"] = {
            "degraded": inband_r2(degr, run_inverse(degr, car, gated, law, mask=True), truth, dur),
            "clean_gated": inband_r2(clean, run_inverse(clean, car, gated, law, mask=True), truth, dur),
            "clean_always": inband_r2(clean, run_inverse(clean, car, always, law), truth, dur),
            "clean_always_nominal_law": inband_r2(clean, run_inverse(clean, car, always, nominal_law), truth, dur),
            "degraded_nominal_law": inband_r2(degr, run_inverse(degr, car, gated, nominal_law, mask=True), truth,
                                              dur),
        }
    row["seconds"] = time.perf_counter() - t0
    return row


def _loss(a: Any, b: Any) -> float | None:
    return None if _finite(a) is None or _finite(b) is None else float(a) - float(b)


def report_inverse(rows: list[dict[str, Any]]) -> str:
    lines = ["| car | drive | law identified (ks_l/ms, cs_l/ms, kt/mu error; cs_a sign) | filled a_u / a_s "
             "| plain inverse clean -> degraded (loss) | blend Hz | blend, degraded (loss) "
             "| blend always on, clean (cost) | same, paper's nominal law (cost) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['seed']} | {r['drive']} | {r['error']} | | | | | | |")
            continue
        e = r["law_error"]
        law = (f"{100 * e['ks_l/ms']:+.1f} %, {100 * e['cs_l/ms']:+.1f} %, {100 * e['kt/mu']:+.1f} %; "
               f"{'right' if r['cs_a_sign_right'] else 'wrong'}" + ("" if r["law_accepted"] else "; refused fit"))
        pc, pd = r["plain_clean"], r["plain_degraded"]
        for hz, b in r["blend"].items():
            lines.append(
                f"| {r['seed']} | {r['drive']} | {law} | {r['filled_unsprung']} / {r['filled_sprung']} "
                f"| {_f(pc, 4)} -> {_f(pd, 4)} ({_f(_loss(pc, pd), 4)}) | {hz} "
                f"| {_f(b['degraded'], 4)} ({_f(_loss(pc, b['degraded']), 4)}) "
                f"| {_f(b['clean_always'], 4)} ({_f(_loss(pc, b['clean_always']), 4)}) "
                f"| {_f(b['clean_always_nominal_law'], 4)} ({_f(_loss(pc, b['clean_always_nominal_law']), 4)}) |")
    lines.append("\nLosses and costs: in-band R^2 below the plain inverse on the clean capture. Gated blend on the "
                 "clean capture: " + ", ".join(
                     f"{r['seed']} {'bit-identical' if r['blend_gated_clean_identical'] else 'differs'}"
                     for r in rows if "blend_gated_clean_identical" in r))
    return "\n".join(lines)


def cmd_inverse(args: argparse.Namespace, deg: Degradation, seeds: list[int]) -> dict[str, Any]:
    rows = []
    for s in seeds:
        row = study_inverse_car(s, args, deg)
        if "blend" in row:  # on clean input the gated mode never opens: the plain inverse, to the bit
            row["blend_gated_clean_identical"] = all(
                b["clean_gated"] == row["plain_clean"] for b in row["blend"].values())
        rows.append(row)
        print(f"car {s}: plain {_f(row.get('plain_clean'), 4)} -> {_f(row.get('plain_degraded'), 4)}",
              file=sys.stderr, flush=True)
    print(report_inverse(rows))
    return {"cars": rows}


# ----------------------------------------------------------------------------------------- idgaps


def _first_fit(events: list[tuple[int, Any, bool]]) -> dict[str, Any]:
    if not events:
        return {"ran": False}
    _off, res, _acc = events[0]
    if res is None:
        return {"ran": True, "ok": False, "skipped": True}
    return {"ran": True, "ok": bool(res.ok), "coefficients": {k: float(v) for k, v in res.coefficients.items()},
            "stderr": {k: float(v) for k, v in res.coef_stderr.items()}, "notes": list(res.notes)}


def _errors(fit: dict[str, Any], tr: dict[str, float]) -> dict[str, float]:
    co = fit.get("coefficients") or {}
    return {k: co[k] / tr[k] - 1.0 for k in ("ks_l/ms", "cs_l/ms", "kt/mu") if k in co}


def study_idgaps_car(seed: int, args: argparse.Namespace, deg: Degradation) -> dict[str, Any]:
    from tools.population.cars import car_params, truth_ratios

    t0 = time.perf_counter()
    rec, _truth, plan = population_drive(seed, Path(args.cache), args.duration, args.lead_s)
    caps = captures(rec, seed, deg, args.batch_ms)
    tr = truth_ratios(car_params(seed))
    row: dict[str, Any] = {"seed": seed, "drive": plan.describe()}
    for name, cap, mask in (("clean", caps["clean"][0], True), ("unmasked", caps["degraded"][0], False),
                            ("masked", caps["degraded"][0], True)):
        state, events = online_runs(cap, args.identify_s, with_mask=mask)
        fit = _first_fit(events)
        fit["error"] = _errors(fit, tr)
        fit["windows"] = len(events)
        fit["windows_ok"] = sum(1 for _o, r, _a in events if r is not None and r.ok)
        row[name] = fit
    row["filled_unsprung"] = int(np.count_nonzero(caps["degraded"][0]["filled"].astype(np.int64) & 2))
    row["seconds"] = time.perf_counter() - t0
    return row


def _fit_cell(f: dict[str, Any]) -> str:
    if not f.get("ran"):
        return "no window"
    if f.get("skipped"):
        return "skipped"
    e = f["error"]
    return (f"{'accepted' if f['ok'] else 'refused'} (ks_l/ms {100 * e['ks_l/ms']:+.2f} %, "
            f"cs_l/ms {100 * e['cs_l/ms']:+.2f} %, kt/mu {100 * e['kt/mu']:+.1f} %)")


def report_idgaps(rows: list[dict[str, Any]], identify_s: float) -> str:
    lines = [f"First window (at {identify_s:g} s):",
             "", "| car | drive | filled a_u | clean | degraded, without the mask | degraded, with the mask |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['drive']} | {r['filled_unsprung']} | {_fit_cell(r['clean'])} "
                     f"| {_fit_cell(r['unmasked'])} | {_fit_cell(r['masked'])} |")
    lines.append("")
    lines.append("| | accepted (first window) | all windows ok | ks_l/ms error mean | abs. ks_l/ms error mean "
                 "| cs_l/ms error mean | kt/mu error mean |")
    lines.append("|---|---|---|---|---|---|---|")
    for name, title in (("clean", "clean"), ("unmasked", "degraded, without the mask"),
                        ("masked", "degraded, with the mask")):
        s = summary_idgaps(rows, name)
        lines.append(f"| {title} | {s['accepted']} of {s['cars']} | {s['windows_ok']} of {s['windows']} "
                     f"| {_pct(s['ks_l/ms'])} | {_pct(s['abs_ks_l/ms'])} | {_pct(s['cs_l/ms'])} "
                     f"| {_pct(s['kt/mu'])} |")
    lines.append("\nError means over the cars whose first window gave a fit (accepted or not).")
    return "\n".join(lines)


def _pct(x: Any) -> str:
    return "-" if _finite(x) is None else f"{100 * x:+.2f} %"


def summary_idgaps(rows: list[dict[str, Any]], name: str) -> dict[str, Any]:
    fits = [r[name] for r in rows]
    errs = [f["error"] for f in fits if f.get("error")]

    def mean(k: str, absolute: bool = False) -> float | None:
        v = [abs(e[k]) if absolute else e[k] for e in errs if k in e]
        return float(np.mean(v)) if v else None

    return {"cars": len(fits), "accepted": sum(1 for f in fits if f.get("ok")),
            "windows": sum(f["windows"] for f in fits), "windows_ok": sum(f["windows_ok"] for f in fits),
            "ks_l/ms": mean("ks_l/ms"), "abs_ks_l/ms": mean("ks_l/ms", True), "cs_l/ms": mean("cs_l/ms"),
            "kt/mu": mean("kt/mu")}


def cmd_idgaps(args: argparse.Namespace, deg: Degradation, seeds: list[int]) -> dict[str, Any]:
    rows = []
    for s in seeds:
        rows.append(study_idgaps_car(s, args, deg))
        r = rows[-1]
        print(f"car {s}: clean {r['clean'].get('ok')}, without mask {r['unmasked'].get('ok')}, "
              f"with mask {r['masked'].get('ok')}", file=sys.stderr, flush=True)
    print(report_idgaps(rows, args.identify_s))
    return {"cars": rows, "summary": {n: summary_idgaps(rows, n) for n in ("clean", "unmasked", "masked")}}


# ------------------------------------------------------------------------------------- apply-delay

DRIVES = {  # name: (scenario, truth sprung-mass scale: the car driven is this much heavier than the file says)
    "P4": ("P4", None),
    "P2": ("P2", None),
    "P2-load30": ("P2", 1.3),
}


def scenario_drive(name: str, seed: int, duration_s: float) -> Any:
    from roadstream.physics.vehicle import VehicleParams
    from roadstream.scenarios import get_scenario, simulate

    scen, load = DRIVES[name]
    truth_vehicle = None if load is None else VehicleParams().scaled(ms=load)
    return simulate(get_scenario(scen), seed=seed, duration_s=duration_s, truth_vehicle=truth_vehicle)


def drive_arrivals(drive: Any, batch_ms: float) -> Arrivals:
    rec = SimpleNamespace(acc_t_ns=drive.t_ns, acc_sprung=drive.suspension["acc_sprung"],
                          acc_unsprung=drive.suspension["acc_unsprung"], speed_t_ns=drive.speed_t_ns,
                          speed=drive.speed, gps_t_ns=drive.gps_t_ns, latitude=drive.gps["latitude"],
                          longitude=drive.gps["longitude"], altitude=drive.gps["altitude"])
    return recording_arrivals(rec, None, np.random.default_rng(0), batch_ms)


def drive_r2(drive: Any, t_ns: np.ndarray, z: np.ndarray) -> float | None:
    """M2 of an estimate (rows at the drive's sample instants) against the drive's truth."""
    from roadstream.analysis.metrics import m2_inband

    idx = np.searchsorted(drive.t_ns, t_ns)
    ok = (idx < drive.t_ns.size) & np.isfinite(z)
    ok[ok] &= drive.t_ns[idx[ok]] == t_ns[ok]
    if ok.sum() < 200:
        return None
    i = idx[ok]
    return _finite(m2_inband(drive.truth["distance"][i], drive.truth["elevation"][i], np.asarray(z, float)[ok]).r2)


ESTIMATES = {"fused": "elevation", "narx": "narx_elevation", "pasckf": "pasckf_elevation"}


def cmd_apply_delay(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    for name in args.drives:
        drive = scenario_drive(name, args.seed, args.duration)
        row: dict[str, Any] = {"drive": name, "seed": args.seed, "duration_s": drive.duration_s, "runs": {}}
        for delay in args.delays:
            over = list(args.overrides) + [f"{st}.identify_apply_delay_s={delay:g}" for st in ("narx", "pasckf")]
            if args.identify_s is not None:
                over += [f"{st}.identify_s={args.identify_s:g}" for st in ("narx", "pasckf")]
            res = run_graph(drive_arrivals(drive, args.batch_ms), over)
            est = res.estimate
            row["runs"][f"{delay:g}"] = {
                **{k: drive_r2(drive, est.t_ns, est[c]) for k, c in ESTIMATES.items()},
                "identification": {k: v for k, v in res.identification.items() if k != "current"},
                "seconds": res.seconds}
        rows.append(row)
        print(f"{name}: " + ", ".join(f"delay {d}: fused {_f(r['fused'], 4)}" for d, r in row["runs"].items()),
              file=sys.stderr, flush=True)
    print(report_apply_delay(rows, args.delays))
    return {"drives": rows}


def report_apply_delay(rows: list[dict[str, Any]], delays: list[float]) -> str:
    ref = f"{delays[-1]:g}"
    head = " | ".join(f"delay {d:g} s: fused / NARX / PASCKF" for d in delays)
    lines = [f"| drive | {head} | largest difference to delay {ref} | identification (PASCKF stage) |",
             "|---|" + "---|" * len(delays) + "---|---|"]
    worst_all = 0.0
    for r in rows:
        cells = []
        diffs = []
        for d in delays:
            x = r["runs"][f"{d:g}"]
            cells.append(" / ".join(_f(x[k], 4) for k in ESTIMATES))
            for k in ESTIMATES:
                a, b = x[k], r["runs"][ref][k]
                if _finite(a) is not None and _finite(b) is not None:
                    diffs.append(abs(a - b))
        worst = max(diffs, default=float("nan"))
        worst_all = max(worst_all, worst) if math.isfinite(worst) else worst_all
        ident = "; ".join(f"delay {d}: {x['identification']['accepted']}/{x['identification']['runs']} accepted"
                          for d, x in r["runs"].items())
        lines.append(f"| {r['drive']} (seed {r['seed']}, {r['duration_s']:.0f} s) | " + " | ".join(cells)
                     + f" | {_f(worst, 4)} | {ident} |")
    lines.append(f"\nlargest in-band R^2 difference over all drives and estimates: {worst_all:.4f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- CLI


def _floats(text: str) -> list[float]:
    out = [float(x) for x in text.split(",") if x.strip()]
    if not out or not all(math.isfinite(x) for x in out):
        raise argparse.ArgumentTypeError(f"expected a comma list of numbers, got {text!r}")
    return out


def _population_args(p: argparse.ArgumentParser, seeds: str, channels: str) -> None:
    p.add_argument("--seeds", default=seeds, help=f"LO:HI (HI excl.), SEED or a comma list; 600000..600999 only "
                   f"(default {seeds})")
    p.add_argument("--cache", default=str(CACHE), help="the recordings' cache (tools/iri_study.py's)")
    p.add_argument("--duration", type=float, default=None,
                   help="generate a drive of this many seconds instead of the drawn one (tiny runs)")
    p.add_argument("--lead-s", type=float, default=10.0, help="the truth's lead-in when generating, s")
    p.add_argument("--null", type=float, default=0.02, help="fraction of null values per acceleration channel")
    p.add_argument("--late", type=float, default=0.0, help="fraction of suspension samples delivered late")
    p.add_argument("--late-ms", type=float, default=25.0, help="how late, ms")
    p.add_argument("--channels", default=channels, help=f"channels that get null values (default {channels})")
    p.add_argument("--identify-s", type=float, default=30.0,
                   help="online identification's first run, s (the stages' identify_s)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", default=None, help="write all figures here")
    common.add_argument("--batch-ms", type=float, default=1000.0,
                        help="delivery batches, ms of arrival time (default 1000; the outputs do not depend on it, "
                        "10, the live graphs' batch, takes 40x longer)")
    sub = p.add_subparsers(dest="what", required=True)
    inv = sub.add_parser("inverse", parents=[common],
                         help="the complementary road inverse offline (docs/RELIABILITY.md)")
    _population_args(inv, "600000,600001", "acc_unsprung")
    inv.add_argument("--blend-hz", type=_floats, default=[8.0], help="crossovers, comma list (default 8)")
    idg = sub.add_parser("idgaps", parents=[common], help="identification on filled samples (docs/identification.md)")
    _population_args(idg, "600000:600010", "acc_sprung,acc_unsprung")
    ad = sub.add_parser("apply-delay", parents=[common],
                        help="the cost of identify_apply_delay_s (docs/identification.md)")
    ad.add_argument("--drives", default=",".join(DRIVES), help=f"comma list of {', '.join(DRIVES)}")
    ad.add_argument("--seed", type=int, default=5, help="the scenario drives' seed (roadstream's simulator)")
    ad.add_argument("--duration", type=float, default=70.0, help="drive length, s")
    ad.add_argument("--delays", type=_floats, default=[3.0, 0.0],
                    help="identify_apply_delay_s values; the last is the reference (default 3,0)")
    ad.add_argument("--identify-s", type=float, default=None, help="override the stages' identify_s (both runs)")
    ad.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                    help="override a param of the replay graph (every run), as tools/gap_study.py --set")
    return p


def _check(args: argparse.Namespace) -> tuple[Degradation | None, list[int]]:
    if not (math.isfinite(args.batch_ms) and 0.1 <= args.batch_ms <= 10_000.0):
        raise ValueError(f"--batch-ms must be in [0.1, 10000], got {args.batch_ms}")
    if args.what == "apply-delay":
        args.drives = [d.strip() for d in args.drives.split(",") if d.strip()]
        bad = [d for d in args.drives if d not in DRIVES]
        if bad or not args.drives:
            raise ValueError(f"--drives: unknown {bad}; known: {', '.join(DRIVES)}")
        if not (math.isfinite(args.duration) and 5.0 <= args.duration <= 600.0):
            raise ValueError(f"--duration must be in [5, 600] s, got {args.duration}")
        if any(d < 0 or d > 60 for d in args.delays):
            raise ValueError(f"--delays must lie in [0, 60] s, got {args.delays}")
        if args.identify_s is not None and not (8.0 <= args.identify_s <= 600.0):
            raise ValueError(f"--identify-s must be in [8, 600] s, got {args.identify_s}")
        return None, []
    try:
        seeds = parse_seeds(args.seeds)  # refuses anything outside the development set (iri_study's rule)
    except SystemExit as exc:
        raise ValueError(str(exc).removeprefix("iri_study: ")) from None
    if not 1 <= len(seeds) <= 100:
        raise ValueError(f"--seeds: 1 to 100 cars, got {len(seeds)}")
    if args.duration is not None and not (math.isfinite(args.duration) and 5.0 <= args.duration <= 600.0):
        raise ValueError(f"--duration must be in [5, 600] s, got {args.duration}")
    if not (math.isfinite(args.lead_s) and 1.0 <= args.lead_s <= 30.0):
        raise ValueError(f"--lead-s must be in [1, 30] s, got {args.lead_s}")
    if not (math.isfinite(args.identify_s) and 8.0 <= args.identify_s <= 600.0):
        raise ValueError(f"--identify-s must be in [8, 600] s, got {args.identify_s}")
    if args.what == "inverse" and not all(0 < b < 25.0 for b in args.blend_hz):
        raise ValueError(f"--blend-hz must lie in (0, 25) Hz, got {args.blend_hz}")
    channels = tuple(c.strip() for c in args.channels.split(",") if c.strip())
    bad = [c for c in channels if c not in ("acc_sprung", "acc_unsprung")]
    if bad:
        raise ValueError(f"--channels: unknown channel(s) {bad}; known: acc_sprung, acc_unsprung")
    return Degradation(args.null, args.late, args.late_ms, channels), seeds


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        deg, seeds = _check(args)
    except ValueError as exc:
        print(f"offline_studies: {exc}", file=sys.stderr)
        return 2
    cmd = "tools/offline_studies.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"# {cmd}\n")
    t0 = time.perf_counter()
    if args.what == "inverse":
        assert deg is not None
        out = cmd_inverse(args, deg, seeds)
    elif args.what == "idgaps":
        assert deg is not None
        out = cmd_idgaps(args, deg, seeds)
    else:
        out = cmd_apply_delay(args)
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        doc = {"command": cmd, "degradation": None if deg is None else deg.__dict__, **out}
        Path(args.json).write_text(json.dumps(doc, indent=1, default=float))
    return 0


if __name__ == "__main__":
    from roadstream.core.threads import limit_blas_threads

    limit_blas_threads()  # one BLAS thread, as the roadstream command line (roadstream/core/threads.py)
    sys.exit(main())
