"""Reprocessing at scale: many recordings in parallel, one fused map (``roadstream replay A.mcap B.mcap --workers N``).

A *job* turns one recording into ``(vehicle, log_time_ns, segment message)`` items:

* by default it reads the recording's ``/segments`` topic (a file a vehicle graph
  recorded with ``mcap_sink``); the vehicle id is the ``roadstream.graph`` metadata's
  ``vehicle_id``, else the file name;
* with ``graph``, it runs that graph file over the recording (fast clock): every stage
  with plugin ``recording`` (or an alias: ``mcap_source``, ``can_source``, ``csv_source``) gets
  ``path = the recording``, sinks are dropped and the output of the stage with plugin ``segments``
  is collected.

Jobs run in a local process pool (``engine="process"``, ``workers`` processes) or on a
Dask cluster (``engine="dask"``, the optional extra ``pip install 'roadstream[dask]'``):
``scheduler`` is the address of a running ``dask.distributed`` scheduler (it is connected
to, and left running), or empty for a local cluster of ``workers`` single-threaded
processes that listens on 127.0.0.1 only (no dashboard) and is closed afterwards. Either
way the job (:func:`run_job`, and a custom ``job``) must pickle: a module-level function,
importable where the workers run. A job that fails (or, on Dask, a task lost with its
worker) is reported with its error and retried once; a second failure is reported and the
batch goes on. The items are fused in the order of the input paths, whatever order the
jobs finish in, so the map does not depend on the scheduling; passes already in the store
(same vehicle and message) are not fused twice.
"""

from __future__ import annotations

import json
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RECORDING_PLUGINS = ("recording", "mcap_source", "can_source", "csv_source")  # as cmd_replay (cli/commands.py)

__all__ = ["FileResult", "ReplayReport", "replay_files", "run_job", "segments_from_graph", "segments_from_mcap"]

Item = tuple[str, int, dict[str, Any]]


@dataclass
class FileResult:
    """One recording's outcome: ``ok``, its items, how many attempts, the error of the last failure."""

    path: str
    ok: bool
    items: list[Item] = field(default_factory=list)
    attempts: int = 1
    error: str = ""


@dataclass
class ReplayReport:
    """What a batch did: per-file results, segments fused, and the map's counts afterwards."""

    files: list[FileResult]
    fused: int = 0
    duplicate: int = 0
    rejected: int = 0
    map_stats: dict[str, Any] = field(default_factory=dict)

    @property
    def failed(self) -> list[FileResult]:
        return [f for f in self.files if not f.ok]

    @property
    def retried(self) -> list[FileResult]:
        return [f for f in self.files if f.attempts > 1]

    def format(self) -> str:
        ok = len(self.files) - len(self.failed)
        lines = [(f"replay: {ok} of {len(self.files)} files ok ({len(self.retried)} retried); segments: "
                  f"{self.fused} fused, {self.duplicate} duplicate, {self.rejected} rejected")]
        for f in self.failed:
            lines.append(f"  FAILED after {f.attempts} attempts: {f.path}: {f.error}")
        return "\n".join(lines)


def segments_from_mcap(path: str) -> list[Item]:
    """The ``/segments`` messages of a recording, with its vehicle id."""
    from mcap.reader import make_reader

    from roadstream.io.mcap_io import iter_json_messages

    vehicle = Path(path).stem
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for rec in reader.iter_metadata():
            if rec.name == "roadstream.graph" and rec.metadata.get("vehicle_id"):
                vehicle = rec.metadata["vehicle_id"]
    items = [(vehicle, t, msg) for _topic, t, msg in iter_json_messages(path, ["/segments"])]
    if not items:
        raise ValueError(f"{path}: no /segments messages (record them with mcap_sink, or give a graph)")
    return items


def segments_from_graph(path: str, graph: str) -> list[Item]:
    """Run ``graph`` over the recording ``path`` and collect its segments."""
    from dataclasses import replace

    from roadstream.core.errors import ConfigError
    from roadstream.core.graph import InputSpec, StageSpec, compile_graph, load_graph
    from roadstream.core.runtime import Runtime
    from roadstream.io.contract import encode

    spec = load_graph(graph, fast=True)
    seg_ids = [s.id for s in spec.stages if s.plugin == "segments"]
    if not seg_ids:
        raise ConfigError(f"{graph}: replay graph needs a stage with plugin 'segments'")
    spec = replace(spec, zenoh=None, stages=tuple(
        replace(s, params={**s.params, "path": str(Path(path).resolve())}) if s.plugin in RECORDING_PLUGINS else s
        for s in spec.stages))
    roles = {sid: p.role for sid, p in compile_graph(spec).stages.items()}
    kept = [s for s in spec.stages if roles[s.id] != "sink"]  # the job collects instead of writing
    kept.append(StageSpec("_collect", "memory_sink", {}, (InputSpec("in", seg_ids[0], "out", 1000, "block"),)))
    rt = Runtime(compile_graph(replace(spec, stages=tuple(kept))))
    summary = rt.run()
    if not summary.ok:
        raise RuntimeError("; ".join(e["message"] for e in summary.errors))
    batch = rt.stage("_collect").result()  # type: ignore[attr-defined]
    return [(spec.vehicle_id, t, json.loads(d)) for _topic, t, d in encode("segments", batch)] if len(batch) else []


def run_job(path: str, graph: str | None = None, job: Callable[[str], list[Item]] | None = None) -> FileResult:
    """One attempt at one file; never raises (the error and its last frame are in the result)."""
    try:
        if job is not None:
            items = job(path)
        elif graph:
            items = segments_from_graph(path, graph)
        else:
            items = segments_from_mcap(path)
        return FileResult(path, True, list(items))
    except Exception as exc:  # noqa: BLE001 - reported per file, the batch goes on
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        return FileResult(path, False, error=f"{type(exc).__name__}: {exc}{where}")


def _with_retry(first: dict[str, FileResult], second: dict[str, FileResult]) -> dict[str, FileResult]:
    """Each path's outcome: its first attempt, or (when it failed) its retry, with ``attempts = 2``."""
    results: dict[str, FileResult] = {}
    for p, r in first.items():
        if p in second:
            r2 = second[p]
            r2.attempts = 2
            if not r2.ok:
                r2.error = f"{r2.error} (first attempt: {r.error})" if r2.error != r.error else r2.error
            results[p] = r2
        else:
            results[p] = r
    return results


def _run_process(paths: Sequence[str], workers: int, graph: str | None,
                 job: Callable[[str], list[Item]] | None) -> dict[str, FileResult]:
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=mp.get_context("spawn")) as pool:
        futs = {p: pool.submit(run_job, p, graph, job) for p in paths}
        first = {p: f.result() for p, f in futs.items()}
        again = {p: pool.submit(run_job, p, graph, job) for p, r in first.items() if not r.ok}
        second = {p: f.result() for p, f in again.items()}
    return _with_retry(first, second)


def _dask_attempt(client: Any, paths: Sequence[str], graph: str | None,
                  job: Callable[[str], list[Item]] | None) -> dict[str, FileResult]:
    """One attempt at each of ``paths`` on the cluster; a task that dies (worker lost, unpicklable result)
    is a failed attempt of its file, not the end of the batch."""
    futs = client.map(run_job, list(paths), graph=graph, job=job, pure=False)
    out: dict[str, FileResult] = {}
    for p, fut in zip(paths, futs, strict=True):
        try:
            out[p] = fut.result()
        except Exception as exc:  # noqa: BLE001 - reported per file, the batch goes on
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            out[p] = FileResult(p, False, error=f"{type(exc).__name__}: {first_line} (dask task)")
    return out


def _run_dask(paths: Sequence[str], workers: int, graph: str | None, job: Callable[[str], list[Item]] | None,
              scheduler: str | None) -> dict[str, FileResult]:
    """The same jobs on Dask: on the scheduler at ``scheduler`` (left running), else on a local cluster of
    ``workers`` processes that listens on loopback only and is closed afterwards."""
    from contextlib import ExitStack

    from roadstream.core.errors import ConfigError

    try:
        from dask.distributed import Client, LocalCluster  # type: ignore[import-not-found]
    except ImportError:
        raise ConfigError("--engine dask needs dask.distributed: pip install 'roadstream[dask]'") from None
    with ExitStack() as stack:  # closes the client, then the cluster we started, on every path
        if scheduler:
            try:
                client = Client(scheduler, set_as_default=False)
            except (OSError, ValueError) as exc:  # unreachable, or not an address
                raise ConfigError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
            stack.callback(client.close)  # only our connection: the scheduler is not ours to stop
        else:
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            stack.callback(cluster.close)
            client = Client(cluster, set_as_default=False)
            stack.callback(client.close)
        first = _dask_attempt(client, paths, graph, job)
        second = _dask_attempt(client, [p for p, r in first.items() if not r.ok], graph, job)
    return _with_retry(first, second)


def replay_files(paths: Iterable[str | Path], *, workers: int = 2, engine: str = "process",
                 scheduler: str | None = None, graph: str | Path | None = None, store: Any = None,
                 geojson: str | Path | None = None, job: Callable[[str], list[Item]] | None = None) -> ReplayReport:
    """Reprocess ``paths``; fuse into ``store`` (a MapStore; default: an in-memory map) and write ``geojson``.

    ``job`` replaces the default per-file job (it must be picklable: a module-level function).
    """
    from .aggregator import Aggregator
    from .geojson import cell_feature, feature_collection, write_geojson

    plist = [str(Path(p)) for p in paths]
    if engine not in ("process", "dask"):
        raise ValueError(f"replay: --engine {engine!r}: known: process, dask")
    g = str(graph) if graph else None
    if engine == "dask":
        results = _run_dask(plist, workers, g, job, scheduler)
    else:
        results = _run_process(plist, workers, g, job)
    files = [results[p] for p in plist]
    report = ReplayReport(files)
    agg = store.aggregator if store is not None else Aggregator()
    for f in files:
        if not f.ok:
            continue
        res = store.ingest(f.items) if store is not None else agg.ingest_many(f.items)
        for r in res:
            if r.status == "fused":
                report.fused += 1
            elif r.status == "duplicate":
                report.duplicate += 1
            else:
                report.rejected += 1
    report.map_stats = agg.stats()
    if geojson:
        write_geojson(geojson, feature_collection([cell_feature(c.to_message()) for c in agg.sorted_cells()]))
    return report
