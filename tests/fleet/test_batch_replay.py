"""Batch replay (process pool): a failing file is reported and retried once and does not abort the batch.

The Dask engine: tests/fleet/test_dask_replay.py.
"""

from __future__ import annotations

import json

import pytest
from fleet_helpers import flaky_job, write_logs

from roadstream.fleet.batch_replay import replay_files
from roadstream.fleet.store import MapStore


@pytest.fixture()
def logs(tmp_path):
    return write_logs(tmp_path)


def test_failing_file_is_reported_retried_once_and_does_not_abort(logs):
    paths = [logs / "a.mcap", logs / "broken.mcap", logs / "flaky_c.mcap", logs / "b.mcap"]
    store = MapStore(logs / "map.sqlite")
    try:
        rep = replay_files(paths, workers=2, job=flaky_job, store=store, geojson=logs / "merged.geojson")
        assert [f.ok for f in rep.files] == [True, False, True, True]
        broken = rep.files[1]
        assert broken.attempts == 2 and broken.error and "FAILED after 2 attempts" in rep.format()
        assert rep.files[2].attempts == 2  # the transient failure succeeded on its retry
        assert rep.fused == 12 and store.stats()["cells"] == 4
        fc = json.loads((logs / "merged.geojson").read_text())
        assert [f["properties"]["passes"] for f in fc["features"]] == [3, 3, 3, 3]
        again = replay_files([logs / "a.mcap"], workers=1, store=store)  # already fused: nothing changes
        assert again.fused == 0 and again.duplicate == 4
    finally:
        store.close()
