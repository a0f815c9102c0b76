"""``roadstream fleet-demo --vehicles K --out DIR``: K synthetic vehicles build one map over Zenoh.

By default the cars drive a street network (``--network FILE``, default
``config/network/demo_streets.geojson``: :func:`run_demo` with ``network``; docs/network.md):
each car its own route through the intersections (:data:`NETWORK_ROUTES`), both directions,
its own speed, over the same road per lane, and the map's segments are fixed to the ways'
chainage (``<way>:<+|->:<chainage>``); the evaluation is against the truth IRI of every fixed
segment (:func:`truth_network`). ``--network none`` (``network=None``) is the straight road below.

Each vehicle has its own suspension (VehicleParams scaled), speed, error level and noise
seed, and drives the same road (same route, same road seed) from the same start, some of
it only part of the way (overlapping routes). Each vehicle's graph

    synthetic -> resampler -> narx -> pasckf -> arbiter -> segments -> zenoh_sink

publishes ``roadstream/@v1/vehicle/<id>/segments`` to the in-process aggregator
(:class:`~roadstream.fleet.service.FleetService`, loopback TCP, multicast off), which
fuses them into ``DIR/map.sqlite`` (a fresh one: an earlier run's map in DIR is removed).
Then it calibrates every vehicle (:mod:`roadstream.fleet.calibration`) on a *surveyed*
stretch of the route (``reference_m``, default 500-800 m: three 100 m segments whose IRI
is taken from the true road, as a profilometer survey of a calibration site would give it)
and re-fuses the map. The demo writes ``DIR/map.geojson`` (``iri``,
``road_class``, ``confidence``, ``passes`` on every feature), ``DIR/map.png``,
``DIR/summary.json`` (fused and per-vehicle class accuracy and IRI error against the
truth road, calibrated and not, on the segments outside the surveyed stretch, and the
calibration) and, per vehicle, ``DIR/vehicles/<id>/{graph.yaml,vehicle.yaml}`` (the graph
runs alone with ``roadstream run``, given an aggregator at its ``zenoh.connect`` endpoint).

Each simulated car is the nominal car scaled by its ``scale`` factors, and its
``vehicle.yaml`` (what the PASCKF is told) is that car; the NARX was trained on the
nominal car only, so each car's estimate carries an amplitude error of its own (measured:
the ratio of a car's segment IRI to the truth is constant within ~2 % along the route and
0.91-1.02 between cars), which the calibration takes out.
``estimator="standin"`` replaces narx -> pasckf -> arbiter with ``truth_standin``
(:mod:`roadstream.fleet.standin`: the truth road with an emulated error), to test the
fusion alone.

Truth (EVALUATION.md M3, M4): the road is regenerated from the route and road seed
(:func:`roadstream.physics.road.generate_route`, what the synthetic source drives on);
per 100 m segment, the standard IRI (golden car started 20 m before the segment, as the
segment stage does) and the ISO 8608 class of the fitted Gd(n0). A map segment maps to
the truth segment under its midpoint, projected onto the route (GpsSpec start + heading).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roadstream.io.zenoh_session import free_loopback_port as _free_port

__all__ = [
    "DEFAULT_NETWORK",
    "DEFAULT_REFERENCE_M",
    "DEFAULT_ROAD_SEED",
    "DEFAULT_ROUTE",
    "DemoVehicle",
    "calibrate_on_survey",
    "evaluate",
    "NETWORK_ROUTES",
    "add_network_arguments",
    "demo_network_from_args",
    "evaluate_network",
    "make_fleet",
    "network_vehicle_graph",
    "run_demo",
    "truth_network",
    "truth_segments",
    "vehicle_graph",
]

DEFAULT_ROUTE = "A:300,B:400,C:500,D:400,C:200,B:200"
DEFAULT_ROAD_SEED = 7
DEFAULT_REFERENCE_M = (500.0, 800.0)  # the surveyed calibration stretch: segments 5-7 (B, B, C)
SPEEDS_KMH = (36.0, 45.0, 54.0, 40.0, 50.0, 60.0, 30.0)
DEFAULT_NETWORK = Path(__file__).resolve().parents[2] / "config" / "network" / "demo_streets.geojson"
# routes over demo_streets.geojson (way:from_m:to_m legs through its intersections): an Euler circuit of the
# grid's 24 directed 300 m blocks with no U-turn, cut in three, and the same circuit reversed, cut in two; so
# five cars drive every block of every street in both directions twice (no two routes alike, turns and
# straight crossings)
NETWORK_ROUTES = (
    "eichenweg:0:300;ahornstrasse:0:600;ulmenring:300:600;birkenallee:600:0;eichenweg:600:0",
    "lindenweg:0:600;ulmenring:0:300;ahornstrasse:600:300;kastanienstrasse:300:600;birkenallee:300:600;"
    "ulmenring:600:0",
    "lindenweg:600:300;kastanienstrasse:0:300;ahornstrasse:300:0;eichenweg:300:600;birkenallee:0:300;"
    "kastanienstrasse:600:0;lindenweg:300:0",
    "lindenweg:0:300;kastanienstrasse:0:600;birkenallee:300:0;eichenweg:600:300;ahornstrasse:0:300;"
    "kastanienstrasse:300:0;lindenweg:300:600;ulmenring:0:600;birkenallee:600:300;kastanienstrasse:600:300",
    "ahornstrasse:300:600;ulmenring:300:0;lindenweg:600:0;eichenweg:0:600;birkenallee:0:600;ulmenring:600:300;"
    "ahornstrasse:600:0;eichenweg:300:0",
)
DEFAULT_SURVEY_WAYS = ("lindenweg",)  # the calibration survey: both directions of one street
SCALES = ({"ms": 1.0}, {"ms": 1.2, "kt": 0.9}, {"ms": 0.85, "cs_l": 1.15}, {"ms": 1.1, "ks_l": 1.2},
          {"ms": 0.95, "kt": 1.1, "cs_l": 0.9})


@dataclass(frozen=True)
class DemoVehicle:
    """One emulated car: id, suspension factors, speed, stand-in error level, seed, share of the route."""

    vehicle_id: str
    scale: dict[str, float]
    speed_kmh: float
    quality: float  # 1 = the best; the stand-in's errors scale with it
    noise_seed: int
    route_share: float = 1.0

    def standin_params(self) -> dict[str, float | int]:
        q = self.quality
        return {"noise_m": 1e-4 * q, "gain_sigma": 0.03 * q, "sigma_m": 5e-4 * q, "seed": self.noise_seed}


def make_fleet(k: int, seed: int = 0) -> list[DemoVehicle]:
    """K vehicles, deterministic in ``seed``; every third drives 60 % of the route."""
    return [DemoVehicle(f"car{i + 1}", dict(SCALES[i % len(SCALES)]), SPEEDS_KMH[i % len(SPEEDS_KMH)],
                        1.0 + 0.15 * (i % 5), 1000 * seed + i + 1, 0.6 if i % 3 == 2 else 1.0)
            for i in range(k)]


def _route_length(route: str) -> float:
    from roadstream.physics.road import parse_route

    return float(sum(s.length_m for s in parse_route(route)))


def vehicle_graph(v: DemoVehicle, route: str, road_seed: int, endpoint: str, params_file: str,
                  estimator: str = "chain", segment_params: dict[str, Any] | None = None) -> dict[str, Any]:
    """The vehicle's graph as a mapping (what ``graph.yaml`` holds).

    ``estimator="chain"`` (default) runs the real estimators (narx -> pasckf -> arbiter; the segments'
    IRI and class from the PASCKF's road, ``segment_params`` overrides); ``"standin"`` replaces them
    with the truth road plus an emulated error, to test the fusion alone.
    """
    from roadstream.stages.synthetic import SyntheticParams

    src: dict[str, Any] = {"route": route, "speed_kmh": v.speed_kmh, "seed": road_seed}
    if "road_seed" in SyntheticParams.__dataclass_fields__:  # once roadstream/stages/synthetic.py separates the seeds
        src.update(road_seed=road_seed, seed=v.noise_seed)
    if v.route_share < 1.0:
        src["duration_s"] = round(v.route_share * _route_length(route) / (v.speed_kmh / 3.6), 2)
    return {
        "version": 1, "clock": "fast", "batch": {"replay_samples": 1000},
        "vehicle": {"id": v.vehicle_id, "params": params_file},
        "zenoh": {"mode": "peer", "connect": [endpoint], "scouting_multicast": False, "status_period_s": 0,
                  "control": False},
        "stages": [
            {"id": "car", "plugin": "synthetic", "params": src},
            {"id": "grid", "plugin": "resampler",
             "inputs": {"suspension": "car.suspension", "speed": "car.speed", "gps": "car.gps"}},
            *(_chain() if estimator == "chain" else [
                # STAND-IN for the estimator chain: the truth road with an emulated error
                {"id": "estimate", "plugin": "truth_standin", "params": v.standin_params(),
                 "inputs": {"in": "grid.out", "truth": "car.truth"}}]),
            {"id": "segments", "plugin": "segments", "params": _segment_params(estimator, segment_params),
             "inputs": {"in": "estimate.out"}},
            {"id": "publish", "plugin": "zenoh_sink", "params": {"topics": ["/segments"], "liveliness": False},
             "inputs": {"segments": "segments.out"}},
        ],
    }


def _segment_params(estimator: str, given: dict[str, Any] | None) -> dict[str, Any]:
    """IRI and class from the PASCKF's road with the real chain (it is told each car's suspension)."""
    if given is not None:
        return given
    return {"elevation_column": "elevation"} if estimator == "chain" else {}


def _chain() -> list[dict[str, Any]]:
    return [
        {"id": "narx", "plugin": "narx", "inputs": {"in": "grid.out"}},
        {"id": "pasckf", "plugin": "pasckf", "params": {"sigma_acc": 0.001}, "inputs": {"in": "narx.out"}},
        {"id": "estimate", "plugin": "arbiter", "params": {"mode": "fusion"}, "inputs": {"in": "pasckf.out"}},
    ]


@dataclass(frozen=True)
class TruthSegment:
    start_m: float
    iri: float
    road_class: str


def truth_segments(route: str, road_seed: int, length_m: float = 100.0, lead_in_m: float = 20.0,
                   dx: float = 0.05) -> list[TruthSegment]:
    """Standard IRI and ISO class of every full ``length_m`` segment of the true road."""
    from roadstream.analysis.iri import iri_cumulative
    from roadstream.analysis.iso8608 import fit_gd_n0
    from roadstream.physics.road import generate_route

    prof = generate_route(route, seed=road_seed, dx=dx)
    y = prof.elevation
    n_seg = int(round(length_m / dx))
    lead = int(round(lead_in_m / dx))
    out = []
    for k in range(int((y.size - 1) // n_seg)):
        i0, i1 = k * n_seg, (k + 1) * n_seg
        j0 = max(0, i0 - lead)
        c = iri_cumulative(y[j0:i1 + 1], dx)
        a, b = i0 - j0, min(i1 - j0, int(np.flatnonzero(np.isfinite(c))[-1]))
        iri = float((c[b] * b - c[a] * a) / (b - a))
        seg = y[i0:i1]
        out.append(TruthSegment(k * length_m, iri, fit_gd_n0(seg - seg.mean(), dx).road_class))
    return out


def _along_m(lat: float, lon: float) -> float:
    from roadstream.physics.sensors import EARTH_RADIUS_M, GpsSpec

    g = GpsSpec()
    north = math.radians(lat - g.latitude) * EARTH_RADIUS_M
    east = math.radians(lon - g.longitude) * EARTH_RADIUS_M * math.cos(math.radians(g.latitude))
    h = math.radians(g.heading_deg)
    return north * math.cos(h) + east * math.sin(h)


def _calibrated(p: dict[str, Any]) -> tuple[float, str]:
    """A stored pass's IRI and class once its factor is applied (as the aggregator fuses it)."""
    from roadstream.analysis.iso8608 import classify

    f = float(p.get("factor") or 1.0)
    gq = p.get("gq_n0")
    letter = classify(gq * f * f) if f != 1.0 and gq is not None and gq > 0 else p["road_class"]
    return p["iri"] * f, letter


def _score(pairs: list[tuple[float, str, TruthSegment]]) -> dict[str, float]:
    if not pairs:
        return {"segments": 0, "class_accuracy": math.nan, "iri_median_abs_rel_error": math.nan}
    err = [abs(iri - t.iri) / t.iri for iri, _, t in pairs]
    return {"segments": len(pairs), "class_accuracy": float(np.mean([c == t.road_class for _, c, t in pairs])),
            "iri_median_abs_rel_error": float(np.median(err))}


def evaluate(store: Any, route: str, road_seed: int, exclude: frozenset[int] = frozenset(),
             calibrated: bool = True) -> dict[str, Any]:
    """M3/M4 of the fused map and of each vehicle's own passes against the truth road.

    ``exclude``: truth segment indices left out (the calibration's reference segments).
    ``calibrated``: score the vehicles' passes with their calibration factors applied (the
    fused map is scored as it stands).
    """
    truth = truth_segments(route, road_seed)
    fused: list[tuple[float, str, TruthSegment]] = []
    single: dict[str, list[tuple[float, str, TruthSegment]]] = {}
    for cell in store.cells():
        k = int(_along_m(cell.mid_lat, cell.mid_lon) // 100.0)
        if not 0 <= k < len(truth) or k in exclude:
            continue
        fused.append((cell.iri, cell.road_class, truth[k]))
        for p in store.passes_of(cell.key):
            iri, letter = _calibrated(p) if calibrated else (p["iri"], p["road_class"])
            single.setdefault(p["vehicle"], []).append((iri, letter, truth[k]))
    per_vehicle = {v: _score(pairs) for v, pairs in sorted(single.items())}
    full = {v: s for v, s in per_vehicle.items() if s["segments"] == len(fused)} or per_vehicle
    best_acc = max(s["class_accuracy"] for s in full.values()) if full else math.nan
    best_err = min(s["iri_median_abs_rel_error"] for s in full.values()) if full else math.nan
    return {"fused": _score(fused), "vehicles": per_vehicle, "best_single_class_accuracy": best_acc,
            "best_single_iri_error": best_err, "truth_segments": len(truth) - len(exclude),
            "excluded_segments": sorted(exclude), "calibrated": calibrated,
            "note": "best single = over the vehicles that drove the whole route"}


def calibrate_on_survey(store: Any, route: str, road_seed: int, reference_m: tuple[float, float],
                        min_passes: int = 3) -> tuple[frozenset[int], dict[str, Any]]:
    """Give the map segments inside ``reference_m`` their true IRI (the survey) and calibrate every vehicle.

    Returns the truth segment indices used as reference and the fitted calibration.
    """
    truth = truth_segments(route, road_seed)
    lo, hi = reference_m
    used: set[int] = set()
    refs = []
    for cell in store.cells():
        along = _along_m(cell.mid_lat, cell.mid_lon)
        k = int(along // 100.0)
        if 0 <= k < len(truth) and lo <= along < hi:
            refs.append((cell.key, truth[k].iri, f"survey of the true road, {k * 100}-{k * 100 + 100} m"))
            used.add(k)
    store.set_reference(refs)
    return frozenset(used), store.calibrate(min_passes=min_passes)




# ---- the street-network demo ---------------------------------------------------------------
def add_network_arguments(parser: Any) -> None:
    """``fleet-demo``'s network options (roadstream.fleet.__init__ adds them to its parser)."""
    parser.add_argument("--network", default="default", metavar="FILE",
                        help="street network to drive (GeoJSON or OSM XML); default: "
                             "config/network/demo_streets.geojson; 'none': the straight road of --route")


def demo_network_from_args(args: Any) -> Path | None:
    """The network ``run_demo`` gets from the parsed options: None for the straight road (``--network none``,
    or ``--route`` given without ``--network``)."""
    value = getattr(args, "network", "default")
    if value in (None, "none"):
        return None
    if value == "default":
        return None if getattr(args, "route", None) else DEFAULT_NETWORK
    return Path(value)


def network_vehicle_graph(v: DemoVehicle, network_file: str, legs: str, road_seed: int, endpoint: str,
                          params_file: str, estimator: str = "chain",
                          segment_params: dict[str, Any] | None = None) -> dict[str, Any]:
    """A vehicle's graph on the street network: the source follows ``legs``, segments fixed to the ways."""
    g = vehicle_graph(v, DEFAULT_ROUTE, road_seed, endpoint, params_file, estimator, segment_params)
    g["stages"][0]["params"] = {"network": network_file, "legs": legs, "speed_kmh": v.speed_kmh,
                                "seed": v.noise_seed, "road_seed": road_seed}
    seg = next(st for st in g["stages"] if st["id"] == "segments")
    seg["params"] = {**seg["params"], "network": network_file}
    return g


@dataclass(frozen=True)
class TruthNetSegment:
    way: str
    direction: int
    chainage_start: float
    chainage_end: float
    iri: float
    road_class: str


def truth_network(net: Any, road_seed: int, length_m: float = 100.0, lead_in_m: float = 20.0,
                  edge_tol_m: float = 1.0) -> dict[str, TruthNetSegment]:
    """The truth of every fixed segment (key ``<way>:<+|->:<chainage_start>``), from the lane's true road.

    The rules of the segments stage's network mode (roadstream.kernels.segments): bins of ``length_m``
    along the way (a tail under half a bin joins the last), the golden car started ``lead_in_m`` before the
    bin on the same lane but never across a junction, IRI over exactly the bin; the class from Gd(n0).
    """
    from roadstream.analysis.iri import iri_cumulative
    from roadstream.analysis.iso8608 import fit_gd_n0
    from roadstream.kernels.segments import _way_bins

    from .network import lane_profile
    from .passes import network_key

    out: dict[str, TruthNetSegment] = {}
    for wid, w in net.ways.items():
        edges = _way_bins(w.length, length_m)
        for direc in (1, -1):
            chain, z = lane_profile(w, direc, road_seed)
            du = w.length / (z.size - 1)
            junc_u = np.array(sorted(w.length - j if direc < 0 else j for j in w.junctions))
            for e0, e1 in zip(edges[:-1], edges[1:], strict=True):
                u0, u1 = (e0, e1) if direc > 0 else (w.length - e1, w.length - e0)
                ul = max(u0 - lead_in_m, 0.0, float(junc_u[junc_u <= u0 + edge_tol_m].max(initial=0.0)))
                il, i0, i1 = (int(round(u / du)) for u in (ul, u0, u1))
                c = iri_cumulative(z[il:i1 + 1], du)
                a, b = i0 - il, min(i1 - il, int(np.flatnonzero(np.isfinite(c))[-1]))
                iri = float((c[b] * b - c[a] * a) / (b - a))
                seg = z[i0:i1]
                cls = fit_gd_n0(seg - seg.mean(), du).road_class
                out[network_key(wid, direc, e0)] = TruthNetSegment(wid, direc, float(e0), float(e1), iri, cls)
    return out


def _stats(err: list[float]) -> dict[str, float]:
    if not err:
        return {"median": math.nan, "worst": math.nan, "p90": math.nan}
    return {"median": float(np.median(err)), "worst": float(np.max(err)),
            "p90": float(np.percentile(err, 90))}


def evaluate_network(store: Any, truth: dict[str, TruthNetSegment], exclude: frozenset[str] = frozenset(),
                     calibrated: bool = True) -> dict[str, Any]:
    """The fused map and each vehicle's passes against the truth of the fixed segments, and the coverage.

    ``exclude``: keys left out of the scores (the survey the vehicles were calibrated on).
    Coverage: per way, the vehicles that drove it, the map segments per direction and the fewest passes.
    """
    fused: list[float] = []
    cls_ok: list[bool] = []
    single: dict[str, list[float]] = {}
    worst_key, worst = "", -1.0
    ways: dict[str, dict[str, Any]] = {}
    for cell in store.cells():
        t = truth.get(cell.key)
        if t is None:
            continue
        wv = ways.setdefault(t.way, {"vehicles": set(), "segments": {"+": 0, "-": 0}, "min_passes": None})
        wv["segments"]["+" if t.direction > 0 else "-"] += 1
        wv["min_passes"] = cell.passes if wv["min_passes"] is None else min(wv["min_passes"], cell.passes)
        passes = store.passes_of(cell.key)
        wv["vehicles"].update(p["vehicle"] for p in passes)
        if cell.key in exclude:
            continue
        e = abs(cell.iri - t.iri) / t.iri
        fused.append(e)
        cls_ok.append(cell.road_class == t.road_class)
        if e > worst:
            worst, worst_key = e, cell.key
        for p in passes:
            iri = _calibrated(p)[0] if calibrated else p["iri"]
            single.setdefault(p["vehicle"], []).append(abs(iri - t.iri) / t.iri)
    coverage = {w: {"vehicles": sorted(v["vehicles"]), "segments": v["segments"],
                    "min_passes": v["min_passes"]} for w, v in sorted(ways.items())}
    multi = [v for v in coverage.values() if len(v["vehicles"]) >= 2]
    return {"fused": {"segments": len(fused),
                      "class_accuracy": float(np.mean(cls_ok)) if cls_ok else math.nan,
                      "iri_abs_rel_error": _stats(fused), "worst_segment": worst_key},
            "vehicles": {v: {"passes": len(e), "iri_abs_rel_error": _stats(e)}
                         for v, e in sorted(single.items())},
            "coverage": coverage,
            "streets_by_2_or_more_vehicles": len(multi),
            "their_fewest_passes": min((v["min_passes"] for v in multi), default=None),
            "excluded_segments": sorted(exclude), "calibrated": calibrated}


def calibrate_on_ways(store: Any, truth: dict[str, TruthNetSegment], ways: tuple[str, ...],
                      min_passes: int = 3) -> tuple[frozenset[str], dict[str, Any]]:
    """The surveyed ``ways``' segments (both ways) get their true IRI, then every car is calibrated."""
    refs = [(c.key, truth[c.key].iri, f"survey of the true road, {c.key}") for c in store.cells()
            if c.key in truth and truth[c.key].way in ways]
    store.set_reference(refs)
    return frozenset(r[0] for r in refs), store.calibrate(min_passes=min_passes)


def _run_fleet(fleet: list[DemoVehicle], graphs: list[dict[str, Any]], out: Path, store: Any, endpoint: str,
               log: Any) -> list[dict[str, Any]]:
    """Run each vehicle's graph in-process against the in-process aggregator (loopback Zenoh); the runs."""
    import yaml  # type: ignore[import-untyped]

    from roadstream.core.graph import ZenohSettings, compile_graph, parse_graph
    from roadstream.core.runtime import Runtime
    from roadstream.io.zenoh_session import open_session
    from roadstream.physics.vehicle import VehicleParams

    from .service import FleetService, query_map

    agg_session = open_session(ZenohSettings(mode="peer", listen=(endpoint,)))
    svc = FleetService(store, agg_session).start()
    expected = svc.handled
    runs = []
    try:
        for v, g in zip(fleet, graphs, strict=True):
            vdir = out / "vehicles" / v.vehicle_id
            vdir.mkdir(parents=True, exist_ok=True)
            (vdir / "vehicle.yaml").write_text(yaml.safe_dump(VehicleParams().scaled(**v.scale).to_dict(),
                                                              sort_keys=False))
            (vdir / "graph.yaml").write_text(yaml.safe_dump(g, sort_keys=False))
            plan = compile_graph(parse_graph(g, base_dir=vdir, path=vdir / "graph.yaml"))
            session = open_session(ZenohSettings(mode="peer", connect=(endpoint,)))
            try:
                _handshake(session, query_map)
                rt = Runtime(plan, zenoh_provider=_provider(session))
                summary = rt.run()
                n = int(summary.stages["segments"]["samples_out"])
                expected += n
                arrived = svc.wait_for(expected, timeout=10.0)
            finally:
                session.close()
            runs.append({**asdict(v), "segments": n, "all_arrived": arrived, "wall_s": round(summary.wall_s, 2),
                         "errors": [e["message"] for e in summary.errors]})
            log(f"fleet-demo: {v.vehicle_id} {v.speed_kmh:g} km/h, suspension x{v.scale}, quality {v.quality:g}: "
                f"{n} segments published{'' if arrived else ' (NOT all arrived)'}")
    finally:
        svc.stop()
        agg_session.close()
    return runs


def _fresh_store(out: Path, log: Any) -> Any:
    from .store import MapStore

    out.mkdir(parents=True, exist_ok=True)
    for old in ("map.sqlite", "map.sqlite-wal", "map.sqlite-shm"):  # a demo builds a fresh map
        if (out / old).exists():
            (out / old).unlink()
            if old == "map.sqlite":
                log(f"fleet-demo: removed the previous run's {out / old}")
    return MapStore(out / "map.sqlite")


def run_network_demo(vehicles: int, out: str | Path, network: str | Path = DEFAULT_NETWORK, *,
                     routes: tuple[str, ...] = NETWORK_ROUTES, road_seed: int = DEFAULT_ROAD_SEED,
                     seed: int = 0, port: int | None = None, png: bool = True, log: Any = print,
                     estimator: str = "chain",
                     survey_ways: tuple[str, ...] | None = DEFAULT_SURVEY_WAYS,
                     fleet: list[DemoVehicle] | None = None) -> dict[str, Any]:
    """K cars over a street network (module docstring); the summary (also ``DIR/summary.json``).

    Car i drives ``routes[i % len(routes)]`` at its own speed; ``survey_ways``: the streets whose true IRI
    calibrates the vehicles (their segments are left out of the scores); None: no calibration.
    ``fleet``: the cars (default :func:`make_fleet`; each drives its whole route).
    """
    import shutil

    from .geojson import write_geojson
    from .network import load_network
    from .service import map_geojson

    if vehicles < 1:
        raise ValueError(f"fleet-demo: --vehicles must be >= 1, got {vehicles}")
    if not routes:
        raise ValueError("fleet-demo: no routes")
    out = Path(out)
    t0 = time.monotonic()
    net = load_network(network)
    local = out / ("network" + (Path(network).suffix or ".geojson"))
    out.mkdir(parents=True, exist_ok=True)
    if Path(network).resolve() != local.resolve():
        shutil.copyfile(network, local)
    for r in routes:  # a bad route fails here, before any car drives
        from .network import parse_legs

        net.check_legs(parse_legs(r))
    store = _fresh_store(out, log)
    if hasattr(store, "aggregator"):
        store.aggregator.network = net  # the network segments' geometry from the ways themselves
    endpoint = f"tcp/127.0.0.1:{port or _free_port()}"
    if fleet is None:
        fleet = [DemoVehicle(v.vehicle_id, v.scale, v.speed_kmh, v.quality, v.noise_seed)
                 for v in make_fleet(vehicles, seed)]
    fleet = fleet[:vehicles]
    graphs = [network_vehicle_graph(v, f"../../{local.name}", routes[i % len(routes)], road_seed, endpoint,
                                    "vehicle.yaml", estimator) for i, v in enumerate(fleet)]
    runs = _run_fleet(fleet, graphs, out, store, endpoint, log)
    for i, run in enumerate(runs):
        run["route"] = routes[i % len(routes)]
    truth = truth_network(net, road_seed)
    exclude: frozenset[str] = frozenset()
    calibration: dict[str, Any] = {}
    uncalibrated = None
    if survey_ways:
        exclude = frozenset(k for k, t in truth.items() if t.way in survey_ways)
        uncalibrated = evaluate_network(store, truth, exclude, calibrated=False)
        exclude, cal = calibrate_on_ways(store, truth, survey_ways)
        calibration = {v: c.to_dict() for v, c in cal.items()}
        log(f"fleet-demo: calibrated on the survey of {', '.join(survey_ways)}: " + ", ".join(
            f"{v} x{c.factor:.3f} ({c.method})" for v, c in cal.items()))
    fc = map_geojson(store)
    write_geojson(out / "map.geojson", fc)
    if png:
        from .mapplot import plot_map

        plot_map(fc["features"], out / "map.png",
                 title=f"roadstream fleet-demo: {vehicles} vehicles, street network")
    ev = evaluate_network(store, truth, exclude)
    result: dict[str, Any] = {"vehicles": runs, "map": store.stats(), "evaluation": ev,
                              "evaluation_uncalibrated": uncalibrated, "calibration": calibration,
                              "survey_ways": list(survey_ways or ()), "network": str(network),
                              "truth_segments": len(truth),
                              "estimator": "narx -> pasckf -> arbiter (fusion)" if estimator == "chain"
                              else "truth_standin (STAND-IN)", "road_seed": road_seed, "endpoint": endpoint,
                              "wall_s": round(time.monotonic() - t0, 2)}
    store.close()
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=str))
    for name, e in (("uncalibrated", uncalibrated), ("calibrated" if survey_ways else "", ev)):
        if e is None:
            continue
        f = e["fused"]
        log(f"fleet-demo: {name + ': ' if name else ''}{f['segments']} segments scored"
            f"{' (outside the survey)' if exclude else ''}: fused IRI error median "
            f"{f['iri_abs_rel_error']['median']:.4f}, worst {f['iri_abs_rel_error']['worst']:.4f} "
            f"({f['worst_segment']}), class accuracy {f['class_accuracy']:.3f}")
    log(f"fleet-demo: map {out / 'map.geojson'}: {result['map']['cells']} segments; "
        f"{ev['streets_by_2_or_more_vehicles']} streets driven by 2+ vehicles, their fewest passes per "
        "segment "
        f"{ev['their_fewest_passes']}")
    return result


def run_demo(vehicles: int, out: str | Path, *, route: str = DEFAULT_ROUTE, road_seed: int = DEFAULT_ROAD_SEED,
             seed: int = 0, port: int | None = None, png: bool = True, log: Any = print,
             estimator: str = "chain", reference_m: tuple[float, float] | None = DEFAULT_REFERENCE_M,
             network: str | Path | None = None) -> dict[str, Any]:
    """Run the demo; returns the summary (also written to ``DIR/summary.json``).

    ``estimator``: "chain" (the real narx -> pasckf -> arbiter) or "standin" (see vehicle_graph).
    ``reference_m``: the surveyed stretch (start, end metres along the route) the vehicles are
    calibrated on; None: no calibration. ``network``: drive that street network instead of the
    straight ``route`` (:func:`run_network_demo`; calibrated on :data:`DEFAULT_SURVEY_WAYS` unless
    ``reference_m`` is None).
    """
    if network is not None:
        return run_network_demo(vehicles, out, network, road_seed=road_seed, seed=seed, port=port, png=png,
                                log=log, estimator=estimator,
                                survey_ways=None if reference_m is None else DEFAULT_SURVEY_WAYS)
    from .geojson import write_geojson
    from .service import map_geojson

    if vehicles < 1:
        raise ValueError(f"fleet-demo: --vehicles must be >= 1, got {vehicles}")
    out = Path(out)
    endpoint = f"tcp/127.0.0.1:{port or _free_port()}"
    fleet = make_fleet(vehicles, seed)
    t0 = time.monotonic()
    store = _fresh_store(out, log)
    graphs = [vehicle_graph(v, route, road_seed, endpoint, "vehicle.yaml", estimator=estimator)
              for v in fleet]
    runs = _run_fleet(fleet, graphs, out, store, endpoint, log)
    exclude: frozenset[int] = frozenset()
    calibration: dict[str, Any] = {}
    uncalibrated = None
    if reference_m is not None:
        exclude = frozenset(int(lo // 100) for lo in range(int(reference_m[0]), int(reference_m[1]), 100))
        uncalibrated = evaluate(store, route, road_seed, exclude, calibrated=False)
        exclude, cal = calibrate_on_survey(store, route, road_seed, reference_m)
        calibration = {v: c.to_dict() for v, c in cal.items()}
        log("fleet-demo: calibrated on the survey of " + f"{reference_m[0]:g}-{reference_m[1]:g} m: " + ", ".join(
            f"{v} x{c.factor:.3f} ({c.method})" for v, c in cal.items()))
    fc = map_geojson(store)
    write_geojson(out / "map.geojson", fc)
    if png:
        from .mapplot import plot_map

        plot_map(fc["features"], out / "map.png", title=f"roadstream fleet-demo: {vehicles} vehicles")
    result: dict[str, Any] = {"vehicles": runs, "map": store.stats(),
                              "evaluation": evaluate(store, route, road_seed, exclude),
                              "evaluation_uncalibrated": uncalibrated, "calibration": calibration,
                              "reference_m": list(reference_m) if reference_m else None,
                              "estimator": "narx -> pasckf -> arbiter (fusion)" if estimator == "chain"
                              else "truth_standin (STAND-IN)",
              "route": route, "road_seed": road_seed, "endpoint": endpoint,
              "wall_s": round(time.monotonic() - t0, 2)}
    store.close()
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=str))
    for name, ev in (("uncalibrated", uncalibrated), ("calibrated" if reference_m else "", result["evaluation"])):
        if ev is None:
            continue
        log(f"fleet-demo: {name + ': ' if name else ''}{ev['fused']['segments']} segments"
            f"{' (outside the survey)' if exclude else ''}: fused class accuracy "
            f"{ev['fused']['class_accuracy']:.3f} (best single {ev['best_single_class_accuracy']:.3f}), fused IRI "
            f"median error {ev['fused']['iri_median_abs_rel_error']:.4f} "
            f"(best single {ev['best_single_iri_error']:.4f})")
    log(f"fleet-demo: map {out / 'map.geojson'}: {result['map']['cells']} segments")
    return result


def _provider(session: Any) -> Any:
    """The vehicle graph's Zenoh provider: the session already handshaken with the aggregator."""
    return lambda: session


def _handshake(session: Any, query_map: Any, timeout: float = 10.0) -> None:
    """Wait until this session reaches the aggregator's queryable (then its subscriber is routed too)."""
    end = time.monotonic() + timeout
    while True:
        try:
            query_map(session, "roadstream/@v1/map/stats", timeout=1.0)
            return
        except (TimeoutError, LookupError):
            if time.monotonic() > end:
                raise TimeoutError("fleet-demo: the vehicle's session does not reach the aggregator") from None
            time.sleep(0.05)
