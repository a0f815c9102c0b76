"""One synthetic drive through every input format gives the same estimates as the MCAP path."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

from roadstream.cli.commands import cmd_replay, cmd_run
from roadstream.io.can_io import drive_frames, write_can_log
from roadstream.io.csv_io import write_csv
from roadstream.io.drive_mcap import write_drive
from roadstream.io.mcap_io import read_columns
from roadstream.scenarios import get_scenario, simulate

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def drive():
    return simulate(get_scenario("P2"), seed=1, duration_s=20.0)


@pytest.fixture(scope="module")
def reference(drive, tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    write_drive(drive, d / "drive.mcap")
    assert cmd_replay(d / "drive.mcap", d / "est.mcap", status=False) == 0
    return read_columns(d / "est.mcap", "/estimate/road", ["elevation"])


def _estimates(path: Path) -> dict[str, np.ndarray]:
    return read_columns(path, "/estimate/road", ["elevation"])


@pytest.mark.parametrize("ext", ["csv"])
def test_full_precision_formats_are_bit_identical(drive, reference, tmp_path, ext) -> None:
    src = tmp_path / f"drive.{ext}"
    write_csv(drive, src)
    assert cmd_replay(src, tmp_path / "est.mcap", status=False) == 0
    est = _estimates(tmp_path / "est.mcap")
    assert np.array_equal(est["t_ns"], reference["t_ns"])
    assert np.array_equal(est["elevation"], reference["elevation"], equal_nan=True)


def _close_to_reference(est: dict, reference: dict) -> None:
    # within the DBC's quantisation (1e-4 m/s^2 steps): the estimates agree to well under a millimetre
    assert np.array_equal(est["t_ns"], reference["t_ns"])
    ok = np.isfinite(est["elevation"]) & np.isfinite(reference["elevation"])
    assert ok.sum() > 0.99 * ok.size
    assert np.abs(est["elevation"][ok] - reference["elevation"][ok]).max() < 2e-3
    assert np.sqrt(np.mean((est["elevation"][ok] - reference["elevation"][ok]) ** 2)) < 2e-4


@pytest.mark.parametrize("ext", ["asc", "blf", "log", "trc"])
def test_can_logs_match_within_quantisation(drive, reference, tmp_path, ext) -> None:
    src = tmp_path / f"drive.{ext}"
    write_can_log(drive, src)
    assert cmd_replay(src, tmp_path / "est.mcap", status=False) == 0
    _close_to_reference(_estimates(tmp_path / "est.mcap"), reference)


def test_virtual_can_bus_matches(drive, reference, tmp_path) -> None:
    import can

    channel = f"rs-{uuid.uuid4().hex[:8]}"
    g = yaml.safe_load((REPO / "config" / "replay.yaml").read_text())
    g["vehicle"]["params"] = str(REPO / "config" / "vehicle.yaml")
    g["stages"][0] = {"id": "source", "plugin": "can_bus",
                      "params": {"interface": "virtual", "channel": channel, "idle_timeout_s": 1.0,
                                 "options": {"preserve_timestamps": True}}}
    for st in g["stages"]:
        if st["id"] == "record":
            st["params"]["path"] = str(tmp_path / "est.mcap")
            st["inputs"].pop("truth", None)
    path = tmp_path / "bus.yaml"
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    frames = list(drive_frames(drive))
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)

    def send() -> None:
        time.sleep(0.5)  # the graph's bus is open by then
        for i, f in enumerate(frames):
            sender.send(f)
            if i % 500 == 0:
                time.sleep(0.001)

    th = threading.Thread(target=send, daemon=True)
    th.start()
    try:
        assert cmd_run(path, status=False) == 0
    finally:
        th.join(30)
        sender.shutdown()
    _close_to_reference(_estimates(tmp_path / "est.mcap"), reference)


def test_live_graph_and_replay_give_the_same_estimates(tmp_path, live_graph) -> None:
    assert cmd_run(live_graph(tmp_path, 15.0, tmp_path / "live.mcap"), status=False) == 0
    assert cmd_replay(tmp_path / "live.mcap", tmp_path / "replay.mcap", status=False) == 0
    a, b = _estimates(tmp_path / "live.mcap"), _estimates(tmp_path / "replay.mcap")
    assert np.array_equal(a["t_ns"], b["t_ns"])
    assert np.array_equal(a["elevation"], b["elevation"], equal_nan=True)  # to the bit
