"""The example third-party plugin (plugins/roadstream-example) conforms and registers by entry point."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from roadstream.testing import check_stage

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "plugins" / "roadstream-example"


def test_the_example_stage_passes_the_conformance_suite(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    from roadstream_example.moving_rms import MovingRms

    check_stage(MovingRms, work_dir=tmp_path)


def test_installed_it_is_listed_and_usable_in_a_graph(tmp_path: Path) -> None:
    target = tmp_path / "site"
    cp = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                         "--target", str(target), str(EXAMPLE)], capture_output=True, text=True, timeout=300)
    assert cp.returncode == 0, cp.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}
    cp = subprocess.run([sys.executable, "-m", "roadstream", "plugins"], capture_output=True, text=True, env=env,
                        timeout=120)
    assert cp.returncode == 0 and "example.moving_rms" in cp.stdout, cp.stdout + cp.stderr
    graph = tmp_path / "g.yaml"
    graph.write_text("version: 1\nclock: fast\nstages:\n"
                     "  - {id: src, plugin: testing.counter, params: {n: 300}}\n"
                     "  - {id: rms, plugin: example.moving_rms, params: {window: 20}, inputs: {in: src.out}}\n"
                     "  - {id: sink, plugin: testing.collect, inputs: {in: rms.out}}\n")
    cp = subprocess.run([sys.executable, "-m", "roadstream", "run", str(graph)], capture_output=True, text=True,
                        env={**env, "ROADSTREAM_TESTING_STAGES": "1"}, timeout=120)
    assert cp.returncode == 0, cp.stdout + cp.stderr
