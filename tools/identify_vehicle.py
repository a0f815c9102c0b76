#!/usr/bin/env python3
"""Identify the quarter car from the accelerations alone, and estimate the road with it.

    .venv/bin/python tools/identify_vehicle.py                   # seeds 101 102 103 (~1 min on 2 cores)
    .venv/bin/python tools/identify_vehicle.py --seeds 101 --no-accuracy

Prints (nothing is written unless --json is given):

1. accuracy of roadstream.kernels.vehicle_id.identify against the length of data (10, 30, 50 s)
   and the sensor noise (paper 0.001, realistic 0.03 m/s^2), on the P4 car (5 seeds each);
2. for P1, P2, P4: the identified against the true ratios and scale factors;
3. the smoother and the PASCKF (through roadstream.evaluation, the graph's stage shells) with
   (a) the vehicle file, (b) the identified car (hold "mu_ks", and "mu"), (c) the true car:
   in-band R^2 (M2), per class, and the segment IRI error (M4).

The identification sees only drive.suspension's two accelerations, the sensor rate and noise
sigma; the road truth and drive.truth_vehicle are used only to score.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: the repository's roadstream

from roadstream.evaluation import run_estimators, score, score_per_class
from roadstream.kernels.vehicle_id import VehicleIdResult, identify_drive
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import Drive, get_scenario, simulate

RATIOS = ("ks/ms", "cs/ms", "kt/mu", "ms/mu")


def true_ratios(truth: VehicleParams, told: VehicleParams) -> dict[str, float]:
    def r(p: VehicleParams) -> dict[str, float]:
        return {"ks/ms": p.ks_l / p.ms, "cs/ms": p.cs_l / p.ms, "kt/mu": p.kt / p.mu, "ms/mu": p.ms / p.mu}
    t, n = r(truth), r(told)
    return {k: t[k] / n[k] for k in RATIOS}


def accuracy_table(seeds: list[int]) -> list[dict]:
    print("\n## 1. Accuracy against data length and sensor noise (P4 car; mean and sd over seeds "
          f"{seeds[0]}..{seeds[-1]}; relative error of each identified ratio, %)\n")
    print("| noise (m/s^2) | data (s) | ks/ms | cs/ms | kt/mu (ms/mu held from ks) | ms/mu (free fit) | "
          "ms scale (truth 1.2, after the gate) | kt scale (truth 0.9, after the gate) |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for sigma in (0.001, 0.03):
        sc = get_scenario("P4").with_(noise_sigma=sigma)
        drives = [simulate(sc, seed=s) for s in seeds]
        for seconds in (10.0, 30.0, 50.0):
            err: dict[str, list[float]] = {k: [] for k in (*RATIOS, "ms/mu_free", "ms", "kt")}
            for d in drives:
                res = identify_drive(d, seconds=seconds)
                tr = true_ratios(d.truth_vehicle, d.vehicle)
                for k in RATIOS:
                    err[k].append(100 * (res.ratios[k] / tr[k] - 1))
                err["ms/mu_free"].append(100 * (res.ms_mu_free / tr["ms/mu"] - 1))
                err["ms"].append(res.scales["ms"])
                err["kt"].append(res.scales["kt"])

            def ms(k: str, pct: bool = True, err: dict[str, list[float]] = err) -> str:
                a = np.asarray(err[k])
                return f"{a.mean():+.1f} ± {a.std():.1f}" if pct else f"{a.mean():.3f} ± {a.std():.3f}"
            print(f"| {sigma} | {seconds:.0f} | {ms('ks/ms')} | {ms('cs/ms')} | {ms('kt/mu')} | {ms('ms/mu_free')} | "
                  f"{ms('ms', False)} | {ms('kt', False)} |")
            rows.append({"sigma": sigma, "seconds": seconds, **{k: list(map(float, v)) for k, v in err.items()}})
    return rows


def identification_table(drives: dict[tuple[str, int], Drive]) -> dict:
    print("\n## 2. Identified against true (whole drive, hold mu_ks; ratios relative to the vehicle file)\n")
    print("| scenario | seed | ks/ms | cs/ms | kt/mu | ms/mu (free fit) | scales ms, ks, cs, kt | gated | susp. R^2 "
          "| ok |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    out = {}
    for (name, seed), d in drives.items():
        t0 = time.perf_counter()
        res = identify_drive(d)
        wall = time.perf_counter() - t0
        tr = true_ratios(d.truth_vehicle, d.vehicle)

        def cell(k: str, res: VehicleIdResult = res, tr: dict[str, float] = tr) -> str:
            return f"{res.ratios[k]:.3f} ({tr[k]:.3f}) ± {res.stderr[k]:.3f}"
        sc = ", ".join(f"{res.scales[k]:.3f}" for k in ("ms", "ks", "cs", "kt"))
        print(f"| {name} | {seed} | {cell('ks/ms')} | {cell('cs/ms')} | {cell('kt/mu')} | "
              f"{res.ms_mu_free:.3f} ({tr['ms/mu']:.3f}) ± {res.stderr['ms/mu_free']:.3f} | {sc} | "
              f"{', '.join(res.gated) or '-'} | "
              f"{res.suspension_r2:.4f} | {'yes' if res.ok else 'no'} ({wall:.2f} s) |")
        out[f"{name}/{seed}"] = {"ratios": res.ratios, "true": tr, "stderr": res.stderr, "scales": res.scales,
                                 "ms_mu_free": res.ms_mu_free, "suspension_r2": res.suspension_r2, "ok": res.ok,
                                 "gated": list(res.gated),
                                 "notes": list(res.notes)}
    print("\n(cells: identified (true) ± jackknife standard error)")
    return out


def estimator_table(drives: dict[tuple[str, int], Drive], scen_vehicles: dict[str, tuple[str, ...]]) -> dict:
    print("\n## 3. Road estimates with each vehicle (in-band R^2 M2, worst class, segment IRI error M4)\n")
    print("| scenario | seed | vehicle | smoother R^2 | smoother per class | smoother IRI | PASCKF R^2 | "
          "PASCKF per class | PASCKF IRI |")
    print("|---|---|---|---|---|---|---|---|---|")
    out = {}
    for (name, seed), d in drives.items():
        told = d.vehicle
        cands = {"file": told, "identified": identify_drive(d).vehicle,
                 "identified (hold mu)": identify_drive(d, hold="mu").vehicle,
                 "true": d.truth_vehicle}
        for label in scen_vehicles[name]:
            d2 = dataclasses.replace(d, vehicle=cands[label])
            # the smoother stage's own identification off: each row uses exactly the vehicle it names
            er = run_estimators(d2, which=("pasckf", "smoother"), smoother_params={"identify_s": 0.0})
            cells = []
            rec = {}
            for est in ("smoother", "pasckf"):
                s = score(d2, er.estimates[est])
                pc = score_per_class(d2, er.estimates[est])
                iri = s.get("M4", {}).get("median_abs_rel_error", float("nan"))
                cells += [f"{s['M2']['r2']:.4f}", ", ".join(f"{c} {v:.3f}" for c, v in pc.items()),
                          f"{100 * iri:.1f} %"]
                rec[est] = {"r2": s["M2"]["r2"], "per_class": pc, "iri_err": iri}
            print(f"| {name} | {seed} | {label} | " + " | ".join(cells) + " |", flush=True)
            out[f"{name}/{seed}/{label}"] = rec
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[101, 102, 103])
    ap.add_argument("--accuracy-seeds", type=int, nargs="*", default=[101, 102, 103, 104, 105])
    ap.add_argument("--no-accuracy", action="store_true", help="skip table 1")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    results: dict = {}
    if not args.no_accuracy:
        results["accuracy"] = accuracy_table(args.accuracy_seeds)
    drives = {(n, s): simulate(get_scenario(n), seed=s) for n in ("P1", "P2", "P4") for s in args.seeds}
    results["identification"] = identification_table(drives)
    vehicles = {"P1": ("file", "identified"), "P2": ("file", "identified"),
                "P4": ("file", "identified", "identified (hold mu)", "true")}
    results["estimators"] = estimator_table(drives, vehicles)
    print(f"\n{time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
