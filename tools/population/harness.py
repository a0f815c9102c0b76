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

__all__ = ["Options", "evaluate_car", "evaluate_population"]


@dataclass(frozen=True)
class Options:
    """``duration_s``: None = each drive's own length (60-120 s); the quick mode sets it (and fewer harmonics)."""

    duration_s: float | None = None
    lead_s: float | None = None  # None: the drive's own (10 s)
    n_harmonics: int = 1500
    identify: bool = True
    keep_dir: str | None = None  # keep each drive's recordings here (else a temporary directory)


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
        plan = drive_plan(seed, options.duration_s) if options.lead_s is None else drive_plan(
            seed, options.duration_s, options.lead_s)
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
        rec = measure(truth, plan.sensors, rng_for(seed, 4), plan.duration_s)
        work.mkdir(parents=True, exist_ok=True)
        rec_path = work / "input.mcap"
        write_mcap(rec, rec_path, {"seed": str(seed), "tool": "tools/evaluate_population.py"})
        timings["sensors"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        chain = run_chain(rec_path, work, identify=options.identify)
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
