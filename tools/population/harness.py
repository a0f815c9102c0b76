"""One car, end to end: plan -> road -> truth -> sensors -> input MCAP -> roadstream's chain -> scores.

``evaluate_car(seed, options)`` returns a JSON-able dict (the car, its drive, the scores, timings);
``evaluate_population`` runs many in a process pool (at most 2 workers) with a tqdm bar.
"""

from __future__ import annotations

import shutil
import tempfile
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = ["Options", "earlier_drive", "evaluate_car", "evaluate_population", "later_plan_seed"]


@dataclass(frozen=True)
class Options:
    """``duration_s``: None = each drive's own length (60-120 s); the quick mode sets it (and fewer harmonics)."""

    duration_s: float | None = None
    lead_s: float | None = None  # None: the drive's own (10 s)
    n_harmonics: int = 1500
    identify: bool = True
    keep_dir: str | None = None  # keep each drive's recordings here (else a temporary directory)
    #: a vehicle's later drive: the car first drives its own drive plan through the causal graph with a
    #: vehicle_store stage, then the drive scored (another plan, :func:`later_plan_seed`, the same car and
    #: sensors) runs on both graphs with vehicle.start_from = the stored car
    later_drive: bool = False


def later_plan_seed(seed: int) -> int:
    """The drive plan of a car's later drive: another evaluation seed's plan (plans and cars are separate
    streams of a seed), 500 seeds on within the same thousand."""
    base = seed - seed % 1000
    return base + (seed % 1000 + 500) % 1000


def earlier_drive(seed: int, car: dict[str, float], options: Options, work: Path,
                  plan_seed: int | None = None) -> tuple[Path, dict[str, Any]]:
    """The car's own drive (or ``plan_seed``'s plan, with the car's sensors) through the causal graph with a
    vehicle_store stage: the stored car's path and a summary (the drive, whether a car was stored)."""
    from dataclasses import replace

    from .chain import CAUSAL_GRAPH, _replay, graph_variant
    from .drives import drive_plan, plan_road, rng_for
    from .sensors import measure, write_mcap
    from .truth import simulate

    ps = seed if plan_seed is None else plan_seed
    plan = drive_plan(ps, options.duration_s) if options.lead_s is None else drive_plan(
        ps, options.duration_s, options.lead_s)
    plan = replace(plan, sensors=drive_plan(seed).sensors)
    truth = simulate(car, plan_road(plan, options.n_harmonics), plan.speed, plan.duration_s, plan.lead_s)
    rec = measure(truth, plan.sensors, rng_for(seed, 4), plan.duration_s)
    work.mkdir(parents=True, exist_ok=True)
    rec_path = work / "earlier.mcap"
    write_mcap(rec, rec_path, {"seed": str(seed), "tool": "tools/evaluate_population.py (earlier drive)"})
    stored = work / "stored_vehicle.yaml"
    graph = graph_variant(CAUSAL_GRAPH, work / "earlier_graph.yaml", store=stored)
    code, log = _replay(rec_path, work / "earlier_causal.mcap", graph)
    return stored, {"describe": plan.describe(), "exit": code, "stored": stored.is_file(),
                    "log": log.strip()[-300:] if code else ""}


def evaluate_car(seed: int, options: Options) -> dict[str, Any]:
    from .cars import car_params, check_evaluation_seed, truth_ratios
    from .chain import nominal_vehicle, run_chain
    from .drives import drive_plan, plan_road, rng_for
    from .scoring import score_drive
    from .sensors import EPOCH_NS, measure, write_mcap
    from .truth import simulate

    check_evaluation_seed(seed)
    out: dict[str, Any] = {"seed": int(seed)}
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    work = Path(options.keep_dir) / f"car_{seed}" if options.keep_dir else Path(tempfile.mkdtemp(prefix=f"pop{seed}-"))
    try:
        car = car_params(seed)
        plan_seed = later_plan_seed(seed) if options.later_drive else seed
        plan = drive_plan(plan_seed, options.duration_s) if options.lead_s is None else drive_plan(
            plan_seed, options.duration_s, options.lead_s)
        graphs = None
        if options.later_drive:
            from dataclasses import replace

            from .chain import CAUSAL_GRAPH, REPROCESS_GRAPH, graph_variant

            t1 = time.perf_counter()
            stored, out["earlier_drive"] = earlier_drive(seed, car, options, work)
            timings["earlier_drive"] = time.perf_counter() - t1
            plan = replace(plan, sensors=drive_plan(seed).sensors)  # the same car's sensors
            graphs = {"causal": graph_variant(CAUSAL_GRAPH, work / "later_causal.yaml", start_from=stored),
                      "reprocess": graph_variant(REPROCESS_GRAPH, work / "later_reprocess.yaml", start_from=stored)}
            out["plan_seed"] = plan_seed
        out.update({"car": car, "truth_ratios": truth_ratios(car), "kind": plan.kind,
                    "route": "-".join(p.kind for p in plan.parts), "duration_s": plan.duration_s,
                    "speed_kmh": [plan.speed.v_a * 3.6, plan.speed.v_b * 3.6], "sensors": plan.sensors.to_dict(),
                    "describe": plan.describe()})
        road = plan_road(plan, options.n_harmonics)
        timings["road"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        truth = simulate(car, road, plan.speed, plan.duration_s, plan.lead_s)
        timings["truth"] = time.perf_counter() - t1
        out["truth_nfev"] = truth.nfev
        out["distance_m"] = float(plan.speed.distance(plan.duration_s))
        t1 = time.perf_counter()
        rec = measure(truth, plan.sensors, rng_for(seed, 5 if options.later_drive else 4), plan.duration_s)
        work.mkdir(parents=True, exist_ok=True)
        rec_path = work / "input.mcap"
        write_mcap(rec, rec_path, {"seed": str(seed), "tool": "tools/evaluate_population.py"})
        timings["sensors"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        chain = run_chain(rec_path, work, identify=options.identify, graphs=graphs)
        timings["chain"] = time.perf_counter() - t1
        timings.update({f"chain_{k}": v for k, v in chain.seconds.items()})
        out["chain_notes"] = chain.notes
        t1 = time.perf_counter()
        out.update(score_drive(chain, truth, EPOCH_NS, plan.duration_s, truth_ratios(car), nominal_vehicle()))
        timings["score"] = time.perf_counter() - t1
    except Exception as exc:  # noqa: BLE001 - one failing car is reported, the run goes on
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["traceback"] = traceback.format_exc()[-3000:]
    finally:
        if not options.keep_dir:
            shutil.rmtree(work, ignore_errors=True)
    timings["total"] = time.perf_counter() - t0
    out["timings_s"] = timings
    return out


def _run_one(args: tuple[int, dict[str, Any]]) -> dict[str, Any]:
    seed, opts = args
    return evaluate_car(seed, Options(**opts))


def evaluate_population(seeds: list[int], options: Options, workers: int = 2,
                        progress: bool = True, on_result: Callable[[dict[str, Any]], None] | None = None
                        ) -> list[dict[str, Any]]:
    """Every seed through ``evaluate_car``; ``workers`` <= 2 processes (0 or 1: in this process)."""
    from tqdm import tqdm

    workers = max(0, min(2, int(workers)))
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(seeds), desc="cars", unit="car", disable=not progress)
    if workers <= 1:
        for s in seeds:
            r = evaluate_car(s, options)
            results.append(r)
            if on_result:
                on_result(r)
            bar.update(1)
    else:
        import multiprocessing as mp

        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        try:
            futs = [pool.submit(_run_one, (s, asdict(options))) for s in seeds]
            for f in as_completed(futs):
                r = f.result()
                results.append(r)
                if on_result:
                    on_result(r)
                bar.update(1)
        except BaseException:  # Ctrl-C, SIGTERM (the CLI turns it into SystemExit): stop the workers too
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    bar.close()
    return sorted(results, key=lambda r: r["seed"])
