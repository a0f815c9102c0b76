#!/usr/bin/env python3
"""The NARX stage's three estimators side by side: the network, Eq. 5 inverted, and the guarded network.

    .venv/bin/python tools/compare_road_inverse.py [--seeds 7 103] [--model roadstream/models/narx_v3.json]

For the scenarios P1, P2, P3-20, P4, P5 (roadstream's truth simulation; the estimators are told
the vehicle file, P4's truth is 20 % heavier with a 10 % softer tyre) and for population cars
(tools/population/cars.py, evaluation seeds 900000+: cars no model saw) on a joint A-B-D-C-E road
at 36 km/h, prints the in-band R^2 (M2, 0.5-30 m) of ``narx_elevation`` with
``estimator: narx | inverse | guarded``, the stage otherwise at its defaults (online identification on).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roadstream.evaluation import run_estimators, score  # noqa: E402
from roadstream.physics.vehicle import VehicleParams  # noqa: E402
from roadstream.scenarios import custom_scenario, get_scenario, simulate  # noqa: E402
from tools.population.cars import SHARED_EVAL_BASE, car_params  # noqa: E402

MODES = ("narx", "inverse", "guarded")


def drives(seeds: list[int], n_cars: int):
    for name in ("P1", "P2", "P3-20", "P4", "P5"):
        for seed in seeds:
            yield f"{name} ({seed})", simulate(get_scenario(name), seed=seed)
    for i in range(n_cars):
        s = SHARED_EVAL_BASE + i
        car = VehicleParams(**car_params(s))
        sc = custom_scenario("A:100,B:100,D:100,C:100,E:100", 36.0, 0.03)
        yield f"car {s} joint", simulate(sc, seed=s, truth_vehicle=car)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 103])
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--model", type=Path, default=None)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    print("| drive | " + " | ".join(MODES) + " |")
    print("|---|" + "---|" * len(MODES))
    cols: dict[str, list[float]] = {m: [] for m in MODES}
    for label, d in drives(args.seeds, args.cars):
        row = []
        for mode in MODES:
            params = {"estimator": mode, **({"model": args.model} if args.model else {})}
            est = run_estimators(d, ("inverse",), narx_params=params).estimates["inverse"]
            r2 = score(d, est)["M2"]["r2"]
            cols[mode].append(r2)
            row.append(f"{r2:.3f}")
        print(f"| {label} | " + " | ".join(row) + " |", flush=True)
    print("| median | " + " | ".join(f"{np.median(cols[m]):.3f}" for m in MODES) + " |")
    print("| worst | " + " | ".join(f"{np.min(cols[m]):.3f}" for m in MODES) + " |")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
