"""Score the chain's estimates of one drive against the truth (the measuring stick is roadstream.analysis).

Time base: an estimate with log time L (ns) is the chain's estimate of the road under the tyre at
t = (L - epoch_ns) / 1e9 s of the truth; it is compared with the truth road at the car's true
distance x(t) (the road's spline at the closed-form distance; exact, nothing resampled, no lag
fitted). The anti-alias filter's delay is in the recording as in a real sensor; it is the chain's
job to account for it.

Per estimator:

    inband      M2 of EVALUATION.md (roadstream.analysis.metrics.m2_inband): both on a uniform
                distance grid, zero-phase band-pass 0.5-30 m, 30 m edges cut, R^2, RMSE, r, gain
    by_part     the same band-passed pair, R^2 within each route part (a class letter, or M for the
                measured profile), from the part's start + crossfade/2 + 5 m to its end - the same, and
                at least 30 m from either end of the record; parts shorter than 40 m left out
    iri         M4 (m4_iri_error): standard IRI per 100 m of estimate and truth, relative errors
    iso_class   M3 (m3_class_accuracy): ISO 8608 class per 100 m, estimate against truth

The chain's own ``/segments`` (causal and reprocess graphs) against the truth of the same 100 m:
its ``iri`` against the standard IRI of the true profile (golden car from distance 0, as M4) and
its ``road_class`` against the class fitted to the true profile (iso8608.fit_gd_n0).

Identification: ratios ks_l/ms, cs_l/ms, cs_a/ms, kt/mu of the identified car against the truth's
(relative error), and whether the asymmetry's sign is right.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .chain import ChainOutput
from .roads import Road
from .truth import Truth

__all__ = ["score_drive", "score_estimate", "score_identification", "score_segments"]

EDGE_M = 30.0
PART_MARGIN_M = 5.0


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def score_estimate(t_ns: np.ndarray, z: np.ndarray, truth: Truth, epoch_ns: int, duration_s: float) -> dict[str, Any]:
    from roadstream.analysis.metrics import bandpass_distance, m2_inband, m3_class_accuracy, m4_iri_error
    from roadstream.analysis.psd import resample_to_distance

    t = (np.asarray(t_ns, np.int64) - int(epoch_ns)) / 1e9
    ok = np.isfinite(z) & (t >= 0.0) & (t <= duration_s)
    res: dict[str, Any] = {"samples": int(t.size), "missing": int(t.size - ok.sum())}
    if ok.sum() < 200:
        res["error"] = f"only {int(ok.sum())} finite estimate samples"
        return res
    x = truth.speed.distance(t[ok])
    y = truth.road.elevation(x)
    e = np.asarray(z, float)[ok]
    try:
        m2 = m2_inband(x, y, e, edge_m=EDGE_M)
        res["inband"] = {k: _finite(getattr(m2, k)) for k in ("r2", "rmse", "r", "gain", "std_ratio")}
    except ValueError as exc:
        res["inband_error"] = str(exc)
    # per route part, on the band-passed pair of the whole record
    try:
        dx = float(np.median(np.diff(x)))
        grid, yg = resample_to_distance(x, y, dx, name="truth")
        _, eg = resample_to_distance(x, e, dx, name="estimate")
        yf, ef = bandpass_distance(yg, dx), bandpass_distance(eg, dx)
        res["by_part"] = _by_part(grid, yf, ef, truth.road)
    except ValueError as exc:
        res["by_part_error"] = str(exc)
    span = float(x[-1] - x[0])
    if span >= 100.0:
        m3 = m3_class_accuracy(x, y, e)
        res["iso_class"] = {"accuracy": m3.accuracy, "within_one": m3.within_one, "n": m3.n_segments,
                            "segments": [[s.start_m, s.class_truth, s.class_estimate] for s in m3.segments]}
    if span >= 200.0:
        m4 = m4_iri_error(x, y, e)
        res["iri"] = {"median_abs_rel_error": m4.median_abs_rel_error, "n": m4.n_segments,
                      "segments": [[s.start_m, s.iri_truth, s.iri_estimate, s.rel_error] for s in m4.segments]}
    return res


def _by_part(grid: np.ndarray, yf: np.ndarray, ef: np.ndarray, road: Road) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    idx = road.part_index(grid)
    keep = road.clear_of_boundaries(grid, PART_MARGIN_M) & (grid >= grid[0] + EDGE_M) & (grid <= grid[-1] - EDGE_M)
    for i, part in enumerate(road.parts):
        sel = keep & (idx == i)
        if sel.sum() < 2 or grid[sel][-1] - grid[sel][0] < 40.0:
            continue
        y, e = yf[sel], ef[sel]
        sst = float(np.sum((y - y.mean()) ** 2))
        r2 = 1.0 - float(np.sum((e - y) ** 2)) / sst if sst > 0 else math.nan
        key = part.kind if part.kind not in out else f"{part.kind}{i}"
        out[key] = {"r2": r2, "length_m": float(grid[sel][-1] - grid[sel][0])}
    return out


def truth_segments(truth: Truth, x_end: float, dx: float = 0.05) -> dict[int, tuple[float, str]]:
    """{k: (standard IRI m/km, ISO class)} of the true profile's segment [100 k, 100 (k + 1)) m."""
    from roadstream.analysis.iri import iri_segments
    from roadstream.analysis.iso8608 import fit_gd_n0

    grid = np.arange(0.0, x_end, dx)
    z = truth.road.elevation(grid)
    out: dict[int, tuple[float, str]] = {}
    n_seg = round(100.0 / dx)
    for s in iri_segments(grid, z, 100.0):
        k = round(s.start_m / 100.0)
        i0 = k * n_seg
        out[k] = (float(s.iri_m_per_km), fit_gd_n0(z[i0:i0 + n_seg], dx).road_class)
    return out


def score_segments(msgs: list[tuple[int, dict[str, Any]]], ref: dict[int, tuple[float, str]]) -> dict[str, Any]:
    rows = []
    for _t, m in msgs:
        start, end, iri = m.get("start_distance"), m.get("end_distance"), m.get("iri")
        if not (isinstance(start, (int, float)) and isinstance(end, (int, float))) or abs(end - start - 100.0) > 1.0:
            continue
        k = round(start / 100.0)
        if abs(start - 100.0 * k) > 1.0 or k not in ref:
            continue
        iri_t, cls_t = ref[k]
        rel = (float(iri) - iri_t) / iri_t if isinstance(iri, (int, float)) and iri_t > 0 else None
        rows.append([float(start), iri_t, iri if isinstance(iri, (int, float)) else None, rel, cls_t,
                     m.get("road_class"), bool(m.get("valid", True))])
    rels = [abs(r[3]) for r in rows if r[3] is not None and r[6]]
    cls = [r[4] == r[5] for r in rows if r[6]]
    return {"n": len(rows), "iri_median_abs_rel_error": float(np.median(rels)) if rels else None,
            "class_accuracy": float(np.mean(cls)) if cls else None, "segments": rows}


IDENT_KEYS = ("ks_l/ms", "cs_l/ms", "cs_a/ms", "kt/mu")


def score_identification(found: dict[str, float] | None, truth_ratios: dict[str, float], source: str,
                         note: str = "") -> dict[str, Any]:
    if not found:
        return {"source": source, "available": False, "note": note}
    out: dict[str, Any] = {"source": source, "available": True, "note": note, "identified": found, "rel_error": {}}
    for k in IDENT_KEYS:
        if k in found and k != "cs_a/ms" and truth_ratios[k] != 0:
            out["rel_error"][k] = found[k] / truth_ratios[k] - 1.0
    if "cs_a/ms" in found:
        out["cs_a_sign_right"] = bool(np.sign(found["cs_a/ms"]) == np.sign(truth_ratios["cs_a/ms"]))
    return out


def identify_cli_ratios(cli: dict[str, Any] | None, nominal: dict[str, float]) -> tuple[dict[str, float], str]:
    """The SI ratios from ``roadstream identify``: its vehicle file if written, else its printout."""
    if not cli:
        return {}, "not run"
    v = cli.get("vehicle")
    if v and all(k in v for k in ("ms", "ks_l", "cs_l", "cs_a", "kt", "mu")):
        return ({"ks_l/ms": v["ks_l"] / v["ms"], "cs_l/ms": v["cs_l"] / v["ms"], "cs_a/ms": v["cs_a"] / v["ms"],
                 "kt/mu": v["kt"] / v["mu"]}, "vehicle file")
    rel = cli.get("ratios_rel") or {}
    out: dict[str, float] = {}
    if "ks/ms" in rel:
        out["ks_l/ms"] = rel["ks/ms"] * nominal["ks_l"] / nominal["ms"]
    if "cs/ms" in rel:
        out["cs_l/ms"] = rel["cs/ms"] * nominal["cs_l"] / nominal["ms"]
        out["cs_a/ms"] = rel["cs/ms"] * nominal["cs_a"] / nominal["ms"]  # the damper is scaled as a whole
    if "kt/mu" in rel:
        out["kt/mu"] = rel["kt/mu"] * nominal["kt"] / nominal["mu"]
    return out, f"printout, exit {cli.get('exit')} (no vehicle file: fit not reliable)" if out else "nothing parsed"


def score_drive(chain: ChainOutput, truth: Truth, epoch_ns: int, duration_s: float, truth_ratios: dict[str, float],
                nominal: dict[str, float]) -> dict[str, Any]:
    from .chain import parse_identified

    res: dict[str, Any] = {"estimators": {}, "segments": {}, "identification": {}}
    for name, (t_ns, z) in chain.estimates.items():
        res["estimators"][name] = score_estimate(t_ns, z, truth, epoch_ns, duration_s)
    x_end = float(truth.speed.distance(duration_s))
    ref = truth_segments(truth, x_end)
    for graph, msgs in chain.segments.items():
        res["segments"][graph] = score_segments(msgs, ref)
    found, how = identify_cli_ratios(chain.identify_cli, nominal)
    res["identification"]["identify_cli"] = score_identification(found, truth_ratios, "roadstream identify", how)
    if chain.identified_topic is not None:
        msg = chain.identified_topic["message"]
        res["identification"]["topic"] = score_identification(
            parse_identified(msg, nominal) if isinstance(msg, dict) else {}, truth_ratios,
            f"/vehicle/identified ({chain.identified_topic['graph']})")
        res["identification"]["topic"]["raw"] = msg
    return res
