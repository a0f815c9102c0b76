"""Every compiled kernel is cached on disk, and a second process loads it instead of compiling (issue 14).

Start-up to the first estimate is dominated by numba compilation when the cache is cold (about 80 %
of it, docs/BENCHMARKS.md); a kernel without ``cache=True`` is compiled again by every process.
The first test finds every numba dispatcher in the packages that hold compiled code and checks that
it writes a disk cache; the second runs the same small kernel in two fresh processes sharing one
empty ``NUMBA_CACHE_DIR`` and reads numba's own dispatcher statistics (cache hits and misses).
"""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[2]

# packages and modules whose numba functions run in a graph (kernels, codec, simulator, IRI)
COMPILED = ("roadstream.kernels", "roadstream.io.mcap_fast", "roadstream.physics.simulate",
            "roadstream.analysis.iri")


def _modules() -> list[ModuleType]:
    mods = []
    for name in COMPILED:
        mod = importlib.import_module(name)
        mods.append(mod)
        if hasattr(mod, "__path__"):
            for info in pkgutil.iter_modules(mod.__path__, prefix=f"{name}."):
                mods.append(importlib.import_module(info.name))
    return mods


def _dispatchers() -> dict[str, object]:
    from numba.core.dispatcher import Dispatcher

    found: dict[str, object] = {}
    for mod in _modules():
        for attr, obj in vars(mod).items():
            if isinstance(obj, Dispatcher) and obj.py_func.__module__ == mod.__name__:
                found[f"{mod.__name__}.{attr}"] = obj
    return found


def test_every_compiled_function_is_cached_on_disk() -> None:
    from numba.core.caching import NullCache

    found = _dispatchers()
    assert len(found) >= 20, f"too few numba functions found ({len(found)}): the scan is broken"
    uncached = sorted(name for name, d in found.items() if isinstance(d._cache, NullCache))  # type: ignore[attr-defined]
    assert not uncached, f"numba functions without cache=True (compiled again by every process): {uncached}"


_CHILD = """
import json, sys
import numpy as np
from roadstream.kernels.sos import _sos, sosfilt_fast
sos = np.array([[0.9, -1.8, 0.9, 1.0, -1.8, 0.81]])
y, _ = sosfilt_fast(sos, np.linspace(0.0, 1.0, 50), np.zeros((1, 2)))
st = _sos.stats
print(json.dumps({"hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values()),
                  "y": float(y[-1])}))
"""


def _child(cache_dir: Path) -> dict[str, float]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "PYTHONPATH": str(REPO)}
    cp = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=120,
                        cwd=str(REPO))
    assert cp.returncode == 0, cp.stderr[-2000:]
    return json.loads(cp.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_kernel_from_the_cache(tmp_path: Path) -> None:
    first = _child(tmp_path)
    assert first["misses"] == 1 and first["hits"] == 0, first  # an empty cache: compiled (and saved)
    assert any(tmp_path.rglob("sos._sos-*.nbi")), sorted(p.name for p in tmp_path.rglob("*"))
    second = _child(tmp_path)
    assert second["hits"] == 1 and second["misses"] == 0, second  # loaded, not compiled
    assert second["y"] == first["y"]  # the cached code computes the same bits
