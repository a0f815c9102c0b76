"""roadstream's formats are language-neutral: Node.js reads its MCAP and validates every message.

``validate_mcap.mjs`` reads the files with the TypeScript MCAP reader (``@mcap/core``, zstd
through ``@mcap/support``, files through ``@mcap/nodejs``) and validates each message with
ajv (JSON Schema draft 2020-12) against the schema stored in the file. The npm packages are
pinned in ``package.json`` and ``package-lock.json`` and installed with ``npm ci`` into
``tests/consumers/node_modules`` (git-ignored) when the lockfile changed since the last
install. The test is skipped only when ``node`` or ``npm`` is not installed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from roadstream.core.graph import compile_graph, parse_graph
from roadstream.core.runtime import Runtime

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
STAMP = HERE / "node_modules" / ".roadstream-lock.sha256"


@pytest.fixture(scope="module")
def node() -> str:
    node_bin, npm_bin = shutil.which("node"), shutil.which("npm")
    if node_bin is None or npm_bin is None:
        pytest.skip(f"Node.js consumers test needs node and npm on PATH (node: {node_bin}, npm: {npm_bin})")
    lock = hashlib.sha256((HERE / "package-lock.json").read_bytes()).hexdigest()
    if not STAMP.is_file() or STAMP.read_text().strip() != lock:
        # --ignore-scripts: the reader needs no install scripts; --prefer-offline: use the npm cache first
        proc = subprocess.run([npm_bin, "ci", "--ignore-scripts", "--no-audit", "--no-fund", "--prefer-offline"],
                              cwd=HERE, capture_output=True, text=True, timeout=600, check=False)
        if proc.returncode != 0:
            pytest.fail(f"npm ci failed in {HERE} (no registry and an empty npm cache?):\n{proc.stderr[-2000:]}")
        STAMP.write_text(lock)
    return node_bin


def validate(node_bin: str, *paths: Path) -> tuple[int, dict, str]:
    proc = subprocess.run([node_bin, str(HERE / "validate_mcap.mjs"), *map(str, paths)], cwd=HERE,
                          capture_output=True, text=True, timeout=120, check=False)
    report = json.loads(proc.stdout) if proc.stdout.strip() else {}
    return proc.returncode, report, proc.stderr


def python_counts(path: Path) -> tuple[dict[str, int], dict[str, str]]:
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    with open(path, "rb") as fh:
        for schema, channel, _message in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name if schema else ""
    return counts, schemas


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> list[Path]:
    tmp = tmp_path_factory.mktemp("consumers")
    sim = tmp / "simulate.mcap"
    proc = subprocess.run([sys.executable, "-m", "roadstream", "simulate", "--scenario", "P2", "--duration", "5",
                           "--out", str(sim)], cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    graph_out = tmp / "graph.mcap"
    g = {"version": 1, "clock": "fast", "vehicle": {"id": "car1"}, "stages": [
        {"id": "sim", "plugin": "synthetic", "params": {"scenario": "P2", "seed": 4, "duration_s": 12.0}},
        {"id": "resample", "plugin": "resampler",
         "inputs": {"suspension": "sim.suspension", "speed": "sim.speed", "gps": "sim.gps"}},
        {"id": "seg", "plugin": "segments", "params": {"elevation_column": "deflection", "uncertainty_draws": 2},
         "inputs": {"in": "resample.out"}},
        {"id": "est", "plugin": "passthrough", "inputs": {"in": "sim.truth"}},  # stand-in /estimate/road
        {"id": "rec", "plugin": "mcap_sink", "params": {"path": str(graph_out)},
         "inputs": {"estimate": "est.out", "segments": "seg.out", "suspension": "sim.suspension",
                    "speed": "sim.speed", "gps": "sim.gps", "truth": "sim.truth"}},
    ]}
    assert Runtime(compile_graph(parse_graph(g, REPO))).run().ok
    return [sim, graph_out]


def test_node_reads_roadstream_mcap_and_every_message_is_schema_valid(node, recordings):
    code, report, err = validate(node, *recordings)
    assert code == 0, f"node validation failed:\n{json.dumps(report, indent=1)[:3000]}\n{err}"
    for path in recordings:
        got = report["files"][str(path)]
        counts, schemas = python_counts(path)
        assert got["invalid"] == 0, got["errors"]
        assert got["topics"] == counts, path.name  # every message Python reads, Node reads
        assert got["schemas"] == schemas and got["messages"] == sum(counts.values())
    graph_topics = set(report["files"][str(recordings[1])]["topics"])
    assert {"/estimate/road", "/segments", "/vehicle/suspension", "/vehicle/speed", "/vehicle/gps",
            "/truth/road"} <= graph_topics


def test_node_rejects_a_message_its_schema_does_not_allow(node, tmp_path):
    from roadstream.io.mcap_io import McapJsonWriter

    path = tmp_path / "bad.mcap"
    with McapJsonWriter(path) as w:
        w.write_encoded("/vehicle/speed", "roadstream.Speed", 0, b'{"speed": 10.0}')
        w.write_encoded("/vehicle/speed", "roadstream.Speed", 20_000_000, b'{"speed": "fast"}')
        w.write_encoded("/vehicle/suspension", "roadstream.Suspension", 0, b'{"acc_sprung": 0.1}')
    code, report, _err = validate(node, path)
    assert code == 1
    got = report["files"][str(path)]
    assert got["messages"] == 3 and got["invalid"] == 2
    assert any("/vehicle/speed" in e and "number" in e for e in got["errors"]), got["errors"]
    assert any("/vehicle/suspension" in e and "acc_unsprung" in e for e in got["errors"]), got["errors"]
