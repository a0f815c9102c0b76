"""A wheel installed outside the repository runs the main commands with no repository file.

The wheel is built from this checkout, installed with ``pip --target`` into a temporary folder, and
run from another temporary folder with that folder first on ``sys.path`` (the dependencies come from
the test's own environment). The checks: the package imported is the installed one; its built-in
stages resolve through the entry points; ``roadstream simulate`` -> ``roadstream replay IN`` writes
estimates with the packaged default graph; ``roadstream run live`` (the packaged graph) writes its
MCAP under the current directory, not inside the installed package.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from roadstream.io.zenoh_session import free_loopback_port

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    wheels = tmp_path_factory.mktemp("wheel")
    cp = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(REPO),
                         "-w", str(wheels)], capture_output=True, text=True, timeout=600)
    assert cp.returncode == 0, cp.stderr[-2000:]
    (wheel,) = wheels.glob("roadstream-*.whl")
    target = tmp_path_factory.mktemp("site")
    cp = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-compile", "--target",
                         str(target), str(wheel)], capture_output=True, text=True, timeout=600)
    assert cp.returncode == 0, cp.stderr[-2000:]
    return target


def _run(target: Path, cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ROADSTREAM_TESTING_STAGES")}
    env["PYTHONPATH"] = str(target)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_the_installed_package_is_the_wheel_and_has_its_data(installed: Path, tmp_path: Path) -> None:
    code = ("import roadstream, roadstream.resources as r, roadstream.core.registry as reg; "
            "print(roadstream.__file__); print(r.config_dir()); print(sorted(r.packaged_graphs())); "
            "print(reg.resolve('pasckf').__module__); print('testing.counter' in reg.builtin_plugins())")
    cp = _run(installed, tmp_path, "-c", code)
    assert cp.returncode == 0, cp.stderr
    mod, cfg, graphs, pasckf, testing = cp.stdout.strip().splitlines()
    assert Path(mod).resolve().is_relative_to(installed.resolve())
    assert Path(cfg).resolve().is_relative_to(installed.resolve()) and (Path(cfg) / "vehicle.yaml").is_file()
    assert "live" in graphs and "replay" in graphs
    assert pasckf == "roadstream.stages.pasckf"
    assert testing == "False"  # the test doubles are not built-ins of an installed package
    assert not (installed / "plugins").exists() and not (installed / "tools").exists()


def test_simulate_then_replay_with_the_packaged_graph(installed: Path, tmp_path: Path) -> None:
    cp = _run(installed, tmp_path, "-m", "roadstream", "simulate", "--scenario", "P2", "--duration", "8",
              "--out", "drive.mcap")
    assert cp.returncode == 0, cp.stderr
    cp = _run(installed, tmp_path, "-m", "roadstream", "replay", "drive.mcap", "--out", "est.mcap")
    assert cp.returncode == 0, cp.stderr
    from roadstream.io.mcap_io import read_columns

    road = read_columns(tmp_path / "est.mcap", "/estimate/road")
    assert len(road["t_ns"] if "t_ns" in road else next(iter(road.values()))) > 500


def test_run_the_packaged_live_graph_writes_under_the_current_directory(installed: Path, tmp_path: Path) -> None:
    port = free_loopback_port()
    cp = _run(installed, tmp_path, "-m", "roadstream", "run", "live", "--fast", "--duration", "3",
              "--set", f"zenoh.listen=[tcp/127.0.0.1:{port}]")
    assert cp.returncode == 0, cp.stderr
    assert (tmp_path / "out" / "demo.mcap").stat().st_size > 10_000
    assert not list(installed.rglob("*.mcap"))  # nothing written inside the installed package
