"""The Dask engine of batch replay (optional extra roadstream[dask]), on local clusters bound to loopback."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="dask.distributed is not installed (optional extra roadstream[dask])")

from dask.distributed import Client, LocalCluster
from fleet_helpers import flaky_job, write_logs

from roadstream.cli import main
from roadstream.fleet.batch_replay import replay_files, segments_from_mcap


def where_job(path: str) -> list:
    """The default job, plus a note next to the file of where it ran and what that worker listens on."""
    import psutil
    from distributed import get_worker

    w = get_worker()
    listening = [c.laddr.ip for c in psutil.Process(os.getpid()).net_connections(kind="inet")
                 if c.status == psutil.CONN_LISTEN]
    Path(path).with_suffix(".where.json").write_text(json.dumps(
        {"worker": w.address, "scheduler": w.scheduler.address, "listening": listening, "pid": os.getpid()}))
    return segments_from_mcap(path)


def unpicklable_result_job(path: str) -> list:
    """'a*' files give a result the worker cannot send back (the task errs); others the default job."""
    import threading

    if Path(path).name.startswith("a"):
        return [("car1", 1, {"lock": threading.Lock()})]
    return segments_from_mcap(path)


@pytest.fixture()
def logs(tmp_path):
    return write_logs(tmp_path)


def _features(path: Path) -> list[dict]:
    return json.loads(path.read_text())["features"]


def test_local_cluster_fuses_the_same_map_as_the_process_pool_on_loopback_only(logs):
    paths = [logs / "b.mcap", logs / "a.mcap", logs / "flaky_c.mcap"]
    by_pool = replay_files(paths, workers=2, geojson=logs / "pool.geojson")
    by_dask = replay_files(paths, workers=2, engine="dask", job=where_job, geojson=logs / "dask.geojson")
    assert all(f.ok and f.attempts == 1 for f in by_dask.files) and [f.path for f in by_dask.files] == \
        [str(p) for p in paths]
    assert (by_dask.fused, by_dask.duplicate, by_dask.rejected) == (by_pool.fused, 0, 0) == (12, 0, 0)
    assert by_dask.map_stats == by_pool.map_stats
    pool, dask = _features(logs / "pool.geojson"), _features(logs / "dask.geojson")
    assert len(dask) == 4 and dask == pool  # same cells, same IRI values, same passes and times
    assert [f["properties"]["passes"] for f in dask] == [3, 3, 3, 3]
    where = [json.loads(p.with_suffix(".where.json").read_text()) for p in paths]
    assert all(w["scheduler"].startswith("tcp://127.0.0.1:") and w["worker"].startswith("tcp://127.0.0.1:")
               for w in where)
    assert all(ip == "127.0.0.1" for w in where for ip in w["listening"]) and all(w["listening"] for w in where)
    assert all(w["pid"] != os.getpid() for w in where)  # worker processes, not threads of this one


def test_failing_and_missing_files_are_reported_retried_once_and_the_rest_is_fused(logs):
    paths = [logs / "a.mcap", logs / "missing.mcap", logs / "flaky_c.mcap", logs / "broken.mcap", logs / "b.mcap"]
    rep = replay_files(paths, workers=2, engine="dask", job=flaky_job, geojson=logs / "merged.geojson")
    assert [f.ok for f in rep.files] == [True, False, True, False, True]
    assert [f.attempts for f in rep.files] == [1, 2, 2, 2, 1]  # flaky_c failed once, then succeeded
    missing, broken = rep.files[1], rep.files[3]
    assert "FileNotFoundError" in missing.error and "missing.mcap" in missing.error and broken.error
    text = rep.format()
    assert "3 of 5 files ok (3 retried)" in text and text.count("FAILED after 2 attempts") == 2
    assert rep.fused == 12 and [f["properties"]["passes"] for f in _features(logs / "merged.geojson")] == [3] * 4


def test_a_task_that_errs_on_the_cluster_is_a_failed_file_and_the_cluster_is_closed(logs, monkeypatch):
    import dask.distributed

    started = []

    class Recorded(LocalCluster):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            started.append(self)

    monkeypatch.setattr(dask.distributed, "LocalCluster", Recorded)
    rep = replay_files([logs / "a.mcap", logs / "b.mcap"], workers=1, engine="dask", job=unpicklable_result_job)
    assert [f.ok for f in rep.files] == [False, True] and rep.files[0].attempts == 2 and rep.fused == 4
    assert rep.files[0].error.startswith("TypeError: Could not serialize") and "\n" not in rep.files[0].error
    assert len(started) == 1 and started[0].status.name == "closed"

    import roadstream.fleet.batch_replay as br

    def boom(*_a, **_k):
        raise RuntimeError("boom")

    monkeypatch.setattr(br, "_dask_attempt", boom)  # an error mid-batch still closes client and cluster
    with pytest.raises(RuntimeError, match="boom"):
        replay_files([logs / "a.mcap"], workers=1, engine="dask")
    assert len(started) == 2 and started[1].status.name == "closed"


def test_explicit_scheduler_is_used_and_left_running(logs):
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        rep = replay_files([logs / "a.mcap", logs / "broken.mcap", logs / "b.mcap"], workers=7, engine="dask",
                           scheduler=address)
        assert [f.ok for f in rep.files] == [True, False, True] and rep.files[1].attempts == 2
        assert rep.fused == 8
        with Client(address, set_as_default=False) as client:  # the scheduler and its worker are still there
            assert len(client.scheduler_info()["workers"]) == 1
            assert client.submit(sum, [1, 2], pure=False).result(timeout=10) == 3
        assert cluster.status.name == "running"


def test_cli_replay_with_the_dask_engine_writes_geojson(logs, capsys):
    out = logs / "merged.geojson"
    rc = main(["replay", str(logs / "a.mcap"), str(logs / "b.mcap"), "--engine", "dask", "--workers", "2",
               "--geojson", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "2 of 2 files ok" in err and "merged map ->" in err
    assert len(_features(out)) == 4


def test_cli_replay_reports_an_unreachable_scheduler(logs, capsys):
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        rc = main(["replay", str(logs / "a.mcap"), "--engine", "dask", "--scheduler", "tcp://127.0.0.1:1"])
    assert rc == 2 and "--scheduler tcp://127.0.0.1:1: cannot connect" in capsys.readouterr().err
