"""Aggregate the per-car results: percentiles, worst cases, targets (PASS/FAIL), POPULATION.md and its JSON.

Statistics: percentiles are numpy's (linear interpolation) over drives, one value per drive; the
IRI and class figures pool every 100 m segment of every drive (a long drive weighs more). Targets
(issue 12 item 5) are checked, never enforced: a miss is reported as FAIL, not raised.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["ESTIMATORS", "TARGETS", "aggregate", "dump_doc", "render_markdown", "rescore", "targets_table"]

ESTIMATORS = ("narx", "pasckf", "fused", "smoother")
CLASSES = ("A", "B", "C", "D", "E", "M")
IDENT_KEYS = ("ks_l/ms", "cs_l/ms", "kt/mu")

#: (id, what, path in the summary, comparison, threshold)
TARGETS: tuple[tuple[str, str, tuple[str, ...], str, float], ...] = (
    ("fused_r2_median", "causal fused in-band R^2, median", ("estimators", "fused", "r2", "p50"), ">=", 0.97),
    ("fused_r2_p5", "causal fused in-band R^2, 5th percentile", ("estimators", "fused", "r2", "p5"), ">=", 0.95),
    *((f"fused_r2_class_{c}", f"causal fused in-band R^2 on class {c} of joint roads, median",
       ("estimators", "fused", "by_class_joint", c, "p50"), ">=", 0.95) for c in "ABCDE"),
    ("smoother_r2_median", "smoother in-band R^2, median", ("estimators", "smoother", "r2", "p50"), ">=", 0.99),
    ("smoother_r2_p5", "smoother in-band R^2, 5th percentile", ("estimators", "smoother", "r2", "p5"), ">=", 0.98),
    ("fused_iri_median", "IRI per 100 m, abs. rel. error median, fused (causal)",
     ("estimators", "fused", "iri", "p50"), "<=", 0.03),
    ("fused_iri_p95", "IRI per 100 m, abs. rel. error 95th pct, fused (causal)",
     ("estimators", "fused", "iri", "p95"), "<=", 0.08),
    ("smoother_iri_median", "IRI per 100 m, abs. rel. error median, smoother",
     ("estimators", "smoother", "iri", "p50"), "<=", 0.03),
    ("smoother_iri_p95", "IRI per 100 m, abs. rel. error 95th pct, smoother",
     ("estimators", "smoother", "iri", "p95"), "<=", 0.08),
    ("segments_iri_median", "IRI per 100 m, abs. rel. error median, chain's /segments (reprocess)",
     ("segments", "reprocess", "iri", "p50"), "<=", 0.03),
    ("segments_iri_p95", "IRI per 100 m, abs. rel. error 95th pct, chain's /segments (reprocess)",
     ("segments", "reprocess", "iri", "p95"), "<=", 0.08),
    ("fused_class", "ISO class accuracy per 100 m, fused (causal)", ("estimators", "fused", "class_accuracy"),
     ">=", 0.95),
    ("smoother_class", "ISO class accuracy per 100 m, smoother", ("estimators", "smoother", "class_accuracy"),
     ">=", 0.95),
    ("segments_causal_class", "ISO class accuracy per 100 m, chain's /segments (causal)",
     ("segments", "causal", "class_accuracy"), ">=", 0.95),
    ("id_ks", "identification ks_l/ms, abs. rel. error median", ("identification", "best", "ks_l/ms", "p50"), "<=",
     0.03),
    ("id_cs", "identification cs_l/ms, abs. rel. error median", ("identification", "best", "cs_l/ms", "p50"), "<=",
     0.03),
    ("id_sign", "identification cs_a sign right, share of cars", ("identification", "best", "cs_a_sign_right"),
     ">=", 0.95),
)


def _pct(values: list[float]) -> dict[str, Any]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return {"n": 0, "p5": None, "p50": None, "p95": None, "mean": None, "min": None, "max": None}
    return {"n": int(v.size), "p5": float(np.percentile(v, 5)), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def _get(d: Any, *path: str) -> Any:
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def _speed_bin(r: dict[str, Any]) -> str:
    v = float(np.mean(r["speed_kmh"]))
    return "20-40 km/h" if v < 40 else ("40-65 km/h" if v < 65 else "65-90 km/h")


def aggregate(results: list[dict[str, Any]]) -> dict[str, Any]:
    good = [r for r in results if "error" not in r]
    out: dict[str, Any] = {"cars": len(results), "cars_scored": len(good),
                           "errors": [{"seed": r["seed"], "error": r["error"]} for r in results if "error" in r],
                           "estimators": {}, "segments": {}, "identification": {}, "by_kind": {}, "by_speed": {}}
    for name in ESTIMATORS:
        rows = [(r, _get(r, "estimators", name)) for r in good]
        rows = [(r, e) for r, e in rows if e is not None]
        r2 = [(_get(e, "inband", "r2"), r) for r, e in rows]
        r2 = [(v, r) for v, r in r2 if v is not None]
        worst = sorted(r2, key=lambda p: p[0])[:5]
        by_class: dict[str, list[float]] = {c: [] for c in CLASSES}
        by_class_joint: dict[str, list[float]] = {c: [] for c in CLASSES}
        for r, e in rows:
            for key, part in (e.get("by_part") or {}).items():
                c = key[0]
                if c in by_class and part.get("r2") is not None:
                    by_class[c].append(part["r2"])
                    if r["kind"] == "joint":
                        by_class_joint[c].append(part["r2"])
        iri_seg = [abs(s[3]) for _r, e in rows for s in (_get(e, "iri", "segments") or []) if s[3] is not None]
        iri_drive = [_get(e, "iri", "median_abs_rel_error") for _r, e in rows]
        cls = [s[1] == s[2] for _r, e in rows for s in (_get(e, "iso_class", "segments") or [])]
        out["estimators"][name] = {
            "r2": _pct([v for v, _ in r2]),
            "rmse_mm": _pct([1e3 * v for v in (_get(e, "inband", "rmse") for _r, e in rows) if v is not None]),
            "gain": _pct([_get(e, "inband", "gain") for _r, e in rows]),
            "worst": [{"seed": r["seed"], "r2": v, "drive": r.get("describe")} for v, r in worst],
            "by_class": {c: _pct(v) for c, v in by_class.items() if v},
            "by_class_joint": {c: _pct(v) for c, v in by_class_joint.items() if v},
            "iri": _pct(iri_seg),
            "iri_drive_median": _pct(iri_drive),
            "class_accuracy": float(np.mean(cls)) if cls else None,
            "class_segments": len(cls),
        }
    for graph in ("causal", "reprocess"):
        segs = [s for r in good for s in (_get(r, "segments", graph, "segments") or [])]
        rel = [abs(s[3]) for s in segs if s[3] is not None and s[6]]
        cls = [s[4] == s[5] for s in segs if s[6]]
        out["segments"][graph] = {"iri": _pct(rel), "class_accuracy": float(np.mean(cls)) if cls else None,
                                  "n": len(segs), "valid": int(sum(1 for s in segs if s[6]))}
    for source in ("identify_cli", "topic"):
        ids = [_get(r, "identification", source) for r in good]
        avail = [i for i in ids if i and i.get("available")]
        entry: dict[str, Any] = {"cars": len(good), "available": len(avail)}
        for k in IDENT_KEYS:
            errs = [_get(i, "rel_error", k) for i in avail]
            errs = [e for e in errs if e is not None]
            entry[k] = _pct([abs(e) for e in errs])
            entry[k]["signed_median"] = float(np.median(errs)) if errs else None
        signs = [i["cs_a_sign_right"] for i in avail if "cs_a_sign_right" in i]
        entry["cs_a_sign_right"] = float(np.mean(signs)) if signs else None
        ks_err = [(r["seed"], _get(r, "identification", source, "rel_error", "ks_l/ms")) for r in good]
        entry["worst_ks"] = sorted(({"seed": seed, "err": err} for seed, err in ks_err if err is not None),
                                   key=lambda d: -abs(d["err"]))[:3]
        out["identification"][source] = entry
    # the topic when the chain writes it (that is what the estimators use), else roadstream identify
    topic = out["identification"]["topic"]
    out["identification"]["best"] = topic if topic["available"] else out["identification"]["identify_cli"]
    out["identification"]["best_source"] = "topic" if topic["available"] else "identify_cli"
    for group, key in (("by_kind", lambda r: r["kind"]), ("by_speed", _speed_bin)):
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in good:
            groups.setdefault(key(r), []).append(r)
        for g, rs in sorted(groups.items()):
            out[group][g] = {"cars": len(rs), **{
                name: {"r2": _pct([_get(r, "estimators", name, "inband", "r2") for r in rs]),
                       "iri": _pct([abs(s[3]) for r in rs for s in (_get(r, "estimators", name, "iri", "segments")
                                                                     or []) if s[3] is not None])}
                for name in ESTIMATORS}}
    out["by_phase"] = phase_split(good)
    t = [r.get("timings_s", {}) for r in good]
    out["timings_per_car_s"] = {k: _pct([x.get(k) for x in t]) for k in ("truth", "chain", "total")}
    out["drive_seconds"] = _pct([r.get("duration_s") for r in good])
    notes: dict[str, int] = {}
    for r in good:
        for n in r.get("chain_notes", []):
            key = n.split(":")[0] + ": " + n.split(":")[1][:60] if ":" in n else n[:80]
            notes[key] = notes.get(key, 0) + 1
    out["chain_notes"] = notes
    return out


def dump_doc(doc: dict[str, Any]) -> str:
    """The JSON text of a run: meta and summary indented, one line per car (readable diffs, ~0.7 MB for 50)."""
    import json

    head = {k: v for k, v in doc.items() if k != "cars"}
    body = json.dumps(head, indent=1, default=float)[:-2]  # without the closing brace
    cars = ",\n".join(json.dumps(c, default=float, separators=(",", ":")) for c in doc.get("cars", []))
    return body + ',\n "cars": [\n' + cars + "\n ]\n}\n"


def rescore(doc: dict[str, Any]) -> dict[str, Any]:
    """Re-read each car's stored /vehicle/identified message with this code's parser and re-aggregate.

    The per-car estimator scores are kept as they are (they need the truth, which is not stored).
    """
    from .chain import nominal_vehicle, parse_identified
    from .scoring import score_identification

    nominal = nominal_vehicle()
    for car in doc.get("cars", []):
        topic = _get(car, "identification", "topic")
        if isinstance(topic, dict) and isinstance(topic.get("raw"), dict):
            new = score_identification(parse_identified(topic["raw"], nominal), car["truth_ratios"], topic["source"])
            new["raw"] = topic["raw"]
            car["identification"]["topic"] = new
    doc["summary"] = aggregate(doc.get("cars", []))
    return doc


def targets_table(summary: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for tid, what, path, op, thr in TARGETS:
        v = _get(summary, *path)
        ok = None if v is None else (v >= thr if op == ">=" else v <= thr)
        rows.append({"id": tid, "what": what, "value": v, "op": op, "threshold": thr,
                     "result": "n/a" if ok is None else ("PASS" if ok else "FAIL")})
    return rows


def _f(v: Any, nd: int = 3, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{100 * v:.1f} %" if pct else f"{v:.{nd}f}"


def render_targets_text(rows: list[dict[str, Any]]) -> str:
    w = max(len(r["what"]) for r in rows)
    lines = [f"{'target':{w}s}  {'value':>9s}  {'goal':>10s}  result", "-" * (w + 34)]
    for r in rows:
        pct = "IRI" in r["what"] or "accuracy" in r["what"] or "identification" in r["what"]
        goal = f"{r['op']} {_f(r['threshold'], 2, pct)}"
        lines.append(f"{r['what']:{w}s}  {_f(r['value'], 3, pct):>9s}  {goal:>10s}  {r['result']}")
    return "\n".join(lines)


def _md_targets(rows: list[dict[str, Any]], before: list[dict[str, Any]] | None) -> list[str]:
    b = {r["id"]: r for r in before or []}
    head = "| target | value | goal | result |" + (" before | before result |" if before else "")
    lines = [head, "|---|---|---|---|" + ("---|---|" if before else "")]
    for r in rows:
        pct = "IRI" in r["what"] or "accuracy" in r["what"] or "identification" in r["what"]
        line = (f"| {r['what']} | {_f(r['value'], 3, pct)} | {r['op']} {_f(r['threshold'], 2, pct)} "
                f"| **{r['result']}** |")
        if before:
            br = b.get(r["id"], {})
            line += f" {_f(br.get('value'), 3, pct)} | {br.get('result', '-')} |"
        lines.append(line)
    return lines


def _md_intro(doc: dict[str, Any], before: dict[str, Any] | None) -> list[str]:
    """Title, how the run was made (command, commit, cars, wall time), its label and the baseline's."""
    s = doc["summary"]
    meta = doc["meta"]
    timings = s["timings_per_car_s"]
    L = ["# Population evaluation: roadstream on cars, roads and sensors it never saw", "",
         "<!-- generated by tools/evaluate_population.py; do not edit by hand -->", "",
         (f"Generated by `{meta['command']}` on {meta['date']} (roadstream commit `{meta['commit']}`"
          f"{', with uncommitted changes' if meta.get('dirty') else ''}; code under test: "
          f"`{meta['roadstream_path']}`). "
          f"{s['cars_scored']} of {s['cars']} cars scored, seeds {meta['seeds'][0]}..{meta['seeds'][-1]}, "
          f"{'quick mode, ' if meta.get('quick') else ''}wall time {meta['wall_s'] / 60:.1f} min on "
          f"{meta['workers']} worker(s) (drives of {_f(s['drive_seconds']['p50'], 0)} s median; per car "
          f"truth {_f(timings['truth']['p50'], 1)} s, chain {_f(timings['chain']['p50'], 1)} s, "
          f"median)."), ""]
    if meta.get("label"):
        L += [str(meta["label"]), ""]
    if before:
        bm = before["meta"]
        L += [(f"**Before** is the baseline run (docs/population_baseline.json: `{bm['command']}`, roadstream commit "
               f"`{bm['commit']}`, {bm['date']}).") + (f" Its note: {bm['label']}" if bm.get("label") else ""), ""]
    L += ["## What this is", "",
          ("A second truth path that shares no code with the estimators (tools/population/: the quarter car of "
           "Eq. 3-5 as printed, +cs_a, integrated by scipy's DOP853; ISO 8608 roads by harmonic superposition and "
           "the measured profile; its own sensor models), driving a population of cars drawn across the real "
           "range. Each drive is written as an input recording (/vehicle/suspension, /vehicle/speed, /vehicle/gps) "
           "and run through the shipped chain as a user would: `roadstream replay IN --out OUT.mcap` "
           "(config/replay.yaml) and `roadstream replay IN --out OUT2.mcap --graph config/reprocess.yaml`, plus "
           "`roadstream identify IN --out v.yaml`. The chain is told nothing about the car (config/vehicle.yaml, the "
           "nominal car). Estimates are compared with the truth at their own log times (no fitted lag). See "
           "'Method' below."), ""]
    return L


def _md_r2(s: dict[str, Any], before: dict[str, Any] | None) -> list[str]:
    """In-band R^2 per estimator over drives, then per road class."""
    L = ["## In-band R^2 per estimator (M2: 0.5-30 m wavelengths), over drives", "",
         "| estimator | p5 | median | p95 | min | RMSE median (mm) | gain median | worst (seed: R^2) |"
         + (" before median |" if before else ""),
         "|---|---|---|---|---|---|---|---|" + ("---|" if before else "")]
    for name in ESTIMATORS:
        e = s["estimators"][name]
        worst = ", ".join(f"{w['seed']}: {w['r2']:.2f}" for w in e["worst"][:3])
        line = (f"| {name} | {_f(e['r2']['p5'])} | {_f(e['r2']['p50'])} | {_f(e['r2']['p95'])} | {_f(e['r2']['min'])} "
                f"| {_f(e['rmse_mm']['p50'], 2)} | {_f(e['gain']['p50'])} | {worst} |")
        if before:
            line += f" {_f(_get(before, 'summary', 'estimators', name, 'r2', 'p50'))} |"
        L.append(line)
    L += ["", "## In-band R^2 per road class (route parts, joint roads / all drives), median and 5th percentile", "",
          "| estimator | " + " | ".join(CLASSES) + " |", "|---|" + "---|" * len(CLASSES)]
    for name in ESTIMATORS:
        e = s["estimators"][name]
        cells = []
        for c in CLASSES:
            j, a = e["by_class_joint"].get(c), e["by_class"].get(c)
            cells.append((f"{_f(j['p50'])} ({_f(j['p5'])}) / " if j else "- / ")
                         + (f"{_f(a['p50'])} ({_f(a['p5'])})" if a else "-"))
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    L += ["", ("Cells: joint roads median (p5) / all drives median (p5); M is the measured profile "
          "(its drives only, not joint roads)."), ""]
    return L


def _md_iri(s: dict[str, Any]) -> list[str]:
    """IRI and ISO class per 100 m: each estimator's profile, and the chain's own /segments."""
    L = ["## IRI per 100 m and ISO class per 100 m", "",
         "| estimator | IRI abs rel. error median | p95 | segments | per-drive median, p50 (p95) | class accuracy |",
         "|---|---|---|---|---|---|"]
    for name in ESTIMATORS:
        e = s["estimators"][name]
        L.append(f"| {name} | {_f(e['iri']['p50'], 3, True)} | {_f(e['iri']['p95'], 3, True)} | {e['iri']['n']} | "
                 f"{_f(e['iri_drive_median']['p50'], 3, True)} ({_f(e['iri_drive_median']['p95'], 3, True)}) | "
                 f"{_f(e['class_accuracy'], 3, True)} |")
    for graph in ("causal", "reprocess"):
        g = s["segments"][graph]
        L.append(f"| chain's /segments ({graph}) | {_f(g['iri']['p50'], 3, True)} | {_f(g['iri']['p95'], 3, True)} "
                 f"| {g['valid']} of {g['n']} valid | | {_f(g['class_accuracy'], 3, True)} |")
    L += ["", ("Estimators: standard IRI (golden car) and the ISO 8608 fit of each 100 m of the estimated profile "
          "against the same of the true profile (M3, M4). /segments: the chain's own segment messages "
          "(iri from the PASCKF road in the causal graph, from the smoothed road in the reprocess graph), against "
          "the standard IRI and fitted class of the true profile's same 100 m."), ""]
    return L


def _md_identification(s: dict[str, Any]) -> list[str]:
    """Identified ratios against the truth car's, per source (``roadstream identify``, /vehicle/identified)."""
    L = ["## Vehicle identification (against the truth car's ratios)", "",
         ("| source | cars with a result | ks_l/ms abs err median (p95) | signed median "
          "| cs_l/ms abs err median (p95) "
          "| signed median | kt/mu abs err median (p95) | cs_a sign right |"), "|---|---|---|---|---|---|---|---|"]
    for source, label in (("identify_cli", "`roadstream identify` (vehicle file, else printout)"),
                          ("topic", "/vehicle/identified")):
        i = s["identification"][source]
        if not i["available"]:
            L.append(f"| {label} | 0 of {i['cars']} | - | - | - | - | - | - |")
            continue
        L.append(f"| {label} | {i['available']} of {i['cars']} | {_f(i['ks_l/ms']['p50'], 1, True)} "
                 f"({_f(i['ks_l/ms']['p95'], 1, True)}) | {_f(i['ks_l/ms']['signed_median'], 1, True)} | "
                 f"{_f(i['cs_l/ms']['p50'], 1, True)} ({_f(i['cs_l/ms']['p95'], 1, True)}) | "
                 f"{_f(i['cs_l/ms']['signed_median'], 1, True)} | {_f(i['kt/mu']['p50'], 1, True)} "
                 f"({_f(i['kt/mu']['p95'], 1, True)}) | {_f(i['cs_a_sign_right'], 1, True)} |")
    L += ["", f"The identification targets use {s['identification']['best_source']}.", ""]
    return L


def _md_groups_and_worst(s: dict[str, Any]) -> list[str]:
    """R^2 and IRI error by drive kind and by mean speed; the worst drives; the chain's notes; failed cars."""
    L: list[str] = []
    for group, title in (("by_kind", "drive kind"), ("by_speed", "mean speed")):
        L += [f"## By {title}: in-band R^2 median and IRI error median", "",
              f"| {title} | cars | " + " | ".join(f"{n} R^2 | {n} IRI" for n in ESTIMATORS) + " |",
              "|---|---|" + "---|---|" * len(ESTIMATORS)]
        for g, v in s[group].items():
            L.append(f"| {g} | {v['cars']} | " + " | ".join(
                f"{_f(v[n]['r2']['p50'])} | {_f(v[n]['iri']['p50'], 1, True)}" for n in ESTIMATORS) + " |")
        L.append("")
    L += ["## Worst drives (fused, causal)", "", "| seed | in-band R^2 | drive |", "|---|---|---|"]
    for w in s["estimators"]["fused"]["worst"]:
        L.append(f"| {w['seed']} | {_f(w['r2'])} | {w['drive']} |")
    L += ["", "## Notes from the chain", ""]
    if s["chain_notes"]:
        L += [f"- {k} ({v} drives)" for k, v in sorted(s["chain_notes"].items(), key=lambda kv: -kv[1])]
    else:
        L.append("- none")
    if s["errors"]:
        L += ["", "Cars that failed:", ""] + [f"- {e['seed']}: {e['error']}" for e in s["errors"]]
    return L


def first_car_s() -> float:
    """Seconds of a drive that run on the vehicle file's car: the shipped graphs' first identification
    (``identify_s``) plus the delay before its car is taken into use (``identify_apply_delay_s``)."""
    from roadstream.stages.pasckf import IdentifyParams

    p = IdentifyParams()
    return float(p.identify_s + p.identify_apply_delay_s)


def _first_car_m(r: dict[str, Any], seconds: float) -> float:
    """The distance (m from the recording's start) the car ``r`` has covered after ``seconds`` of its drive
    (its drive plan's speed profile, in closed form)."""
    from .drives import drive_plan

    seed = int(r.get("plan_seed", r["seed"]))  # a later drive runs another seed's plan
    return float(drive_plan(seed, duration_s=r.get("duration_s")).speed.distance(seconds))


def phase_split(good: list[dict[str, Any]], seconds: float | None = None) -> dict[str, Any]:
    """IRI error and class accuracy per 100 m, split into the segments that end before the first identified
    car is in use (the drive's first :func:`first_car_s` seconds, on the vehicle file's car) and the rest."""
    seconds = first_car_s() if seconds is None else seconds
    split: dict[str, Any] = {"seconds": seconds, "later_drive": any("plan_seed" in r for r in good)}
    ends = {r["seed"]: _first_car_m(r, seconds) for r in good}
    for name in ESTIMATORS + ("causal /segments",):
        entry: dict[str, Any] = {}
        for phase in ("file car", "identified"):
            iri: list[float] = []
            cls: list[bool] = []
            for r in good:
                early = phase == "file car"
                if name == "causal /segments":
                    segs = [q for q in (_get(r, "segments", "causal", "segments") or []) if q[6]]
                    iri += [abs(q[3]) for q in segs if q[3] is not None and (q[0] + 100.0 <= ends[r["seed"]]) == early]
                    cls += [q[4] == q[5] for q in segs if (q[0] + 100.0 <= ends[r["seed"]]) == early]
                    continue
                for q in _get(r, "estimators", name, "iri", "segments") or []:
                    if q[3] is not None and (q[0] + 100.0 <= ends[r["seed"]]) == early:
                        iri.append(abs(q[3]))
                for q in _get(r, "estimators", name, "iso_class", "segments") or []:
                    if (q[0] + 100.0 <= ends[r["seed"]]) == early:
                        cls.append(q[1] == q[2])
            entry[phase] = {"iri": _pct(iri), "class_accuracy": float(np.mean(cls)) if cls else None,
                            "class_segments": len(cls)}
        split[name] = entry
    return split


def _md_phase(s: dict[str, Any]) -> list[str]:
    ph = s.get("by_phase")
    if not ph:
        return []
    later = bool(ph.get("later_drive"))
    first = "on the stored car" if later else "on the file's car"
    L = [f"## Before and after the first identified car (the first {ph['seconds']:g} s of each drive)", "",
         f"| estimator | segments {first}: IRI error median | p95 | class | n | after: IRI error median "
         "| p95 | class | n |", "|---|---|---|---|---|---|---|---|---|"]
    for name in ESTIMATORS + ("causal /segments",):
        a, b = ph[name]["file car"], ph[name]["identified"]
        L.append(f"| {name} | {_f(a['iri']['p50'], 3, True)} | {_f(a['iri']['p95'], 3, True)} | "
                 f"{_f(a['class_accuracy'], 3, True)} | {a['iri']['n']} | {_f(b['iri']['p50'], 3, True)} | "
                 f"{_f(b['iri']['p95'], 3, True)} | {_f(b['class_accuracy'], 3, True)} | {b['iri']['n']} |")
    if later:
        L += ["", (f"Later drives: the first {ph['seconds']:g} s run on the car the earlier drive stored "
                   "(vehicle.start_from), not on config/vehicle.yaml's; after them the drive's own identification "
                   "may replace it (a significant change only)."), ""]
        return L
    L += ["", ("A segment counts as 'on the file's car' when it ends before the car has covered its first "
               f"{ph['seconds']:g} s (identify_s plus identify_apply_delay_s of the shipped graphs): until then "
               "the causal estimators run on config/vehicle.yaml's car, whatever car drives. The smoother "
               "identifies first and smooths the whole record with its car, so it has no such phase; its row "
               "shows the same split for comparison. The drives are 60-120 s, so a third of their segments fall "
               "in the first phase, where a fleet vehicle spends its first half-minute once: the vehicle_store "
               "sink keeps the identified car and vehicle.start_from starts later drives on it "
               "(docs/POPULATION_LATER.md, `tools/evaluate_population.py --later-drive`)."), ""]
    return L


def render_markdown(doc: dict[str, Any], before: dict[str, Any] | None = None) -> str:
    """docs/POPULATION.md of a run (``doc``: :func:`aggregate`'s document), with a baseline run's figures beside
    its own when ``before`` is given."""
    s = doc["summary"]
    L = _md_intro(doc, before)
    L += ["## Targets", ""] + _md_targets(targets_table(s), targets_table(before["summary"]) if before else None) + [""]
    L += _md_r2(s, before)
    L += _md_iri(s)
    L += _md_phase(s)
    L += _md_identification(s)
    L += _md_groups_and_worst(s)
    L += ["", METHOD]
    return "\n".join(L) + "\n"


METHOD = """## Method

Code: tools/population/ (cars, roads, truth, sensors, drives, chain, scoring, report);
CLI tools/evaluate_population.py; tests tests/population/.

**Cars** (tools/population/cars.py, `car_params(seed)` returns a vehicle.yaml dict), each parameter
uniform and independent: ms 250-600 kg; mu 35-90 kg; ks_l 0.7-1.4 x 15 680 N/m; ks_n 0-3 x 1 568 N/m^3;
cs_l 0.6-1.4 x 1 780 N s/m; cs_a -0.7..+0.7 x the car's cs_l; cs_n 0-3 x 100 N (s/m)^0.5; kt 150-300 kN/m.

**Seeds**: training and calibration < 100 000 (roadstream's own simulator); the shared evaluation set
900 000-900 999 (the default); a held-out set 770 000-770 999 (`--seed-base 770000`, for a final check
only). The harness refuses seeds < 100 000. Car, drive plan, road and sensor noise are separate numpy
SeedSequence streams of the seed: the whole drive is a deterministic function of it.

**Drives** (tools/population/drives.py), by seed % 10: joint roads (0, 2, 4, 6, 8: A-E in a random
order, equal lengths, 80-120 s), one class (1, 5, 9: A-E, 60-120 s), the measured profile (3, 7: a
random A-C part, the 533 m of shared/data/real_profile_1.txt less its long-wave trend, a random tail).
Speed 20-90 km/h: a smooth change by up to +-15 % (tanh, 2-6 s) and a 1 % wobble; distance in closed form.
A 10 s lead-in on the same road is integrated and discarded (steady state, filters settled).

**Roads** (tools/population/roads.py): harmonic superposition, 1500 cosines over 0.011-10 cycles/m in
log-spaced bins (frequency random within each bin, random phase), amplitudes from the one-sided ISO 8608
PSD Gd(n) = Gd(n0) (n/n0)^-2, class geometric means 16/64/256/1024/4096 e-6 m^3; class changes
cross-faded over 10 m (raised cosine; continuous elevation and slope); sampled every 0.025 m, cubic spline.

**Truth** (tools/population/truth.py): Eq. 3-5 as printed (Fc = cs_l v + cs_a |v| + cs_n sqrt|v| sgn v,
Fs = ks_l d + ks_n d^3, ms zs'' = -Fs - Fc, mu zu'' = Fs + Fc - kt (zu - zr)), scipy.integrate.solve_ivp
DOP853, rtol 1e-9, atol 1e-10 m / 1e-8 m/s, max_step 2 ms, read at 1 kHz from the dense output.

**Sensors** (tools/population/sensors.py): per channel 4th-order Butterworth low-pass at 40 Hz applied
causally at 1 kHz (its ~10 ms delay stays in the data), sampled at 100 Hz at a per-drive phase of 0-9 ms
off the chain's 10 ms grid, scale 0.98-1.02, bias +-0.05 m/s^2, white noise sigma 0.01-0.05 m/s^2; speed at
50 Hz, 1-19 ms after the acceleration instants, +-0.02 m/s noise, 0.01 km/h resolution; GPS 10 Hz on a
straight line at a random heading, 1 m noise. No deflection channel. Times are epoch ns (2024-05-01).

**Scoring** (tools/population/scoring.py): an estimate at log time L is compared with the true road at
the car's true distance at t = L - epoch (no lag fitted). M2 in-band R^2 (0.5-30 m, 30 m edges cut) over
the whole drive; per class: R^2 of the same band-passed pair within each route part, more than 10 m from
a part boundary (5 m beyond the cross-fade) and 30 m from either end of the drive; M4 standard IRI per 100 m; \
M3 ISO class per 100 m (roadstream.analysis is the measuring
stick). Identification: ratios ks_l/ms, cs_l/ms, cs_a/ms, kt/mu of `roadstream identify`'s vehicle file
(or, when its fit is not reliable and it writes none, of its printout) and of the /vehicle/identified
topic when a graph writes one, against the truth car's.
"""
