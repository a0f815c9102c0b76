#!/usr/bin/env python3
"""Calibrate the arbiter's fusion mode: in-band error of the NARX and of the PASCKF per road class.

    .venv/bin/python tools/calibrate_fusion.py --out roadstream/models/fusion_v2.json   # ~1 h on 2 cores

For each ISO class A-E, each sensor noise (0.001 and 0.03 m/s^2) and each speed (20, 36, 50,
70 km/h), 80 s drives of that class by population cars (tools/population/cars.py, training
seeds 30000+: disjoint from every evaluation seed; each cell its own cars) run through the
same NARX and PASCKF stages as the graph, told the nominal vehicle file and identifying the
car online after 30 s; the errors count from 35 s on (the identified car's steady state). The
arbiter interpolates the weight linearly in speed and takes the noise row nearest (in log) to the
PASCKF's sensor noise (its ``pasckf_sigma_acc`` column). The PASCKF estimate is high-passed like
the NARX target (the arbiter does the same). In the M2 band (0.5-30 m) it measures, per class:
the residual std of each estimate (sigma_n, sigma_p), their correlation rho, and the weight of
the PASCKF that minimises the variance of w p + (1 - w) n:

    w = (sigma_n^2 - rho sigma_n sigma_p) / (sigma_n^2 + sigma_p^2 - 2 rho sigma_n sigma_p),  clipped to [0, 1]
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roadstream.analysis.metrics import bandpass_distance  # noqa: E402
from roadstream.analysis.psd import resample_to_distance  # noqa: E402
from roadstream.evaluation import run_estimators  # noqa: E402
from roadstream.physics.vehicle import VehicleParams  # noqa: E402
from roadstream.scenarios import custom_scenario, simulate  # noqa: E402
from tools.population.cars import TRAINING_SEEDS, car_params  # noqa: E402

SEEDS = (0, 1, 2)  # per cell: population car seed = SEED_BASE + 100 * cell + s
SEED_BASE = 30000
FROM_S = 35.0
NOISES = (0.001, 0.03)
SPEEDS_KMH = (20.0, 36.0, 50.0, 70.0)
ROUTE_S = 80.0  # each calibration drive lasts 80 s, whatever its speed


def _errors(c: str, speed: float, noise: float, sos: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:
    """In-band errors of the NARX and of the high-passed PASCKF over the calibration drives of one cell."""
    en, ep = [], []
    sos_b = butter(2, 0.1, btype="highpass", fs=100.0, output="sos")
    for s in SEEDS:
        seed = SEED_BASE + 100 * cell + s
        assert seed in TRAINING_SEEDS
        car = VehicleParams(**car_params(seed))
        d = simulate(custom_scenario(f"{c}:{ROUTE_S * speed / 3.6 + 20:.0f}", speed, noise), seed=seed,
                     duration_s=ROUTE_S, truth_vehicle=car)
        r = run_estimators(d, which=("inverse", "pasckf"))  # the shipped NARX stage's road and the PASCKF
        n, p = r.estimates["inverse"], r.estimates["pasckf"]
        ok = np.isfinite(n) & np.isfinite(p)
        ok[:int(FROM_S * 100)] = False  # before the identified car (and the arbiter's 5 s warm-up)
        # what the arbiter stage blends (roadstream/stages/arbiter.py): narx + HP_0.1Hz(pasckf - narx) from the
        # end of the warm-up, the high-pass started in the steady state of the difference there
        diff = np.where(np.isfinite(p), p, 0.0) - n
        hp_b, _ = sosfilt(sos_b, diff[500:], zi=sosfilt_zi(sos_b) * diff[500])
        p_hp = np.concatenate([n[:500], n[500:] + hp_b])
        dist = d.truth["distance"][ok]
        _, tb = resample_to_distance(dist, d.truth["elevation"][ok], 0.1)
        _, nb = resample_to_distance(dist, n[ok], 0.1)
        _, pb = resample_to_distance(dist, p_hp[ok], 0.1)
        edge = 300  # 30 m at each end (as M2)
        t_, n_, p_ = (bandpass_distance(v, 0.1)[edge:-edge] for v in (tb, nb, pb))
        en.append(n_ - t_)
        ep.append(p_ - t_)
    return np.concatenate(en), np.concatenate(ep)


def _weight(e_n: np.ndarray, e_p: np.ndarray) -> dict[str, float]:
    sn, sp = float(np.std(e_n)), float(np.std(e_p))
    rho = float(np.corrcoef(e_n, e_p)[0, 1])
    den = sn * sn + sp * sp - 2 * rho * sn * sp
    w = float(np.clip((sn * sn - rho * sn * sp) / den, 0.0, 1.0)) if den > 0 else 0.0
    return {"sigma_narx_m": sn, "sigma_pasckf_m": sp, "rho": rho, "w_pasckf": w,
            "sigma_fused_m": float(np.std(w * e_p + (1 - w) * e_n)), "n": int(e_n.size)}


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="tools/calibrate_fusion.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="the fusion table to write (the shipped one: "
                    "roadstream/models/fusion_v2.json)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    sos = butter(2, 0.05, btype="highpass", fs=100.0, output="sos")
    out: dict[str, dict[str, list[list[float]]]] = {}
    n_cell = 0
    for c in "ABCDE":
        cell: dict[str, list[list[float]]] = {}
        for noise in NOISES:
            rows: dict[str, list[float]] = {}
            for speed in SPEEDS_KMH:
                r = _weight(*_errors(c, speed, noise, sos, n_cell))
                n_cell += 1
                for k, v in r.items():
                    rows.setdefault(k, []).append(v)
                print(f"{c} {noise:g} m/s^2 {speed:g} km/h: sigma_n {1000 * r['sigma_narx_m']:.2f} mm, sigma_p "
                      f"{1000 * r['sigma_pasckf_m']:.2f} mm, rho {r['rho']:.2f}, w {r['w_pasckf']:.2f}, fused "
                      f"{1000 * r['sigma_fused_m']:.2f} mm", flush=True)
            for k, v in rows.items():
                cell.setdefault(k, []).append(v)
        out[c] = cell
    model = {"format": "roadstream.fusion/2", "band_m": [0.5, 30.0], "pasckf_highpass_hz": 0.05,
             "noise_m_s2": list(NOISES), "speeds_kmh": list(SPEEDS_KMH),
             "layout": "classes[letter][field][noise index][speed index]",
             "classes": out,
             "metadata": {"tool": "tools/calibrate_fusion.py", "seeds": list(SEEDS), "drive_s": ROUTE_S,
                          "narx_model_sha256": hashlib.sha256(
                              (REPO / "roadstream" / "models" / "narx_v2.json").read_bytes()).hexdigest(),
                          "wall_s": round(time.perf_counter() - t0, 1)}}
    path = Path(args.out)
    path.write_text(json.dumps(model, indent=1) + "\n")
    print(f"wrote {path} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
