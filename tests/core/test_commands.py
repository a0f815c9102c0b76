"""Exit codes (0 ok, 2 bad input, 1 internal failure), one-line errors, SIGINT/SIGTERM shutdown."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time

import pytest
from core_helpers import REPO, chain, write_graph

from roadstream.cli.commands import cmd_graph, cmd_plugins, cmd_run

FILE_SINK = '''
import json
from dataclasses import dataclass, field
from pathlib import Path
from roadstream.core.stage import Stage

@dataclass(frozen=True)
class P:
    path: Path = field(default=Path("out.json"), metadata={"doc": "output file"})

class JsonSink(Stage):
    """Writes a JSON document that is only valid once closed (like an MCAP footer)."""
    Params = P
    outputs = {}
    def _open(self):
        self.f = open(self.params.path, "w")
        self.f.write('{"x": [')
        self.n = 0
    def _process_batch(self, b):
        for v in b["x"]:
            self.f.write(("," if self.n else "") + repr(float(v)))
            self.n += 1
        self.f.flush()
    def _close(self):
        self.f.write("]}")
        self.f.close()
'''


def test_run_ok_prints_summary(graph_file):
    err = io.StringIO()
    assert cmd_run(graph_file(chain(n=100)), out=err, status=False) == 0
    assert "run ended (end_of_stream)" in err.getvalue()


def test_run_duration_fast_and_overrides(graph_file):
    err = io.StringIO()
    path = graph_file(chain(n=0, clock="realtime", middle={"id": "mid", "plugin": "testing.iir"}))
    assert cmd_run(path, duration=1.0, fast=True, overrides=["mid.alpha=0.5"], out=err, status=False) == 0
    assert "run ended (duration) after 0.99 s" in err.getvalue()


@pytest.mark.parametrize("mutate, needle", [
    (lambda g: g["stages"][1].update(plugin="nope"), "unknown plugin 'nope'"),
    (lambda g: g["stages"][1].update(params={"bogus": 1}), "unknown param 'bogus'"),
    (lambda g: g["stages"][2].update(inputs={"in": "ghost.out"}), "unknown stage 'ghost'"),
    (lambda g: g.update(version=2), "'version' = 2"),
])
def test_bad_graph_exits_2_with_one_line(graph_file, mutate, needle):
    g = chain()
    mutate(g)
    err = io.StringIO()
    assert cmd_run(graph_file(g), out=err) == 2
    text = err.getvalue()
    assert needle in text and text.count("\n") == 1 and text.startswith("roadstream: error: ")
    assert "Traceback" not in text


def test_missing_graph_file_exits_2(tmp_path):
    err = io.StringIO()
    assert cmd_run(tmp_path / "none.yaml", out=err) == 2
    assert "cannot read graph file" in err.getvalue()


def test_failing_stage_exits_1_naming_it(graph_file):
    g = chain(middle={"id": "boom", "plugin": "testing.fail", "params": {"fail_on": 50}})
    g["stages"][2]["inputs"] = {"in": "boom.out"}
    err = io.StringIO()
    assert cmd_run(graph_file(g), out=err, status=False) == 1
    assert "roadstream: error: stage 'boom' (testing.fail): process failed: RuntimeError: boom at x=50" \
        in err.getvalue()
    assert "Traceback" not in err.getvalue()


def test_graph_command(graph_file):
    out = io.StringIO()
    assert cmd_graph(graph_file(chain()), out=out) == 0
    text = out.getvalue()
    assert "[src] testing.counter (source" in text and "graph is valid" in text
    bad = chain()
    bad["stages"][2]["inputs"] = {"in": "mid.nope"}
    out = io.StringIO()
    assert cmd_graph(graph_file(bad), out=out) == 2 and "no output port 'nope'" in out.getvalue()


def test_plugins_command_lists_params_and_marks_unavailable():
    out = io.StringIO()
    assert cmd_plugins(out=out) == 0
    text = out.getvalue()
    assert "testing.iir" in text and "alpha: float = 0.1 [1] [0.0, 1.0]  smoothing factor" in text
    assert "plugins available" in text


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_drains_flushes_and_closes_files(tmp_path, sig):
    (tmp_path / "json_sink.py").write_text(FILE_SINK)
    g = {"version": 1, "clock": "realtime", "stages": [
        {"id": "src", "plugin": "testing.counter", "params": {"n": 0}},
        {"id": "sink", "plugin": "json_sink.py:JsonSink", "params": {"path": "out.json"},
         "inputs": {"in": "src.out"}}]}
    path = write_graph(tmp_path / "g.yaml", g)
    code = ("import sys; from roadstream.cli.commands import cmd_run; "
            f"sys.exit(cmd_run({str(path)!r}, status=False, allow_local_plugins=True))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    out = tmp_path / "out.json"
    t_end = time.monotonic() + 20
    while (not out.exists() or out.stat().st_size < 40) and time.monotonic() < t_end:
        time.sleep(0.05)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 0, stderr
    assert "run ended (signal)" in stderr and signal.Signals(sig).name in stderr
    doc = json.loads(out.read_text())  # valid: closed properly
    assert doc["x"] == [float(i) for i in range(len(doc["x"]))] and len(doc["x"]) > 3
