"""``roadstream fleet-demo --vehicles K --out DIR``: K synthetic vehicles build one map over Zenoh.

Each vehicle has its own suspension (VehicleParams scaled), speed, error level and noise
seed, and drives the same road (same route, same road seed) from the same start, some of
it only part of the way (overlapping routes). Each vehicle's graph

    synthetic -> resampler -> estimate (STAND-IN, see below) -> segments -> zenoh_sink

publishes ``roadstream/@v1/vehicle/<id>/segments`` to the in-process aggregator
(:class:`~roadstream.fleet.service.FleetService`, loopback TCP, multicast off), which
fuses them into ``DIR/map.sqlite``. The demo writes ``DIR/map.geojson`` (``iri``,
``road_class``, ``confidence``, ``passes`` on every feature), ``DIR/map.png``,
``DIR/summary.json`` (fused and per-vehicle class accuracy and IRI error against the
truth road) and, per vehicle, ``DIR/vehicles/<id>/{graph.yaml,vehicle.yaml}`` (the graph
runs alone with ``roadstream run``, given an aggregator at its ``zenoh.connect`` endpoint).

STAND-IN: until the estimators (narx, pasckf, arbiter) land, the ``estimate`` stage is
``truth_standin`` (:mod:`roadstream.fleet.standin`): the truth road with an emulated
error. So the accuracy numbers measure the fusion, not the estimators. Also pending in
plugins/synthetic.py: a ``road_seed`` param (today ``seed`` seeds road *and* sensor
noise, so all vehicles share the sensor-noise seed; the stand-in's own ``seed`` makes
their errors independent) and a way to simulate the truth with each vehicle's
parameters (today the truth car is always the default one; ``vehicle.yaml`` is what the
estimator is told).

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

__all__ = [
    "DEFAULT_ROAD_SEED",
    "DEFAULT_ROUTE",
    "DemoVehicle",
    "evaluate",
    "make_fleet",
    "run_demo",
    "truth_segments",
    "vehicle_graph",
]

DEFAULT_ROUTE = "A:300,B:400,C:500,D:400,C:200,B:200"
DEFAULT_ROAD_SEED = 7
SPEEDS_KMH = (36.0, 45.0, 54.0, 40.0, 50.0, 60.0, 30.0)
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
                  estimator: str = "chain") -> dict[str, Any]:
    """The vehicle's graph as a mapping (what ``graph.yaml`` holds).

    ``estimator="chain"`` (default) runs the real estimators (narx -> pasckf -> arbiter);
    ``"standin"`` replaces them with the truth road plus an emulated error, to test the fusion alone.
    """
    from plugins.synthetic import SyntheticParams

    src: dict[str, Any] = {"route": route, "speed_kmh": v.speed_kmh, "seed": road_seed}
    if "road_seed" in SyntheticParams.__dataclass_fields__:  # once plugins/synthetic.py separates the seeds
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
            {"id": "segments", "plugin": "segments", "inputs": {"in": "estimate.out"}},
            {"id": "publish", "plugin": "zenoh_sink", "params": {"topics": ["/segments"], "liveliness": False},
             "inputs": {"segments": "segments.out"}},
        ],
    }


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


def _score(pairs: list[tuple[float, str, TruthSegment]]) -> dict[str, float]:
    if not pairs:
        return {"segments": 0, "class_accuracy": math.nan, "iri_median_abs_rel_error": math.nan}
    err = [abs(iri - t.iri) / t.iri for iri, _, t in pairs]
    return {"segments": len(pairs), "class_accuracy": float(np.mean([c == t.road_class for _, c, t in pairs])),
            "iri_median_abs_rel_error": float(np.median(err))}


def evaluate(store: Any, route: str, road_seed: int) -> dict[str, Any]:
    """M3/M4 of the fused map and of each vehicle's own passes against the truth road."""
    truth = truth_segments(route, road_seed)
    fused: list[tuple[float, str, TruthSegment]] = []
    single: dict[str, list[tuple[float, str, TruthSegment]]] = {}
    for cell in store.cells():
        k = int(_along_m(cell.mid_lat, cell.mid_lon) // 100.0)
        if not 0 <= k < len(truth):
            continue
        fused.append((cell.iri, cell.road_class, truth[k]))
        for p in store.passes_of(cell.key):
            single.setdefault(p["vehicle"], []).append((p["iri"], p["road_class"], truth[k]))
    per_vehicle = {v: _score(pairs) for v, pairs in sorted(single.items())}
    full = {v: s for v, s in per_vehicle.items() if s["segments"] == len(fused)} or per_vehicle
    best_acc = max(s["class_accuracy"] for s in full.values()) if full else math.nan
    best_err = min(s["iri_median_abs_rel_error"] for s in full.values()) if full else math.nan
    return {"fused": _score(fused), "vehicles": per_vehicle, "best_single_class_accuracy": best_acc,
            "best_single_iri_error": best_err, "truth_segments": len(truth),
            "note": "best single = over the vehicles that drove the whole route"}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_demo(vehicles: int, out: str | Path, *, route: str = DEFAULT_ROUTE, road_seed: int = DEFAULT_ROAD_SEED,
             seed: int = 0, port: int | None = None, png: bool = True, log: Any = print,
             estimator: str = "chain") -> dict[str, Any]:
    """Run the demo; returns the summary (also written to ``DIR/summary.json``).

    ``estimator``: "chain" (the real narx -> pasckf -> arbiter) or "standin" (see vehicle_graph).
    """
    import yaml  # type: ignore[import-untyped]

    from roadstream.core.graph import ZenohSettings, compile_graph, parse_graph
    from roadstream.core.runtime import Runtime
    from roadstream.io.zenoh_session import open_session
    from roadstream.physics.vehicle import VehicleParams

    from .geojson import write_geojson
    from .service import FleetService, map_geojson, query_map
    from .store import MapStore

    if vehicles < 1:
        raise ValueError(f"fleet-demo: --vehicles must be >= 1, got {vehicles}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{port or _free_port()}"
    fleet = make_fleet(vehicles, seed)
    t0 = time.monotonic()
    store = MapStore(out / "map.sqlite")
    agg_session = open_session(ZenohSettings(mode="peer", listen=(endpoint,)))
    svc = FleetService(store, agg_session).start()
    expected = svc.handled
    runs = []
    try:
        for v in fleet:
            vdir = out / "vehicles" / v.vehicle_id
            vdir.mkdir(parents=True, exist_ok=True)
            (vdir / "vehicle.yaml").write_text(yaml.safe_dump(VehicleParams().scaled(**v.scale).to_dict(),
                                                              sort_keys=False))
            g = vehicle_graph(v, route, road_seed, endpoint, "vehicle.yaml", estimator=estimator)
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
    fc = map_geojson(store)
    write_geojson(out / "map.geojson", fc)
    if png:
        from .mapplot import plot_map

        plot_map(fc["features"], out / "map.png", title=f"roadstream fleet-demo: {vehicles} vehicles")
    result: dict[str, Any] = {"vehicles": runs, "map": store.stats(), "evaluation": evaluate(store, route, road_seed),
                              "estimator": "narx -> pasckf -> arbiter (fusion)" if estimator == "chain"
                              else "truth_standin (STAND-IN)",
              "route": route, "road_seed": road_seed, "endpoint": endpoint,
              "wall_s": round(time.monotonic() - t0, 2), "estimate_stage": "narx -> pasckf -> arbiter" if estimator == "chain" else "truth_standin (STAND-IN)"}
    store.close()
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=str))
    ev = result["evaluation"]
    log(f"fleet-demo: map {out / 'map.geojson'}: {result['map']['cells']} segments; fused class accuracy "
        f"{ev['fused']['class_accuracy']:.3f} (best single {ev['best_single_class_accuracy']:.3f}), fused IRI "
        f"median error {ev['fused']['iri_median_abs_rel_error']:.4f} (best single {ev['best_single_iri_error']:.4f})")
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
