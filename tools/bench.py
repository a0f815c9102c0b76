#!/usr/bin/env python3
"""Speed benchmarks of issue 6 and 14: `python tools/bench.py --out docs/BENCHMARKS.md` (make bench).

The cases live in tools/benchlib.py; nothing of it ships in the wheel.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))
from benchlib import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(prog="tools/bench.py"))
