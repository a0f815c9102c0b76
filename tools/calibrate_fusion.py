#!/usr/bin/env python3
"""Calibrate the arbiter's fusion mode: in-band error of the NARX and of the PASCKF per road class.

    .venv/bin/python tools/calibrate_fusion.py        # writes roadstream/models/fusion_v1.json

For each ISO class A-E, drives of that class (truth simulation, realistic protocol, 36 km/h,
paper and realistic sensor noise, seeds 900-903: never used by tools/reproduce_paper.py) run
through the same NARX and PASCKF stages as the graph. The PASCKF estimate is high-passed like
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
from scipy.signal import butter, sosfilt

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roadstream.analysis.metrics import bandpass_distance  # noqa: E402
from roadstream.analysis.psd import resample_to_distance  # noqa: E402
from roadstream.evaluation import run_estimators  # noqa: E402
from roadstream.scenarios import custom_scenario, simulate  # noqa: E402

SEEDS = (900, 901, 902, 903)
NOISES = (0.001, 0.03)


def main() -> int:
    t0 = time.perf_counter()
    sos = butter(2, 0.05, btype="highpass", fs=100.0, output="sos")
    out: dict[str, dict[str, float]] = {}
    for c in "ABCDE":
        en, ep = [], []
        for seed in SEEDS:
            for noise in NOISES:
                d = simulate(custom_scenario(f"{c}:300", 36.0, noise), seed=seed)
                r = run_estimators(d, which=("narx", "pasckf"))
                n, p = r.estimates["narx"], r.estimates["pasckf"]
                ok = np.isfinite(n) & np.isfinite(p)
                ok[:500] = False  # the arbiter's 5 s warm-up
                p_hp = sosfilt(sos, np.where(np.isfinite(p), p, 0.0))
                dist = d.truth["distance"][ok]
                _, tb = resample_to_distance(dist, d.truth["elevation"][ok], 0.1)
                _, nb = resample_to_distance(dist, n[ok], 0.1)
                _, pb = resample_to_distance(dist, p_hp[ok], 0.1)
                edge = 300  # 30 m at each end (as M2)
                t_, n_, p_ = (bandpass_distance(v, 0.1)[edge:-edge] for v in (tb, nb, pb))
                en.append(n_ - t_)
                ep.append(p_ - t_)
        e_n, e_p = np.concatenate(en), np.concatenate(ep)
        sn, sp = float(np.std(e_n)), float(np.std(e_p))
        rho = float(np.corrcoef(e_n, e_p)[0, 1])
        den = sn * sn + sp * sp - 2 * rho * sn * sp
        w = float(np.clip((sn * sn - rho * sn * sp) / den, 0.0, 1.0)) if den > 0 else 0.0
        fused = w * e_p + (1 - w) * e_n
        out[c] = {"sigma_narx_m": sn, "sigma_pasckf_m": sp, "rho": rho, "w_pasckf": w,
                  "sigma_fused_m": float(np.std(fused)), "n": int(e_n.size)}
        print(f"{c}: sigma_n {1000 * sn:.2f} mm, sigma_p {1000 * sp:.2f} mm, rho {rho:.2f}, w {w:.2f}, "
              f"fused {1000 * np.std(fused):.2f} mm", flush=True)
    model = {"format": "roadstream.fusion/1", "band_m": [0.5, 30.0], "pasckf_highpass_hz": 0.05,
             "classes": out,
             "metadata": {"tool": "tools/calibrate_fusion.py", "seeds": list(SEEDS), "noise": list(NOISES),
                          "speed_kmh": 36.0, "route_m": 300.0,
                          "narx_model_sha256": hashlib.sha256(
                              (REPO / "roadstream" / "models" / "narx_v2.json").read_bytes()).hexdigest(),
                          "wall_s": round(time.perf_counter() - t0, 1)}}
    path = REPO / "roadstream" / "models" / "fusion_v1.json"
    path.write_text(json.dumps(model, indent=1) + "\n")
    print(f"wrote {path} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
