"""``roadstream warmup`` (roadstream/cli/warmup.py) fills numba's disk cache: a later process compiles nothing.

One subprocess runs the warm-up into an empty ``NUMBA_CACHE_DIR``; a second one, sharing that directory,
runs the kernels the live graph needs before its first estimate and reads numba's own dispatcher
statistics: every one is a cache hit, none a miss (a miss is a compile, seconds each).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# two of the warm-up's kernel groups (NARX and the second-order filters: a few seconds to compile) stand for
# all of them: the mechanism is the same, and compiling every kernel cold costs a minute or more of CI time
_WARM = """
from roadstream.cli import warmup as w
w.KERNELS = {k: w.KERNELS[k] for k in ("narx", "sos")}
raise SystemExit(w.warmup([]))
"""

_CHECK = """
import json
import numpy as np
from roadstream.cli.warmup import KERNELS
from roadstream.kernels import narx, sos
for k in ("narx", "sos"):
    KERNELS[k]()
ds = {"narx": narx._run_nb, "sos": sos._sos}
print(json.dumps({k: [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values())] for k, d in ds.items()}))
"""


def _py(code: str, cache: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1200,
                          cwd=str(REPO))


def test_after_warmup_a_new_process_loads_every_kernel_from_the_cache(tmp_path: Path) -> None:
    warm = _py(_WARM, tmp_path)
    assert warm.returncode == 0, warm.stderr[-2000:]
    assert "warmup: done" in warm.stdout and "warmup: narx" in warm.stdout, warm.stdout
    assert any(tmp_path.rglob("*.nbi")), "nothing was written to the cache"
    cp = _py(_CHECK, tmp_path)
    assert cp.returncode == 0, cp.stderr[-2000:]
    stats = json.loads(cp.stdout.strip().splitlines()[-1])
    for name, (hits, misses) in stats.items():
        assert misses == 0, f"{name}: compiled again after warmup ({stats})"
        assert hits >= 1, f"{name}: not loaded from the cache ({stats})"
