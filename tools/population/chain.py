"""Run roadstream's shipped chain on a recording, as a user would, and read what it wrote.

    roadstream replay IN --out causal.mcap                                (config/replay.yaml)
    roadstream replay IN --out reprocess.mcap --graph config/reprocess.yaml
    roadstream identify IN --out identified.yaml

through their Python equivalents (roadstream.cli.commands.cmd_replay and roadstream.cli.main:
the same code the CLI runs, without a new interpreter per call). The graphs use config/vehicle.yaml,
the nominal car: nothing about the truth car is passed.

Estimators read: ``narx`` /estimate/narx, ``pasckf`` /estimate/pasckf, ``fused`` /estimate/road
(all from the causal graph), ``smoother`` /estimate/smoother (reprocess graph); ``/segments`` of
both graphs; ``/vehicle/identified`` where a graph writes it (read tolerantly, see
``parse_identified``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ESTIMATOR_TOPICS", "REPO", "ChainOutput", "graph_variant", "parse_identified", "read_outputs",
           "run_chain"]

REPO = Path(__file__).resolve().parents[2]
#: the checkout whose config/ graphs run (tools/evaluate_population.py --roadstream DIR sets it)
ROADSTREAM = Path(os.environ.get("POPULATION_ROADSTREAM") or REPO)
CAUSAL_GRAPH = ROADSTREAM / "config" / "replay.yaml"
REPROCESS_GRAPH = ROADSTREAM / "config" / "reprocess.yaml"
NOMINAL_VEHICLE = ROADSTREAM / "config" / "vehicle.yaml"

#: estimator name -> (graph, topic)
ESTIMATOR_TOPICS: dict[str, tuple[str, str]] = {
    "narx": ("causal", "/estimate/narx"),
    "pasckf": ("causal", "/estimate/pasckf"),
    "fused": ("causal", "/estimate/road"),
    "smoother": ("reprocess", "/estimate/smoother"),
}


@dataclass
class ChainOutput:
    """What the chain wrote: estimates (log time ns, elevation), segments, identification, notes."""

    estimates: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    segments: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    identified_topic: dict[str, Any] | None = None
    identify_cli: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


def _replay(rec: Path, out: Path, graph: Path) -> tuple[int, str]:
    from roadstream.cli.commands import cmd_replay

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        code = cmd_replay(str(rec), out_path=str(out), graph=str(graph), status=False, out=buf)
    return int(code), buf.getvalue()


def run_identify(rec: Path, out_yaml: Path) -> dict[str, Any]:
    """``roadstream identify REC --out out_yaml`` (defaults otherwise); its ratios, parsed tolerantly.

    Returns {"exit": code, "ok": bool, "vehicle": dict | None (the written file), "ratios_rel":
    {"ks/ms": x, ...} relative to the nominal car (from its printout), "stdout": text}.
    """
    import yaml

    from roadstream.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            code = main(["identify", str(rec), "--out", str(out_yaml)])
        except SystemExit as exc:  # argparse on an option that does not exist any more
            code = int(exc.code or 1)
    text = buf.getvalue()
    rel = {m.group(1): float(m.group(2)) for m in re.finditer(r"^\s+(\S+/\S+)\s+x\s+([-+0-9.eE]+)", text, re.MULTILINE)}
    vehicle = None
    if out_yaml.is_file():
        try:
            vehicle = _scalars(yaml.safe_load(out_yaml.read_text()) or {})
        except (OSError, yaml.YAMLError):
            vehicle = None
    return {"exit": code, "ok": code == 0 and vehicle is not None, "vehicle": vehicle, "ratios_rel": rel,
            "stdout": text[-2000:]}


def parse_identified(msg: dict[str, Any], nominal: dict[str, float]) -> dict[str, float]:
    """SI ratios (ks_l/ms 1/s^2, cs_l/ms and cs_a/ms 1/s, kt/mu 1/s^2) from a /vehicle/identified message.

    Accepted, first found wins: a ``vehicle`` (or ``identified``) dict of absolute parameters;
    keys with the vehicle file's symbols (``ks_l/ms``, ``cs_l/ms``, ``cs_a/ms``, ``kt/mu``, or with ``_``
    for ``/``: ``ks_l_ms``), at the top level or in a ``coefficients`` dict, taken as SI ratios (what
    roadstream's identification stage writes); a ``ratios`` dict in roadstream.kernels.vehicle_id's
    older convention (``ks/ms``, ``cs/ms``, ``kt/mu`` relative to the nominal car). What is missing is
    left out.
    """
    out: dict[str, float] = {}

    def num(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)

    veh = msg.get("vehicle") or msg.get("identified")
    if isinstance(veh, dict) and all(num(veh.get(k)) for k in ("ms", "ks_l", "cs_l")):
        v = {k: float(x) for k, x in veh.items() if num(x)}
        out.update({"ks_l/ms": v["ks_l"] / v["ms"], "cs_l/ms": v["cs_l"] / v["ms"]})
        if "cs_a" in v:
            out["cs_a/ms"] = v["cs_a"] / v["ms"]
        if "kt" in v and "mu" in v:
            out["kt/mu"] = v["kt"] / v["mu"]
    coef = msg.get("coefficients") if isinstance(msg.get("coefficients"), dict) else {}
    for key in ("ks_l/ms", "cs_l/ms", "cs_a/ms", "kt/mu"):
        for d in (msg, coef):
            for k in (key, key.replace("/", "_")):
                if key not in out and num(d.get(k)):
                    out[key] = float(d[k])
    rel = msg.get("ratios") if isinstance(msg.get("ratios"), dict) else {}
    base = {"ks/ms": ("ks_l/ms", nominal["ks_l"] / nominal["ms"]),
            "cs/ms": ("cs_l/ms", nominal["cs_l"] / nominal["ms"]),
            "kt/mu": ("kt/mu", nominal["kt"] / nominal["mu"])}
    for key, (name, b) in base.items():
        if name not in out and num(rel.get(key)):
            out[name] = float(rel[key]) * b
    return out


def read_outputs(files: dict[str, Path], out: ChainOutput) -> None:
    from roadstream.io.mcap_io import iter_json_messages, topics_of

    for graph, path in files.items():
        if not path.is_file():
            out.notes.append(f"{graph}: no output file")
            continue
        topics = topics_of(path)
        for name, (g, topic) in ESTIMATOR_TOPICS.items():
            if g != graph:
                continue
            if topic not in topics:
                out.notes.append(f"{graph}: no {topic}")
                continue
            t, z = [], []
            for _tp, ti, msg in iter_json_messages(path, [topic]):
                t.append(ti)
                e = msg.get("elevation")
                z.append(np.nan if e is None else float(e))
            out.estimates[name] = (np.asarray(t, np.int64), np.asarray(z, float))
        if "/segments" in topics:
            out.segments[graph] = [(ti, msg) for _tp, ti, msg in iter_json_messages(path, ["/segments"])]
        if "/vehicle/identified" in topics:
            msgs = [msg for _tp, _t, msg in iter_json_messages(path, ["/vehicle/identified"])]
            if msgs and out.identified_topic is None:  # the causal graph's (read first), its last word
                out.identified_topic = {"graph": graph, "message": msgs[-1], "count": len(msgs)}


def graph_variant(base: Path, dest: Path, *, start_from: Path | None = None, store: Path | None = None) -> Path:
    """``base`` (a shipped graph) written to ``dest`` with its vehicle file made absolute and, optionally,
    ``vehicle.start_from`` (start on a stored car) and a ``vehicle_store`` stage on the pasckf stage's
    output (keep the car it identifies): a fleet vehicle's graph, as config/fleet_vehicle.yaml has it."""
    import yaml

    g = yaml.safe_load(base.read_text())
    veh = g.setdefault("vehicle", {})
    if veh.get("params"):
        veh["params"] = str((base.parent / veh["params"]).resolve())
    if start_from is not None:
        veh["start_from"] = str(start_from.resolve())
    if store is not None:
        src = next(st["id"] for st in g["stages"] if st["plugin"] == "pasckf")
        g["stages"].append({"id": "store", "plugin": "vehicle_store", "params": {"path": str(store.resolve())},
                            "inputs": {"in": f"{src}.out"}})
    dest.write_text(yaml.safe_dump(g, sort_keys=False))
    return dest


def run_chain(rec: Path, workdir: Path, identify: bool = True,
              graphs: dict[str, Path] | None = None) -> ChainOutput:
    """Both graphs (``graphs``: "causal" and "reprocess" in place of the shipped ones) and ``roadstream
    identify`` on ``rec``; outputs go to ``workdir``."""
    import time

    workdir.mkdir(parents=True, exist_ok=True)
    out = ChainOutput()
    files = {"causal": workdir / "causal.mcap", "reprocess": workdir / "reprocess.mcap"}
    use = {"causal": CAUSAL_GRAPH, "reprocess": REPROCESS_GRAPH, **(graphs or {})}
    for graph, g in use.items():
        t0 = time.perf_counter()
        try:
            code, log = _replay(rec, files[graph], g)
        except Exception as exc:  # noqa: BLE001 - a failing chain is a result, reported per drive
            code, log = 1, f"{type(exc).__name__}: {exc}"
        out.seconds[f"replay_{graph}"] = time.perf_counter() - t0
        if code != 0:
            out.notes.append(f"replay {graph} exited {code}: {log.strip()[-300:]}")
        for line in log.splitlines():
            if "identification" in line and line not in out.notes:
                out.notes.append(line.strip()[:300])
    read_outputs(files, out)
    if identify:
        t0 = time.perf_counter()
        try:
            out.identify_cli = run_identify(rec, workdir / "identified.yaml")
        except Exception as exc:  # noqa: BLE001
            out.identify_cli = {"exit": 1, "ok": False, "vehicle": None, "ratios_rel": {},
                                "stdout": f"{type(exc).__name__}: {exc}"}
        out.seconds["identify"] = time.perf_counter() - t0
    return out


def _scalars(d: dict[str, Any]) -> dict[str, float]:
    """The numeric scalar entries of a vehicle file (curves and other entries left out)."""
    return {str(k): float(v) for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def nominal_vehicle() -> dict[str, float]:
    import yaml

    return _scalars(yaml.safe_load(NOMINAL_VEHICLE.read_text()) or {})


def dumps(obj: Any) -> str:
    return json.dumps(obj, indent=1, default=float)
