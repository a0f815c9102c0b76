"""fleet-ingest under SIGTERM (how systemd, Docker and Kubernetes stop a service): a clean stop, like Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too

pytest.importorskip("zenoh")


def test_sigterm_stops_cleanly_with_the_final_stats(tmp_path):
    """Before: SIGTERM killed it (exit 143 / -15), no final tick, no stats printed or written."""
    stats = tmp_path / "stats.json"
    ep = f"tcp/127.0.0.1:{H.free_port()}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "roadstream", "fleet-ingest", "--listen", ep, "--tick-ms", "50",
                             "--stats-json", str(stats)], stderr=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                            cwd=Path(__file__).resolve().parents[2])
    try:
        t_end = time.monotonic() + 180
        line = b""
        while b"listening on" not in line:
            assert time.monotonic() < t_end and proc.poll() is None, "fleet-ingest did not start"
            line = proc.stderr.readline()
        time.sleep(0.3)  # a few ticks
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err.decode(errors="replace")[-2000:]
    last = [ln for ln in err.decode().splitlines() if ln.startswith("{")]
    assert last and json.loads(last[-1])["ticks"] > 0  # the final stats line
    rep = json.loads(stats.read_text())
    assert rep["stats"]["ticks"] > 0 and "refused" in rep["stats"]
