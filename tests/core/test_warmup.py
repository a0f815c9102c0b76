"""Runtime warm-up at open: the operators' compiled kernels are loaded before the first sample, nothing is
emitted or written by it, and a stage whose warm-up fails still opens and runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage

REPO = Path(__file__).resolve().parents[2]

_CHILD = """
import json, sys
sys.path.insert(0, {repo!r}); sys.path.insert(0, {tests!r})
from pathlib import Path
from graph_helpers import write_live_graph
from roadstream.core.graph import compile_graph, load_graph
from roadstream.core.runtime import Runtime
from roadstream.kernels import sckf_numba, narx
g = write_live_graph(Path({tmp!r}), 2.0, Path({tmp!r}) / "out.mcap")
rt = Runtime(compile_graph(load_graph(g)), warmup={warm})
rt.open()
loaded = {{"sckf": len(sckf_numba.sckf_kernel.signatures), "narx": len(narx._run_nb.signatures)}}
rt.run()
print(json.dumps(loaded))
"""


def _loaded(tmp: Path, warm: bool) -> dict:
    code = _CHILD.format(repo=str(REPO), tests=str(REPO / "tests"), tmp=str(tmp), warm=warm)
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert cp.returncode == 0, cp.stderr[-2000:]
    return json.loads(cp.stdout.strip().splitlines()[-1])


def test_open_loads_the_kernels_only_with_warmup(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    cold = _loaded(tmp_path / "a", False)
    warm = _loaded(tmp_path / "b", True)
    assert cold == {"sckf": 0, "narx": 0}  # nothing compiled or loaded before the first sample
    assert warm["sckf"] >= 1 and warm["narx"] >= 1


class _Doubler(Stage):
    inputs = {"in": "any"}
    outputs = {"out": "any"}
    seen = 0

    @classmethod
    def example_input(cls):
        raise RuntimeError("no example today")

    def _process_batch(self, batch: Batch) -> Batch:
        type(self).seen += len(batch)
        return batch.with_columns(x=batch["x"] * 2)


def test_a_failing_warm_up_changes_nothing() -> None:
    st = _Doubler()
    st.open()
    st.warm_up()  # logged at debug, no exception, no state touched
    out = st.process({"in": Batch(np.arange(3, dtype=np.int64), {"x": np.ones(3)})})["out"]
    assert out["x"].tolist() == [2.0, 2.0, 2.0] and _Doubler.seen == 3
