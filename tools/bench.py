#!/usr/bin/env python3
"""Speed benchmarks of issue 6 (also `roadstream bench`); the implementation is roadstream/bench.py."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from roadstream.bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(prog="tools/bench.py"))
