#!/usr/bin/env python3
"""Population evaluation of roadstream on an independent truth (issue 12 item 5; tools/population/).

    .venv/bin/python tools/evaluate_population.py                       # 50 cars, seeds 900000.., ~15-25 min
    .venv/bin/python tools/evaluate_population.py --quick --cars 2 --out /tmp/p.md --json /tmp/p.json
    .venv/bin/python tools/evaluate_population.py --seed-base 770000    # the held-out set (final checks only)
    .venv/bin/python tools/evaluate_population.py --render-only         # rewrite the .md from the .json

Every car (tools/population/cars.py) drives its own road (drives.py) on the truth integrator
(truth.py); the drive is written as an input MCAP and run through roadstream's shipped graphs
(config/replay.yaml, config/reprocess.yaml) and ``roadstream identify``; the estimates are scored
against the truth (scoring.py). Writes the report (--out, Markdown) and all numbers (--json), prints
a PASS/FAIL table of the targets. Missed targets do not make it fail: the exit code is 0 unless
the run itself could not be done (2: bad arguments).

``--baseline FILE`` (default docs/population_baseline.json when it exists and is not --json) adds
its figures as "before". ``--roadstream DIR`` runs the chain of another checkout (e.g. an
exported commit): its roadstream/, plugins/ and config/ are used instead of this tree's.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _git(args: list[str], cwd: Path) -> str:
    try:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=30,
                              check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1] if __doc__ else None)
    p.add_argument("--cars", type=int, default=None, help="number of cars (default 50; --quick: 2)")
    p.add_argument("--seed-base", type=int, default=900_000, help="first seed (evaluation seeds: 900000.. shared, "
                   "770000.. held out; < 100000 is refused)")
    p.add_argument("--quick", action="store_true",
                   help="short drives (40 s), a 4 s lead-in and 600 harmonics: a smoke test")
    p.add_argument("--duration", type=float, default=None, help="every drive this long, s (default: each its own)")
    p.add_argument("--workers", type=int, default=2, help="processes (at most 2; 0 or 1: in this process)")
    p.add_argument("--out", default=str(REPO / "docs" / "POPULATION.md"), help="Markdown report")
    p.add_argument("--json", default=str(REPO / "docs" / "population.json"), help="all numbers, per car and summary")
    p.add_argument("--baseline", default=None, help="a previous --json to show as 'before'")
    p.add_argument("--no-baseline", action="store_true", help="show no 'before'")
    p.add_argument("--render-only", action="store_true",
                   help="re-read --json (identification re-parsed, summary re-aggregated) and rewrite it and --out")
    p.add_argument("--keep", default=None, help="keep each drive's recordings and outputs under this directory")
    p.add_argument("--no-identify", action="store_true", help="skip roadstream identify")
    p.add_argument("--roadstream", default=None, help="checkout whose roadstream/plugins/config to run")
    p.add_argument("--label", default=None, help="a sentence shown under the report's header (kept in the JSON)")
    p.add_argument("--summary-of-first", type=int, default=None, metavar="N",
                   help="print the targets table of the first N cars of --json (aggregated again) and exit; "
                        "writes nothing (to compare a run with a smaller one on the same seeds)")
    p.add_argument("--later-drive", action="store_true",
                   help="score each car's later drive: its own drive first stores the car it identifies "
                        "(vehicle_store), then another drive plan runs from that car (vehicle.start_from)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _baseline(args: argparse.Namespace) -> dict | None:
    if args.no_baseline:
        return None
    path = Path(args.baseline) if args.baseline else REPO / "docs" / "population_baseline.json"
    if not path.is_file() or path.resolve() == Path(args.json).resolve():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        print(f"evaluate_population: baseline {path} not read: {exc}", file=sys.stderr)
        return None


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)  # unwinds through the pool, which then stops its workers


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if argv is None:
        import signal

        signal.signal(signal.SIGTERM, _exit_on_sigterm)
    if args.roadstream:
        rs = Path(args.roadstream).resolve()
        if not (rs / "roadstream").is_dir() or not (rs / "config").is_dir():
            print(f"evaluate_population: {rs} has no roadstream/ and config/", file=sys.stderr)
            return 2
        # only roadstream/ and plugins/ of that checkout go first on the path (through a directory of links),
        # so this harness (tools/population) is always this tree's, also in the pool's worker processes
        import tempfile

        shim = Path(tempfile.mkdtemp(prefix="population-rs-"))
        for name in ("roadstream", "plugins"):
            if (rs / name).is_dir():
                (shim / name).symlink_to(rs / name, target_is_directory=True)
        os.environ["POPULATION_ROADSTREAM"] = str(rs)
        os.environ["PYTHONPATH"] = os.pathsep.join([str(shim), str(REPO), os.environ.get("PYTHONPATH", "")])
        sys.path[:0] = [str(shim)]
    if str(REPO) not in sys.path:
        sys.path.insert(1 if args.roadstream else 0, str(REPO))

    from tools.population.cars import check_evaluation_seed
    from tools.population.harness import Options, evaluate_population
    from tools.population.report import (
        aggregate,
        dump_doc,
        render_markdown,
        render_targets_text,
        rescore,
        targets_table,
    )

    out_md, out_json = Path(args.out), Path(args.json)
    if args.summary_of_first is not None:
        cars = sorted(json.loads(out_json.read_text())["cars"], key=lambda r: r["seed"])[:args.summary_of_first]
        print(f"{out_json}: the first {len(cars)} cars (seeds {cars[0]['seed']}..{cars[-1]['seed']})")
        print(render_targets_text(targets_table(aggregate(cars))))
        return 0
    if args.render_only:
        doc = rescore(json.loads(out_json.read_text()))
        if args.label is not None:
            doc["meta"]["label"] = args.label
        out_json.write_text(dump_doc(doc))
        out_md.write_text(render_markdown(doc, _baseline(args)))
        print(render_targets_text(targets_table(doc["summary"])))
        print(f"wrote {out_md}")
        return 0
    n = args.cars if args.cars is not None else (2 if args.quick else 50)
    if n < 1:
        print("evaluate_population: --cars must be >= 1", file=sys.stderr)
        return 2
    seeds = list(range(args.seed_base, args.seed_base + n))
    try:
        for s in (seeds[0], seeds[-1]):
            check_evaluation_seed(s)
    except ValueError as exc:
        print(f"evaluate_population: {exc}", file=sys.stderr)
        return 2
    duration = args.duration if args.duration is not None else (40.0 if args.quick else None)
    opts = Options(duration_s=duration, lead_s=4.0 if args.quick else None, n_harmonics=600 if args.quick else 1500,
                   identify=not args.no_identify, keep_dir=args.keep, later_drive=args.later_drive)
    import roadstream

    rs_path = str(Path(roadstream.__file__).resolve().parents[1])
    t0 = time.perf_counter()
    partial = out_json.with_suffix(".partial.jsonl")  # each car as it finishes, in case the run is cut short
    partial.parent.mkdir(parents=True, exist_ok=True)
    with open(partial, "w") as fh:
        def keep(r: dict) -> None:
            fh.write(json.dumps(r, default=float) + "\n")
            fh.flush()

        results = evaluate_population(seeds, opts, workers=args.workers, progress=not args.no_progress,
                                      on_result=keep)
    wall = time.perf_counter() - t0
    commit_dir = Path(rs_path)
    doc = {"meta": {"command": "tools/evaluate_population.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                    "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
                    "commit": _git(["rev-parse", "--short", "HEAD"], commit_dir) or "unknown (exported tree)",
                    "dirty": bool(_git(["status", "--porcelain", "--", "roadstream", "plugins", "config"], commit_dir)),
                    "roadstream_path": rs_path, "seeds": [seeds[0], seeds[-1]], "quick": bool(args.quick),
                    "workers": max(1, min(2, args.workers)), "wall_s": wall, "options": opts.__dict__,
                    "label": args.label},
           "summary": aggregate(results), "cars": results}
    if args.roadstream and (Path(args.roadstream) / "COMMIT").is_file():
        doc["meta"]["commit"] = (Path(args.roadstream) / "COMMIT").read_text().strip()
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(dump_doc(doc))
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(render_markdown(doc, _baseline(args)))
    print(render_targets_text(targets_table(doc["summary"])))
    partial.unlink(missing_ok=True)
    print(f"{len(results)} cars in {wall / 60:.1f} min; wrote {out_md} and {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
