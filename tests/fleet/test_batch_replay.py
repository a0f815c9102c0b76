"""Batch replay: a failing file is reported and retried once and does not abort the batch; Dask if installed."""

from __future__ import annotations

import importlib.util
import json

import pytest
from fleet_helpers import flaky_job, segment

from roadstream.fleet.batch_replay import replay_files
from roadstream.fleet.store import MapStore
from roadstream.io.mcap_io import McapJsonWriter


def _recording(path, vehicle: str, iri: float) -> None:
    with McapJsonWriter(path, metadata={"roadstream.graph": {"vehicle_id": vehicle, "stage": "sink"}}) as w:
        for k in range(4):
            w.write("/segments", "roadstream.Segment", (k + 1) * 10**9,
                    segment(48.0 + k * 0.0009, 11.0, iri=iri + k, start_distance=100.0 * k))


@pytest.fixture()
def logs(tmp_path):
    _recording(tmp_path / "a.mcap", "car1", 2.0)
    _recording(tmp_path / "b.mcap", "car2", 2.4)
    _recording(tmp_path / "flaky_c.mcap", "car3", 2.2)
    (tmp_path / "broken.mcap").write_bytes(b"this is not an mcap file")
    return tmp_path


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


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                    reason="dask.distributed is not installed (optional extra roadstream[dask])")
def test_dask_local_cluster_runs_the_same_job(logs):
    rep = replay_files([logs / "a.mcap", logs / "broken.mcap", logs / "b.mcap"], workers=2, engine="dask")
    assert [f.ok for f in rep.files] == [True, False, True] and rep.files[1].attempts == 2
    assert rep.fused == 8
