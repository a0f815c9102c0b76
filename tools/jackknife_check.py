#!/usr/bin/env python3
"""The identification's quadratic jackknife against the Nelder-Mead reference (roadstream/kernels/tyre_spectra.py).

    .venv/bin/python tools/jackknife_check.py [--dev-seeds 600000:600012]

Identifies each window twice, ``identify(..., jackknife="nelder-mead")`` and the default ``"quadratic"``, and
prints the time of each, the free tyre fit's ms/mu standard error of each, ms/mu and kt/mu, and whether the
gating decisions are the same. Windows: simulated scenarios (P4, P2, P5, P6-P2; 30 s and 60 s) and, for each
development seed, the 0-30 s and 30-60 s windows of the population recording that tools/iri_study.py caches
(``generate`` first: /tmp/iri_cache/car_SEED/input.mcap).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))


def windows(dev_seeds: list[int], cache: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    from roadstream.io.mcap_io import iter_json_messages
    from roadstream.scenarios import get_scenario, simulate

    out = []
    for sc, seed, dur in [("P4", 3, 30), ("P4", 4, 60), ("P2", 5, 60), ("P5", 6, 30), ("P6-P2", 7, 60),
                          ("P4", 8, 30), ("P2", 9, 30), ("P5", 10, 60)]:
        d = simulate(get_scenario(sc), seed=seed, duration_s=float(dur))
        out.append((f"{sc}/{seed}/{dur}s", d.suspension["acc_sprung"], d.suspension["acc_unsprung"]))
    for seed in dev_seeds:
        rec = cache / f"car_{seed}" / "input.mcap"
        if not rec.is_file():
            print(f"jackknife_check: {rec} missing (tools/iri_study.py generate --seeds {seed})", file=sys.stderr)
            continue
        a, u = [], []
        for _tp, _t, m in iter_json_messages(rec, ["/vehicle/suspension"]):
            a.append(m["acc_sprung"])
            u.append(m["acc_unsprung"])
        s, w = np.asarray(a, float), np.asarray(u, float)
        for lo in (0, 3000):
            if s.size >= lo + 3000 and np.isfinite(s[lo:lo + 3000]).all() and np.isfinite(w[lo:lo + 3000]).all():
                out.append((f"dev{seed}/{lo // 100}s", s[lo:lo + 3000], w[lo:lo + 3000]))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1] if __doc__ else None)
    p.add_argument("--dev-seeds", default="600000:600012")
    p.add_argument("--cache", default="/tmp/iri_cache")
    args = p.parse_args(argv)
    from roadstream.core.threads import limit_blas_threads
    from roadstream.kernels.vehicle_id import identify
    from roadstream.physics.vehicle import VehicleParams
    from tools.iri_study import parse_seeds

    limit_blas_threads()
    nom = VehicleParams()
    rows, same, ratio = 0, 0, []
    print(f"{'window':<16} {'t NM s':>7} {'t quad s':>8} {'se NM':>7} {'se quad':>7} {'ms/mu':>7} {'kt/mu':>7} gating")
    for name, a_s, a_u in windows(parse_seeds(args.dev_seeds), Path(args.cache)):
        res = {}
        for m in ("nelder-mead", "quadratic"):
            t0 = time.perf_counter()
            res[m] = (identify(a_s, a_u, 100.0, nom, antialias_hz=40.0, jackknife=m), time.perf_counter() - t0)
        (a, ta), (b, tb) = res["nelder-mead"], res["quadratic"]
        eq = a.gated == b.gated and a.vehicle == b.vehicle
        rows += 1
        same += eq
        ratio.append(b.stderr["ms/mu_free"] / a.stderr["ms/mu_free"])
        print(f"{name:<16} {ta:7.3f} {tb:8.3f} {a.stderr['ms/mu_free']:7.4f} {b.stderr['ms/mu_free']:7.4f} "
              f"{b.ratios['ms/mu']:7.4f} {b.ratios['kt/mu']:7.4f} {'same' if eq else 'DIFFERENT'}")
    r = np.abs(np.asarray(ratio) - 1.0)
    print(f"\n{rows} windows: same car and gating on {same}; standard error ratio quadratic/NM within "
          f"{100 * r.max():.1f} % (median {100 * np.median(r):.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
