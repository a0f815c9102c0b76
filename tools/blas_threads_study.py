#!/usr/bin/env python3
"""A replay with the BLAS libraries' default thread count against one BLAS thread (roadstream/core/threads.py).

    .venv/bin/python tools/blas_threads_study.py [--minutes 10] [--repeats 1] [--load 0]

Writes a simulated P2 drive (tools/benchlib.py's, ``--minutes`` long) as MCAP, then runs
``python -m roadstream replay IN --out OUT`` on it as a whole process with ``ROADSTREAM_BLAS_THREADS``
set to ``default`` and to ``1``, alternating, and prints each run's wall time and the replay's own
per-stage us/sample counters. ``--load N`` keeps N busy-looping processes running beside the replays
(a loaded vehicle computer, or CI running other jobs). Both settings run in one session on one machine,
so compare them only with each other.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

STAGE_RE = re.compile(r"^\s+(\w+)\s+in\s+\d+\s+out\s+\d+\s+drops\s+\d+\s+([\d.]+) us/sample", re.M)


def run_once(in_path: Path, out_path: Path, setting: str) -> tuple[float, dict[str, float]]:
    env = {**os.environ, "ROADSTREAM_BLAS_THREADS": setting}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "roadstream", "replay", str(in_path), "--out", str(out_path)],
                          capture_output=True, text=True, env=env, cwd=REPO, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"replay ({setting}) exited {proc.returncode}: {proc.stderr[-500:]}")
    return wall, {m.group(1): float(m.group(2)) for m in STAGE_RE.finditer(proc.stdout + proc.stderr)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1] if __doc__ else None)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--load", type=int, default=0, help="busy-looping processes beside the replays")
    args = p.parse_args(argv)
    from roadstream.io.drive_mcap import write_drive
    from tools.benchlib import _drive

    with tempfile.TemporaryDirectory(prefix="rs-blas-") as td:
        tmp = Path(td)
        in_path = tmp / "drive.mcap"
        write_drive(_drive(60.0 * args.minutes), in_path)
        runs: dict[str, list[tuple[float, dict[str, float]]]] = {"default": [], "1": []}
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
        try:
            for _ in range(args.repeats):
                for setting in runs:
                    runs[setting].append(run_once(in_path, tmp / f"out_{setting}.mcap", setting))
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        print(f"{args.minutes:g} min P2 replay, whole process, {os.cpu_count()} CPUs, {args.load} busy "
              f"process(es) beside it; median of {args.repeats} run(s) per setting")
        stages = sorted({k for rs in runs.values() for _w, st in rs for k in st})
        print(f"{'ROADSTREAM_BLAS_THREADS':<24} {'wall s':>8} " + " ".join(f"{s:>9}" for s in stages))
        for setting, rs in runs.items():
            wall = statistics.median(w for w, _ in rs)
            cells = [statistics.median(st.get(s, float("nan")) for _, st in rs) for s in stages]
            print(f"{setting:<24} {wall:8.2f} " + " ".join(f"{c:9.2f}" for c in cells))
        print("(per-stage figures: us per sample, the replay's own counters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
