#!/usr/bin/env python3
"""Why the IRI per 100 m is off on population cars (issue 12): signed IRI error and per-band gain by speed.

    .venv/bin/python tools/iri_study.py generate --seeds 600000:600020     # truth + recording + causal chain
    .venv/bin/python tools/iri_study.py analyse  --seeds 600000:600020     # the tables below, from the cache

Development seeds only (600 000-600 999, the population generator of tools/population/, disjoint from
the evaluation sets 900 000.. and 770 000..): the script refuses the evaluation ranges.

``generate`` writes, per seed, ``CACHE/car_SEED/input.mcap`` (the truth drive through the population's
sensors, as tools/evaluate_population.py writes it) and ``causal.mcap`` (config/replay.yaml on it, the
shipped causal graph). ``--rerun`` re-runs only the chain on the cached recordings (for a code change).

``analyse`` scores the fused estimate (/estimate/road) as tools/population/scoring.py does (the estimate
at log time L against the road at the car's true distance at L - epoch, both on one uniform distance grid
of the median step, roadstream.analysis.metrics.m4_iri_error) and prints, by mean speed:

- the signed relative IRI error per 100 m (median, mean, p95 of |.|), and the same against two other
  truths that isolate the parts of the chain: ``truth_lp`` (the true road through the sensors' 4th-order
  40 Hz Butterworth, causal, delay compensated one sample as the chain does) and ``truth_fine``
  (the true road on a 0.05 m grid, not sampled at 100 Hz);
- the amplitude gain per wavelength band, sqrt(P_est / P_truth) and the cross-spectral gain
  Re(P_est,truth) / P_truth (Welch, 100 m segments, on the scoring grid);
- the golden car's sensitivity per band: the share of the truth's IRI^2-proxy (the golden car's
  rectified-slope variance) that each band carries, so a band's gain can be read as an IRI effect.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))  # after PYTHONPATH: PYTHONPATH=TREE runs that tree's roadstream (a patch under test)

CACHE = Path("/tmp/iri_cache")
DEV_LO, DEV_HI = 600_000, 600_999
BANDS_M = ((0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, 16.0), (16.0, 30.0))
SPEED_BINS = ((20.0, 40.0), (40.0, 65.0), (65.0, 90.0))


def parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition(":")
        seeds += list(range(int(lo), int(hi))) if hi else [int(lo)]
    for s in seeds:
        if not DEV_LO <= s <= DEV_HI:
            raise SystemExit(f"iri_study: seed {s} is outside the development set {DEV_LO}..{DEV_HI}")
    return seeds


#: chain variants (``--variant``): per stage id, params merged into config/replay.yaml's; "oracle" also drives
#: the chain with the truth car's vehicle file and no identification (the car known exactly)
VARIANTS: dict[str, dict[str, dict]] = {
    "shipped": {},
    "oracle": {"narx": {"identify_s": 0.0}, "pasckf": {"identify_s": 0.0}},
    "id10": {"narx": {"identify_s": 10.0}, "pasckf": {"identify_s": 10.0}},
    "id10e10": {"narx": {"identify_s": 10.0, "identify_every_s": 10.0},
                "pasckf": {"identify_s": 10.0, "identify_every_s": 10.0}},
    # the shipped chain started from a vehicle file that `roadstream identify --skip 40` wrote from the same
    # drive's data after 40 s (a car identified on an earlier drive; disjoint from the first 33 s scored)
    "carfile": {},
}


def variant_graph(seed: int, variant: str, work: Path) -> Path:
    """config/replay.yaml with the variant's stage params (and, for "oracle", the truth car's vehicle file)."""
    import yaml

    from tools.population.cars import car_params
    from tools.population.chain import CAUSAL_GRAPH

    g = yaml.safe_load(CAUSAL_GRAPH.read_text())
    vehicle = (CAUSAL_GRAPH.parent / g["vehicle"]["params"]).resolve()
    if variant == "oracle":
        vehicle = work / "truth_vehicle.yaml"
        vehicle.write_text(yaml.safe_dump({k: float(v) for k, v in car_params(seed).items()}))
    if variant == "carfile":
        import subprocess

        vehicle = work / "identified_after_40s.yaml"
        proc = subprocess.run([sys.executable, "-m", "roadstream", "identify", str(work / "input.mcap"), "--skip",
                               "40", "--out", str(vehicle)], capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"roadstream identify exited {proc.returncode}: {proc.stderr[-300:]}")
    g["vehicle"]["params"] = str(vehicle)
    for st in g["stages"]:
        st["params"] = {**(st.get("params") or {}), **VARIANTS[variant].get(st["id"], {})}
    path = work / f"graph_{variant}.yaml"
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    return path


TAG = ""  # --tag: a suffix of the output names (the chain of another tree, PYTHONPATH=TREE)


def _out_name(variant: str) -> str:
    return ("causal" if variant == "shipped" else f"causal_{variant}") + (f"_{TAG}" if TAG else "") + ".mcap"


def generate(seed: int, cache: Path, rerun: bool, variant: str = "shipped") -> dict:
    from tools.population.cars import car_params
    from tools.population.chain import CAUSAL_GRAPH, _replay
    from tools.population.drives import drive_plan, plan_road, rng_for
    from tools.population.sensors import measure, write_mcap
    from tools.population.truth import simulate

    work = cache / f"car_{seed}"
    work.mkdir(parents=True, exist_ok=True)
    rec_path = work / "input.mcap"
    info: dict = {"seed": seed}
    if not rec_path.is_file():
        t0 = time.perf_counter()
        car = car_params(seed)
        plan = drive_plan(seed)
        road = plan_road(plan)
        truth = simulate(car, road, plan.speed, plan.duration_s, plan.lead_s)
        rec = measure(truth, plan.sensors, rng_for(seed, 4), plan.duration_s)
        write_mcap(rec, rec_path, {"seed": str(seed), "tool": "tools/iri_study.py"})
        info["truth_s"] = time.perf_counter() - t0
    out = work / _out_name(variant)
    if rerun or not out.is_file():
        t0 = time.perf_counter()
        graph = CAUSAL_GRAPH if variant == "shipped" else variant_graph(seed, variant, work)
        code, log = _replay(rec_path, out, graph)
        info["chain_s"] = time.perf_counter() - t0
        info["chain_exit"] = code
        if code != 0:
            info["chain_log"] = log[-500:]
    return info


# ---------------------------------------------------------------------------------------------- analysis


def _read_estimate(path: Path, topic: str = "/estimate/road") -> tuple[np.ndarray, np.ndarray]:
    from roadstream.io.mcap_io import iter_json_messages

    t, z = [], []
    for _tp, ti, msg in iter_json_messages(path, [topic]):
        t.append(ti)
        e = msg.get("elevation")
        z.append(np.nan if e is None else float(e))
    return np.asarray(t, np.int64), np.asarray(z, float)


def _truth_lp(road, speed, t: np.ndarray, antialias_hz: float = 40.0, order: int = 4,
              phase_s: float | None = None, side: int = 1) -> np.ndarray:
    """The true road through the sensors' low-pass (causal, at 1 kHz from 2 s before), one sample (10 ms)
    of delay compensated as the chain does: what a perfect inverse of the filtered accelerations gives.
    With ``phase_s`` the filtered road is sampled where the sensors sample (k / 100 Hz + phase) and linearly
    interpolated onto the grid, as the resampler does with the accelerations (``side`` 1: linear, the shipped
    resampler; 3: the 6-point Lagrange stencil of /tmp/iri_patches/resampler.diff)."""
    from scipy.signal import butter, sosfilt

    t_fine = np.arange(t[0] - 2.0, t[-1] + 0.05, 1e-3)
    z_fine = road.elevation(speed.distance(t_fine))
    sos = butter(order, antialias_hz, fs=1000.0, output="sos")
    zi = np.zeros((sos.shape[0], 2))
    y = sosfilt(sos, z_fine - z_fine[0], zi=zi)[0] + z_fine[0]
    if phase_s is None:
        return np.interp(t + 0.010, t_fine, y)
    s = np.arange(np.floor(t[0] * 100.0) - 100, np.ceil(t[-1] * 100.0) + 5) / 100.0 + phase_s
    ys = np.interp(s, t_fine, y)
    if side <= 1:
        return np.interp(t + 0.010, s, ys)
    from roadstream.kernels.gap_fill import lagrange

    out = np.empty(t.size)
    for k, tk in enumerate(t + 0.010):  # the chain's 6-point stencil (resampler patch), slow but plain
        i = int(np.searchsorted(s, tk, side="right"))
        out[k] = lagrange(s[i - side:i + side] * 1e9, ys[i - side:i + side], np.array([tk * 1e9]))[0]
    return out


def _band_gains(grid_dx: float, truth: np.ndarray, est: np.ndarray) -> dict[str, tuple[float, float]]:
    from scipy.signal import csd, welch

    nper = min(round(100.0 / grid_dx), truth.size)
    f, ptt = welch(truth, 1.0 / grid_dx, nperseg=nper, detrend="linear")
    _, pee = welch(est, 1.0 / grid_dx, nperseg=nper, detrend="linear")
    _, pet = csd(est, truth, 1.0 / grid_dx, nperseg=nper, detrend="linear")
    out = {}
    for lo, hi in BANDS_M:
        sel = (f >= 1.0 / hi) & (f < 1.0 / lo)
        if not sel.any() or ptt[sel].sum() <= 0:
            continue
        out[f"{lo:g}-{hi:g} m"] = (float(np.sqrt(pee[sel].sum() / ptt[sel].sum())),
                                   float(np.real(pet[sel]).sum() / ptt[sel].sum()))
    return out


def _iri_band_share(grid_dx: float, truth: np.ndarray) -> dict[str, float]:
    """Share of the golden car's rectified-slope variance (z1 - z3) that each wavelength band drives."""
    from roadstream.analysis.iri import GOLDEN_CAR

    a, b = GOLDEN_CAR.state_space()
    nper = min(round(100.0 / grid_dx), truth.size)
    from scipy.signal import welch

    f, ptt = welch(truth, 1.0 / grid_dx, nperseg=nper, detrend="linear")
    v = GOLDEN_CAR.speed_m_s
    w = 2 * np.pi * f * v  # temporal angular frequency of the golden car at 80 km/h
    h = np.array([np.linalg.solve(1j * wi * np.eye(4) - a, b) if wi > 0 else np.zeros(4) for wi in w])
    # x' = A x + B y, IRI integrand (zs' - zu') / V = jw (x0 - x2) / V per unit elevation
    hz = np.abs(1j * w * (h[:, 0] - h[:, 2]) / v) ** 2
    p = ptt * hz
    tot = p[f > 0].sum()
    return {f"{lo:g}-{hi:g} m": float(p[(f >= 1.0 / hi) & (f < 1.0 / lo)].sum() / tot) for lo, hi in BANDS_M}


def analyse_car(seed: int, cache: Path, topic: str = "/estimate/road", variant: str = "shipped") -> dict:
    from roadstream.analysis.metrics import _grid_pair, m4_iri_error
    from tools.population.drives import drive_plan, plan_road
    from tools.population.sensors import EPOCH_NS

    plan = drive_plan(seed)
    road = plan_road(plan)
    t_ns, z = _read_estimate(cache / f"car_{seed}" / _out_name(variant), topic)
    t = (t_ns - EPOCH_NS) / 1e9
    ok = np.isfinite(z) & (t >= 0) & (t <= plan.duration_s)
    t, e = t[ok], z[ok]
    x = plan.speed.distance(t)
    y = road.elevation(x)
    y_lp = _truth_lp(road, plan.speed, t)
    y_lpi = _truth_lp(road, plan.speed, t, phase_s=plan.sensors.acc_phase_ms / 1000.0)
    v_mean = float((x[-1] - x[0]) / (t[-1] - t[0]) * 3.6)
    res: dict = {"seed": seed, "v_kmh": v_mean, "kind": plan.kind, "route": "-".join(p.kind for p in plan.parts)}
    m4 = m4_iri_error(x, y, e)
    # each segment's [start m, truth IRI, estimate IRI, time (s) the car reaches its end]
    res["iri"] = [[s.start_m, s.iri_truth, s.iri_estimate, float(np.interp(s.end_m, x, t))] for s in m4.segments]
    m4lp = m4_iri_error(x, y_lp, e)
    res["iri_vs_lp"] = [s.iri_truth for s in m4lp.segments]
    m4lpt = m4_iri_error(x, y, y_lp)
    res["lp_vs_truth"] = [s.iri_estimate for s in m4lpt.segments]
    res["lpi_vs_truth"] = [s.iri_estimate for s in m4_iri_error(x, y, y_lpi).segments]
    res["acc_phase_ms"] = plan.sensors.acc_phase_ms
    # the truth's IRI on a fine grid (0.05 m, the spline itself): what sampling at 100 Hz does to the truth
    from roadstream.analysis.iri import iri_segments

    grid, yg, eg, dx = _grid_pair(x, y, e, None)
    fine = np.arange(grid[0], grid[-1], 0.05)
    seg_f = iri_segments(fine, road.elevation(fine), 100.0)
    res["iri_fine"] = [s.iri_m_per_km for s in seg_f][: len(res["iri"])]
    res["dx"] = dx
    res["gains"] = _band_gains(dx, yg, eg)
    _, ylg, _, _ = _grid_pair(x, y_lp, e, dx)
    res["gains_lp"] = _band_gains(dx, yg, ylg)
    _, ylg, _, _ = _grid_pair(x, y_lpi, e, dx)
    res["gains_lpi"] = _band_gains(dx, yg, ylg)
    res["iri_share"] = _iri_band_share(dx, yg)
    return res


def filters_study(seeds: list[int]) -> None:
    """The chain's deterministic part alone, no car simulated: the true road through the sensors' low-pass,
    sampled at the drive's phase and interpolated as the resampler does, against the truth (M4, as scored)."""
    from roadstream.analysis.metrics import m4_iri_error
    from tools.population.drives import drive_plan, plan_road

    cols = ("lp40", "lp40+linear", "lp40+lagrange6", "linear only")
    rows = []
    for seed in seeds:
        plan = drive_plan(seed)
        road = plan_road(plan)
        t = np.arange(0.0, plan.duration_s, 0.01)
        x = plan.speed.distance(t)
        y = road.elevation(x)
        ph = plan.sensors.acc_phase_ms / 1000.0
        models = (_truth_lp(road, plan.speed, t), _truth_lp(road, plan.speed, t, phase_s=ph),
                  _truth_lp(road, plan.speed, t, phase_s=ph, side=3),
                  _truth_lp(road, plan.speed, t, antialias_hz=490.0, order=1, phase_s=ph))
        errs = [np.array([s.rel_error for s in m4_iri_error(x, y, m).segments]) for m in models]
        v = float((x[-1] - x[0]) / (t[-1] - t[0]) * 3.6)
        rows.append((v, errs))
        print(f"  {seed} {v:5.1f} km/h phase {plan.sensors.acc_phase_ms} ms  " + "  ".join(
            f"{c} {100 * np.median(e):+5.1f} %" for c, e in zip(cols, errs, strict=True)), flush=True)
    print("\nSigned IRI error per 100 m of the filter models against the truth, median (mean), by mean speed")
    print(f"{'speed':<12} {'cars':>4} " + " ".join(f"{c:>16}" for c in cols))
    for lo, hi in (*SPEED_BINS, (0.0, 1e9)):
        sel = [e for v, e in rows if lo <= v < hi]
        if sel:
            cells = [np.concatenate([e[i] for e in sel]) for i in range(len(cols))]
            name = "all" if hi > 1e8 else f"{lo:g}-{hi:g} km/h"
            print(f"{name:<12} {len(sel):>4} " + " ".join(
                f"{100 * np.median(c):+7.2f} ({100 * np.mean(c):+5.2f})" for c in cells))


def segments_study(seeds: list[int]) -> None:
    """The segment kernel (roadstream.kernels.segments.analyse_segment, as the segments stage calls it: 100 m
    from distance 0, a 20 m lead-in) on the chain's deterministic part alone (the filter models of
    ``filters``), against the truth the population scores /segments with (tools/population/scoring.py
    truth_segments: the golden car from 0 on the 0.05 m spline, ISO fit of each true 100 m), with the
    kernel's spline resampling and with linear resampling (the kernel before)."""
    import roadstream.kernels.segments as seg_k
    from roadstream.analysis.iri import iri_segments
    from roadstream.analysis.iso8608 import fit_gd_n0
    from tools.population.drives import drive_plan, plan_road

    spline = seg_k.profile_on_grid
    spec = seg_k.SegmentSpec(n_draws=0)
    res: dict[str, list] = {}
    for seed in seeds:
        plan = drive_plan(seed)
        road = plan_road(plan)
        t = np.arange(0.0, plan.duration_s, 0.01)
        x = plan.speed.distance(t)
        v = float((x[-1] - x[0]) / (t[-1] - t[0]) * 3.6)
        fine = np.arange(0.0, x[-1], 0.05)
        zf = road.elevation(fine)
        ref = [(s.iri_m_per_km, fit_gd_n0(zf[i * 2000:(i + 1) * 2000], 0.05).road_class)
               for i, s in enumerate(iri_segments(fine, zf, 100.0))]
        ph = plan.sensors.acc_phase_ms / 1000.0
        for model, z in (("resampler linear", _truth_lp(road, plan.speed, t, phase_s=ph)),
                         ("resampler lagrange6", _truth_lp(road, plan.speed, t, phase_s=ph, side=3))):
            for kernel, fn in (("kernel linear", lambda d, z, x: np.interp(x, d, z)), ("kernel spline", spline)):
                seg_k.profile_on_grid = fn
                try:
                    for k, (iri_t, cls_t) in enumerate(ref):
                        a, b = 100.0 * k, 100.0 * (k + 1)
                        sel = (x >= max(a - 20.0, 0.0)) & (x < b)
                        n_in = int(np.count_nonzero((x >= a) & (x < b)))
                        z_ = z[sel]
                        nan = np.full(z_.size, np.nan)
                        row = seg_k.analyse_segment(spec, a, b, x[sel], z_, nan, np.full(z_.size, v / 3.6), nan, nan,
                                                    nan, np.zeros(z_.size), n_in, 0.01)
                        cls = "ABCDEFGH"[int(row["class_index"])] if np.isfinite(row["class_index"]) else "?"
                        res.setdefault(f"{model}, {kernel}", []).append((v, row["iri"] / iri_t - 1.0, cls == cls_t))
                finally:
                    seg_k.profile_on_grid = spline
        print(f"  {seed} {v:5.1f} km/h", flush=True)
    print("\n/segments kernel on the filter models: signed IRI error median, |.| median, class accuracy, by speed")
    for name, rows in res.items():
        for lo, hi in (*SPEED_BINS, (0.0, 1e9)):
            r = [(e, c) for vv, e, c in rows if lo <= vv < hi]
            if r:
                e = np.array([q[0] for q in r])
                print(f"  {name:<40} {'all' if hi > 1e8 else f'{lo:g}-{hi:g} km/h':<12} n {len(r):>3}  "
                      f"{100 * np.median(e):+6.2f} %  {100 * np.median(np.abs(e)):5.2f} %  "
                      f"class {100 * np.mean([q[1] for q in r]):5.1f} %")


def _signed(rows: list[dict], key_est: str, key_ref: str) -> np.ndarray:
    out = []
    for r in rows:
        for est, ref in zip(r[key_est], r[key_ref], strict=False):
            if ref > 0:
                out.append(est / ref - 1.0)
    return np.asarray(out)


def _table(results: list[dict]) -> None:
    def pick(lo: float, hi: float) -> list[dict]:
        return [r for r in results if lo <= r["v_kmh"] < hi]

    groups = [(f"{lo:g}-{hi:g} km/h", pick(lo, hi)) for lo, hi in SPEED_BINS] + [("all", results)]
    print("\nSigned relative IRI error per 100 m (median / mean; |.| median, p95), by mean speed")
    print(f"{'speed':<12} {'cars':>4} {'segs':>4}  {'est vs truth':>26}  {'est vs truth_lp':>26}"
          f"  {'truth_lp vs truth':>18}  {'truth_lpi vs truth':>18}  {'truth(100Hz) vs fine':>20}")
    for name, rows in groups:
        if not rows:
            continue
        for r in rows:
            r["_est"] = [s[2] for s in r["iri"]]
            r["_tru"] = [s[1] for s in r["iri"]]
        a = _signed(rows, "_est", "_tru")
        b = _signed(rows, "_est", "iri_vs_lp")
        c = _signed(rows, "lp_vs_truth", "_tru")
        d = _signed(rows, "_tru", "iri_fine")
        li = _signed(rows, "lpi_vs_truth", "_tru")

        def fmt(v: np.ndarray) -> str:
            return (f"{100 * np.median(v):+5.1f}/{100 * np.mean(v):+5.1f}; {100 * np.median(np.abs(v)):4.1f},"
                    f" {100 * np.percentile(np.abs(v), 95):4.1f}")
        print(f"{name:<12} {len(rows):>4} {a.size:>4}  {fmt(a):>26}  {fmt(b):>26}  "
              f"{100 * np.median(c):+5.1f}/{100 * np.mean(c):+5.1f}       {100 * np.median(li):+5.1f}/"
              f"{100 * np.mean(li):+5.1f}       {100 * np.median(d):+5.1f}/"
              f"{100 * np.mean(d):+5.1f}")
    bands = [f"{lo:g}-{hi:g} m" for lo, hi in BANDS_M]
    for key, title in (("gains", "estimate / truth"), ("gains_lp", "truth_lp / truth"),
                       ("gains_lpi", "truth_lpi / truth")):
        print(f"\nAmplitude gain per wavelength band, {title}: sqrt(P_e/P_t) | Re(P_et)/P_t (median over cars)")
        print(f"{'speed':<12} " + " ".join(f"{b:>13}" for b in bands))
        for name, rows in groups:
            if not rows:
                continue
            cells = []
            for b in bands:
                v = [r[key][b] for r in rows if b in r[key]]
                cells.append(f"{np.median([p[0] for p in v]):.3f}|{np.median([p[1] for p in v]):.3f}" if v else "-")
            print(f"{name:<12} " + " ".join(f"{c:>13}" for c in cells))
    print("\nShare of the golden car's response (rectified-slope variance) per band (median over cars)")
    print(f"{'speed':<12} " + " ".join(f"{b:>9}" for b in bands))
    for name, rows in groups:
        if rows:
            print(f"{name:<12} " + " ".join(f"{np.median([r['iri_share'][b] for r in rows]):9.3f}" for b in bands))
    print("\nPer car: seed, mean speed, route, signed IRI error median (est vs truth), gain 0.5-1 m, 1-2 m")
    for r in sorted(results, key=lambda r: r["v_kmh"]):
        a = _signed([r], "_est", "_tru")
        g = r["gains"]
        print(f"  {r['seed']} {r['v_kmh']:5.1f} km/h {r['route']:<12} {100 * np.median(a):+6.1f} %  "
              f"{g.get('0.5-1 m', (np.nan,))[0]:.3f} {g.get('1-2 m', (np.nan,))[0]:.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1] if __doc__ else None)
    p.add_argument("what", choices=["generate", "analyse", "filters", "segments"])
    p.add_argument("--seeds", default="600000:600020", help="LO:HI (HI excl.), SEED or a comma list; 600000..600999")
    p.add_argument("--cache", default=str(CACHE))
    p.add_argument("--rerun", action="store_true", help="generate: re-run the chain on cached recordings")
    p.add_argument("--topic", default="/estimate/road", help="analyse: the estimate topic of causal.mcap")
    p.add_argument("--variant", default="shipped", choices=list(VARIANTS), help="chain variant (see VARIANTS)")
    p.add_argument("--after-s", type=float, default=None,
                   help="analyse: only segments that end after this time (s): e.g. after the first identification")
    p.add_argument("--before-s", type=float, default=None,
                   help="analyse: only segments that end by this time (s): e.g. the first 33 s, before the first "
                        "identified car is in use")
    p.add_argument("--json", default=None, help="analyse: also write the per-car results here")
    p.add_argument("--tag", default="", help="suffix of the chain's output names (e.g. a patched tree's)")
    args = p.parse_args(argv)
    global TAG
    TAG = args.tag
    seeds, cache = parse_seeds(args.seeds), Path(args.cache)
    if args.what == "filters":
        filters_study(seeds)
        return 0
    if args.what == "segments":
        segments_study(seeds)
        return 0
    if args.what == "generate":
        for s in seeds:
            print(json.dumps(generate(s, cache, args.rerun, args.variant)), flush=True)
        return 0
    results = []
    for s in seeds:
        if (cache / f"car_{s}" / _out_name(args.variant)).is_file():
            r = analyse_car(s, cache, args.topic, args.variant)
            if args.after_s is not None or args.before_s is not None:
                lo = -math.inf if args.after_s is None else args.after_s
                hi = math.inf if args.before_s is None else args.before_s
                keep = [i for i, seg in enumerate(r["iri"]) if lo < seg[3] <= hi]
                for k in ("iri", "iri_vs_lp", "lp_vs_truth", "lpi_vs_truth", "iri_fine"):
                    r[k] = [r[k][i] for i in keep if i < len(r[k])]
                if not keep:
                    continue
            results.append(r)
    if not results:
        print("iri_study: nothing cached for these seeds (run generate first)", file=sys.stderr)
        return 1
    _table(results)
    if args.json:
        Path(args.json).write_text(json.dumps([{k: v for k, v in r.items() if not k.startswith("_")}
                                               for r in results], default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
