"""The runtime: a single-threaded, deterministic, cooperative scheduler over a validated graph.

Why one thread: the stages are numpy-bound Python, the GIL serialises them anyway, and a
fixed schedule makes live and replay runs give the same bits.

One *tick*:

1. each source (in graph order) is polled; with a realtime clock a batch is released when
   its last sample time is due, and a late source releases every due batch (catch-up);
   with a fast clock each source releases one batch per tick;
2. each other stage, in topological order, takes at most one batch from every input queue
   that has one and processes them in one call; the outputs go to the consumers' queues.
   With a realtime clock, a queue that holds several batches (the catch-up after a stall:
   a late source releases every due batch at once) is taken whole, its batches joined into
   one (:meth:`Edge.pop_joined`), so the backlog drains in one tick instead of one tick per
   batch: each queued sample no longer waits for every batch ahead of it to cross the whole
   graph one by one (the live p99, docs/BENCHMARKS.md). The stages are chunking-invariant
   (tests compare chunked to one-pass runs), so the result is the same; the fast clock
   (replay) keeps one batch per tick.

A stage that raises is handled by its ``on_error`` policy (or the graph's ``on_stage_error``):
``stop`` ends the run naming the stage; ``skip`` drops the batch it failed on (its samples
counted in ``lost`` and ``skipped_batches``) and goes on; ``restart`` re-creates the stage from
its params (fresh state; a source resumes from its last snapshot, so that it does not emit its
stream again), drops the batch and goes on, at most ``max_restarts`` times. The
graph-level ``on_stage_error: restart`` rebuilds from the stage's last snapshot instead. Every
failure is logged with the stage id and counted in :meth:`Runtime.status`.

Every edge is a bounded queue (``queue_size`` batches). ``block``: a stage (source or
not) is not run while one of its ``block`` output queues is full -- nothing is lost, the
upstream waits. ``drop_oldest``: the oldest batch is dropped and counted.

Between ticks (a batch boundary) the runtime applies hot swaps (:mod:`.swap`), checks
``stop()`` requests and publishes its status. On stop (end of stream, ``duration_s``,
SIGINT/SIGTERM, a fatal stage error) sources are no longer polled, the queues drain, every
stage is flushed in topological order (its flush output drains before the next flush) and
closed.

>>> from roadstream.core.graph import compile_graph, parse_graph
>>> plan = compile_graph(parse_graph({"version": 1, "clock": "fast", "stages": [
...     {"id": "src", "plugin": "testing.counter", "params": {"n": 50, "batch": 8}},
...     {"id": "sink", "plugin": "testing.collect", "inputs": {"in": "src.out"}}]}))
>>> rt = Runtime(plan)
>>> summary = rt.run()
>>> summary.reason, summary.stages["sink"]["samples_in"], len(rt.stage("sink").result())
('end_of_stream', 50, 50)
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import IO, Any, Callable, Mapping

from .batch import Batch
from .clock import Clock, FastClock, RealtimeClock
from .errors import RoadstreamError, StageError
from .graph import GraphPlan, GraphSpec, InputSpec, StagePlan, compile_graph
from .signals import install_signal_handlers
from .stage import Stage, StageContext, StageSnapshot
from .swap import SwapResult, diff_plans

__all__ = ["Edge", "Runtime", "RunSummary", "install_signal_handlers", "make_clock"]

log = logging.getLogger("roadstream.runtime")

CATCHUP_LIMIT = 64
"""Most batches one realtime source may release in one tick when it is late."""

MAX_IDLE_WAIT_S = 0.005
"""Longest sleep between ticks, so swaps and stops are served promptly."""

MAX_ERRORS_KEPT = 200
"""Most entries the run keeps in ``errors`` (every failure is still counted per stage; a fatal one is always kept)."""

MAX_SOURCE_SKIPS = 100
"""A source with ``on_error: skip`` whose poll fails this many times in a row stops the graph (it makes no progress)."""

ON_ERROR = ("stop", "skip", "restart")


def make_clock(spec: GraphSpec) -> Clock:
    return RealtimeClock() if spec.clock == "realtime" else FastClock()


class Edge:
    """A bounded queue from ``src.src_port`` to ``dst.dst_port`` with policy ``block`` or ``drop_oldest``.

    >>> import numpy as np
    >>> e = Edge(InputSpec("in", "a", "out", queue_size=2, policy="drop_oldest"), "b")
    >>> for i in range(3):
    ...     e.push(Batch(np.array([i]), {}))
    >>> [int(b.t_ns[0]) for b in e.queue], e.dropped_batches, e.dropped_samples
    ([1, 2], 1, 1)
    """

    def __init__(self, spec: InputSpec, dst: str) -> None:
        self.spec = spec
        self.dst = dst
        self.queue: deque[Batch] = deque()
        self.dropped_batches = 0
        self.dropped_samples = 0
        self.max_depth = 0

    @property
    def src(self) -> str:
        return self.spec.stage

    @property
    def name(self) -> str:
        return f"{self.spec.stage}.{self.spec.src_port} -> {self.dst}.{self.spec.port}"

    def full(self) -> bool:
        return len(self.queue) >= self.spec.queue_size

    def blocks(self) -> bool:
        """True when this queue holds its producer back."""
        return self.spec.policy == "block" and self.full()

    def push(self, batch: Batch) -> None:
        self.queue.append(batch)
        if self.spec.policy == "drop_oldest":
            while len(self.queue) > self.spec.queue_size:
                old = self.queue.popleft()
                self.dropped_batches += 1
                self.dropped_samples += len(old)
        self.max_depth = max(self.max_depth, len(self.queue))

    def pop(self) -> Batch:
        return self.queue.popleft()

    def pop_joined(self, limit: int) -> Batch:
        """The oldest batch joined with the batches queued right behind it that have its columns and
        its meta (the same object, or both empty), at most ``limit`` batches in all.

        >>> import numpy as np
        >>> e = Edge(InputSpec("in", "a", "out", queue_size=8), "b")
        >>> for i in range(3):
        ...     e.push(Batch(np.array([i]), {"x": np.array([float(i)])}))
        >>> e.push(Batch(np.array([3]), {"y": np.array([0.0])}))
        >>> e.pop_joined(8).t_ns.tolist(), len(e.queue)
        ([0, 1, 2], 1)
        """
        first = self.queue.popleft()
        if not self.queue or limit <= 1:
            return first
        parts = [first]
        cols, meta = first.columns, first.meta
        while self.queue and len(parts) < limit:
            nxt = self.queue[0]
            if nxt.columns != cols or not (nxt.meta is meta or (not nxt.meta and not meta)):
                break
            parts.append(self.queue.popleft())
        return first if len(parts) == 1 else Batch.concat(parts)

    def clear(self) -> int:
        """Discard the queue; returns how many samples were in it."""
        n = sum(len(b) for b in self.queue)
        self.queue.clear()
        return n


@dataclass
class RunSummary:
    """What :meth:`Runtime.run` returns. ``ok`` is False when a stage failed fatally."""

    reason: str  # end_of_stream | duration | signal | stopped | error
    wall_s: float
    stream_s: float
    stages: dict[str, dict[str, Any]]
    drops: int
    errors: list[dict[str, str]] = field(default_factory=list)
    swaps: list[dict[str, Any]] = field(default_factory=list)
    ok: bool = True

    def format(self) -> str:
        lost = sum(int(c.get("lost", 0)) for c in self.stages.values())
        lines = [f"run ended ({self.reason}) after {self.stream_s:.2f} s of stream in {self.wall_s:.2f} s wall; "
                 f"drops {self.drops}; errors {len(self.errors)}; swaps {len(self.swaps)}"
                 + (f"; lost {lost} samples" if lost else "")]
        for sid, c in self.stages.items():
            extra = "".join(f"  {k} {c[k]}" for k in ("lost", "skipped_batches", "restarts") if c.get(k))
            lines.append(f"  {sid:<16} in {c['samples_in']:>9}  out {c['samples_out']:>9}  drops {c['drops']:>6}  "
                         f"{c['ns_per_sample'] / 1000:8.2f} us/sample  errors {c['errors']}{extra}")
        for e in self.errors:
            lines.append(f"  error: {e['message']} ({e['action']})")
        return "\n".join(lines)


class Runtime:
    """Runs a :class:`GraphPlan`. Build, then ``run()``; other threads may ``stop()`` and ``request_swap()``.

    ``status_stream``: a text stream for a one-line status (``\\r``-refreshed) every
    ``status_interval_s``; ``status_listeners``: callables given :meth:`status` as often
    (the Zenoh status publisher is one). ``zenoh_provider`` opens the shared session lazily.
    ``warmup``: at open, run every operator's warm-up input through a throwaway copy of it
    (:meth:`Stage.warm_up`), so numba's machinery and the kernels' cached code load before the
    first sample, not in the first ticks (tens of MB and ms that would otherwise land inside the run).
    """

    def __init__(self, plan: GraphPlan, *, clock: Clock | None = None, status_stream: IO[str] | None = None,
                 status_interval_s: float = 1.0, zenoh_provider: Callable[[], Any] | None = None,
                 warmup: bool = True) -> None:
        self.plan = plan
        self.warmup = warmup
        self.clock = clock if clock is not None else make_clock(plan.spec)
        self.status_stream = status_stream
        self.status_interval_s = status_interval_s
        self.status_listeners: list[Callable[[dict[str, Any]], None]] = []
        self.zenoh_provider = zenoh_provider
        self.stages: dict[str, Stage] = {}
        self.edges: dict[tuple[str, str], Edge] = {}
        self.out_edges: dict[str, list[Edge]] = {}
        self.in_edges: dict[str, list[Edge]] = {}
        self.restarts: dict[str, int] = {}
        self.lost: dict[str, int] = {}
        self.skipped: dict[str, int] = {}
        self.failures: dict[str, int] = {}
        self._source_fails: dict[str, int] = {}
        self.errors: list[dict[str, str]] = []
        self.errors_total = 0
        self.swaps: list[dict[str, Any]] = []
        self._pending: dict[str, dict[str, Batch]] = {}
        self._done_sources: set[str] = set()
        self._dead: set[str] = set()
        self._last_snap: dict[str, StageSnapshot] = {}
        self._wake = threading.Event()
        self._stop_reason: str | None = None
        self._control: queue.Queue[tuple[Callable[["Runtime"], Any], Future[Any]]] = queue.Queue()
        self._opened = False
        self._finished = False
        self._t_first: int | None = None
        self._t_last: int | None = None
        self._duration_ns: int | None = None
        self._cut = False
        self._wall0 = 0.0
        self._last_status = 0.0
        self.running = False
        self.thread: threading.Thread | None = None

    @classmethod
    def from_spec(cls, spec: GraphSpec, **kwargs: Any) -> "Runtime":
        return cls(compile_graph(spec), **kwargs)

    # ---- construction ------------------------------------------------------------------
    def make_context(self, sid: str, plan: GraphPlan | None = None) -> StageContext:
        plan = plan or self.plan
        spec = plan.spec
        return StageContext(stage_id=sid, plugin=plan.stages[sid].spec.plugin, vehicle_id=spec.vehicle_id,
                            vehicle_params_path=spec.vehicle_params,
                            vehicle_identified=spec.vehicle_start_from is not None
                            and spec.vehicle_params == spec.vehicle_start_from, clock=self.clock,
                            logger=logging.getLogger(f"roadstream.stage.{sid}"), base_dir=spec.base_dir,
                            batch_live_ms=spec.batch_live_ms, batch_replay_samples=spec.batch_replay_samples,
                            zenoh_provider=self.zenoh_provider)

    def build_stage(self, sid: str, plan: GraphPlan, resume_state: StageSnapshot | None = None) -> Stage:
        """Construct and open one stage of ``plan`` (errors name the stage)."""
        p: StagePlan = plan.stages[sid]
        try:
            stage = p.cls(p.params, resume_state=resume_state, context=self.make_context(sid, plan))
            stage.open()
        except StageError:
            raise
        except Exception as exc:
            raise StageError(f"stage {sid!r} ({p.spec.plugin}): failed to build: {type(exc).__name__}: {exc}",
                             sid) from exc
        return stage

    def wire(self, plan: GraphPlan) -> None:
        """(Re)build the edges for ``plan``, keeping the queue of every edge whose endpoints are unchanged."""
        old = self.edges
        edges: dict[tuple[str, str], Edge] = {}
        for sid, inp in plan.edges():
            key = (sid, inp.port)
            e = old.get(key)
            if e is not None and (e.spec.stage, e.spec.src_port) == (inp.stage, inp.src_port):
                e.spec = inp  # queue size / policy may change; contents stay
            else:
                if e is not None:
                    self.lost[sid] = self.lost.get(sid, 0) + e.clear()
                e = Edge(inp, sid)
            edges[key] = e
        for key, e in old.items():
            if key not in edges:
                self.lost[e.dst] = self.lost.get(e.dst, 0) + e.clear()
        self.edges = edges
        self.out_edges = {sid: [] for sid in plan.order}
        self.in_edges = {sid: [] for sid in plan.order}
        for (sid, _port), e in edges.items():
            self.in_edges[sid].append(e)
            self.out_edges[e.src].append(e)

    def open(self) -> None:
        """Build and open every stage in topological order; on failure close what was opened."""
        if self._opened:
            return
        try:
            for sid in self.plan.order:
                self.stages[sid] = self.build_stage(sid, self.plan)
                self.restarts[sid] = 0
                pol = self.policy(sid)
                if pol == "snapshot" or (pol == "restart" and not self.plan.stages[sid].in_ports):
                    self._last_snap[sid] = self.stages[sid].snapshot()
        except BaseException:
            self._close_all()
            raise
        if self.warmup:
            t0 = time.perf_counter()
            for sid in self.plan.order:
                self.stages[sid].warm_up()
            log.debug("warm-up of %d stages: %.2f s", len(self.stages), time.perf_counter() - t0)
        self.wire(self.plan)
        self._opened = True

    def stage(self, sid: str) -> Stage:
        return self.stages[sid]

    @property
    def sources(self) -> list[str]:
        return [sid for sid in self.plan.order if self.plan.stages[sid].role == "source"]

    # ---- control from other threads ----------------------------------------------------
    def stop(self, reason: str = "stopped") -> None:
        """Ask the run to end: sources stop, queues drain, sinks flush and close. Thread-safe."""
        if self._stop_reason is None:
            self._stop_reason = reason
        self._wake.set()

    def call_at_boundary(self, fn: Callable[["Runtime"], Any]) -> "Future[Any]":
        """Run ``fn(runtime)`` in the runtime's thread between two ticks; returns a Future of its result."""
        fut: Future[Any] = Future()
        if self._finished:
            fut.set_exception(RoadstreamError("the runtime is not running"))
            return fut
        self._control.put((fn, fut))
        self._wake.set()
        return fut

    def request_swap(self, new: GraphSpec | GraphPlan) -> "Future[Any]":
        """Validate ``new`` here, then swap at the next batch boundary; the Future gives a SwapResult."""
        try:
            plan = new if isinstance(new, GraphPlan) else compile_graph(new)
        except RoadstreamError as exc:
            fut: Future[Any] = Future()
            fut.set_result(SwapResult.rejected(f"new graph rejected, old graph keeps running: {exc}"))
            return fut
        return self.call_at_boundary(lambda rt: rt.apply_swap(plan))

    def apply_swap(self, new: GraphPlan) -> SwapResult:
        """Apply ``new`` now (see :mod:`.swap`). Call it between two ticks, in the runtime's thread:
        :meth:`request_swap` does; a caller elsewhere uses that instead."""
        t0 = time.perf_counter()
        try:
            d = diff_plans(self.plan, new)
        except RoadstreamError as exc:
            return SwapResult.rejected(f"swap refused, old graph keeps running: {exc}")
        if d.empty:
            return SwapResult(True, "no change")
        built: dict[str, Stage] = {}
        resumed: list[str] = []
        fresh: list[str] = []
        notes: list[str] = []
        failed = self._build_swapped(new, d, built, resumed, fresh, notes)
        if failed is not None:
            return failed
        errors = self._commit_swap(new, d, built, fresh)  # from here on nothing may fail half-way
        pause = time.perf_counter() - t0
        result = SwapResult(
            True,
            f"swapped: {len(resumed)} resumed, {len(fresh)} fresh, {len(d.added)} added, {len(d.removed)} removed, "
            f"{len(d.rewired)} rewired; pause {pause * 1000:.2f} ms"
            + (f"; {len(errors)} error(s) flushing/closing the old stages" if errors else ""),
            tuple(resumed), tuple(fresh), d.added, d.removed, d.rewired, pause, tuple(notes), errors=tuple(errors))
        self.swaps.append(result.as_dict())
        return result

    def _build_swapped(self, new: GraphPlan, d: Any, built: dict[str, Stage], resumed: list[str], fresh: list[str],
                       notes: list[str]) -> SwapResult | None:
        """Build the changed stages (resumed from their snapshots where they fit) and the added ones into
        ``built``; on a failure close what was built and return the rejection (the old graph runs on)."""
        sid = None
        try:
            for sid in d.changed:
                old = self.stages[sid]
                cls, params = new.stages[sid].cls, new.stages[sid].params
                snap = old.snapshot()
                if cls.can_resume(snap, params):
                    built[sid] = self.build_stage(sid, new, snap)
                    resumed.append(sid)
                else:
                    built[sid] = self.build_stage(sid, new, None)
                    fresh.append(sid)
                    notes.append(f"stage {sid!r}: state {snap.kind!r} v{snap.version} does not fit "
                                 f"{cls.__name__} ({cls.state_kind()!r} v{cls.state_version}): built fresh")
            for sid in d.added:
                built[sid] = self.build_stage(sid, new, None)
        except (RoadstreamError, Exception) as exc:
            for st in built.values():
                with contextlib.suppress(Exception):
                    st.close()
            msg = str(exc) if isinstance(exc, StageError) else f"{type(exc).__name__}: {exc}"
            return SwapResult.rejected(f"swap failed, old graph keeps running: {msg}", failed_stage=sid)
        return None

    def _commit_swap(self, new: GraphPlan, d: Any, built: dict[str, Stage], fresh: list[str]) -> list[str]:
        """Put the built stages in: a stage replaced fresh (and a removed one) flushes its old self downstream
        first; unchanged queues keep their contents; the old and removed stages are closed. A flush or close
        error does not undo the swap: it is recorded, logged and returned (``SwapResult.errors``)."""
        errors: list[str] = []
        replaced: list[tuple[str, Stage]] = []
        for sid in (*fresh, *d.removed):
            try:
                self._emit(sid, self.stages[sid].flush())
            except StageError as exc:
                errors.append(self._swap_error(sid, exc, "flush of the swapped-out stage failed"))
        for sid, st in built.items():
            if sid in self.stages:
                st.counters = self.stages[sid].counters
                replaced.append((sid, self.stages[sid]))
            self.stages[sid] = st
            self.restarts.setdefault(sid, 0)
        for sid in d.removed:
            replaced.append((sid, self.stages.pop(sid)))
            self._pending.pop(sid, None)
            self._done_sources.discard(sid)
        self.plan = new
        self.wire(new)
        if new.spec.on_stage_error == "restart":
            for sid in built:
                self._last_snap[sid] = self.stages[sid].snapshot()
        for sid, st in replaced:
            try:
                st.close()
            except Exception as exc:  # noqa: BLE001 - a plugin's close: recorded, the swap stands
                errors.append(self._swap_error(sid, exc, "close of the swapped-out stage failed"))
        return errors

    def _swap_error(self, sid: str, exc: Exception, action: str) -> str:
        self._record(sid, str(exc), f"swap: {action}")
        log.error("swap: stage %r: %s: %s", sid, action, exc)
        return f"stage {sid!r}: {action}: {exc}"

    def _service_control(self) -> None:
        while True:
            try:
                fn, fut = self._control.get_nowait()
            except queue.Empty:
                return
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(self))
            except BaseException as exc:  # reported to the caller, never kills the loop
                fut.set_exception(exc)

    # ---- failures ----------------------------------------------------------------------
    def policy(self, sid: str) -> str:
        """The failure policy of stage ``sid``: ``stop``, ``skip``, ``restart`` (fresh, from its params) or
        ``snapshot`` (the graph-level ``on_stage_error: restart``: from its last snapshot)."""
        p = self.plan.stages.get(sid)
        own = p.spec.on_error if p is not None else None
        if own:
            return own
        return "snapshot" if self.plan.spec.on_stage_error == "restart" else "stop"

    def _record(self, sid: str, exc: StageError | str, action: str, fatal: bool = False) -> None:
        self.errors_total += 1
        if fatal or len(self.errors) < MAX_ERRORS_KEPT:
            self.errors.append({"stage": sid, "message": str(exc), "action": action})

    def _fail(self, sid: str, exc: StageError, n_lost: int) -> None:
        self.lost[sid] = self.lost.get(sid, 0) + n_lost
        self.failures[sid] = self.failures.get(sid, 0) + 1
        spec = self.plan.spec
        policy = self.policy(sid)
        is_source = not self.in_edges.get(sid)
        if policy == "skip":
            if is_source:
                self._source_fails[sid] = self._source_fails.get(sid, 0) + 1
                if self._source_fails[sid] >= MAX_SOURCE_SKIPS:
                    exc = StageError(f"{exc} ({MAX_SOURCE_SKIPS} failed polls in a row)", sid)
                    self._record(sid, exc, "stopped the graph", True)
                    self._kill(sid, exc)
                    return
            self.skipped[sid] = self.skipped.get(sid, 0) + 1
            self._record(sid, exc, f"skipped the batch, {n_lost} samples lost")
            log.warning("%s; on_error skip: batch dropped (%d samples lost, %d batches skipped so far)",
                        exc, n_lost, self.skipped[sid])
            return
        if policy in ("restart", "snapshot") and self.restarts.get(sid, 0) < spec.max_restarts:
            old = self.stages[sid]
            with contextlib.suppress(Exception):
                old.close()
            # a source restarts where it was (a fresh one would emit its stream again from the start)
            snap = self._last_snap.get(sid) if policy == "snapshot" or is_source else None
            try:
                new = self.build_stage(sid, self.plan, snap)
            except RoadstreamError as exc2:
                self._record(sid, exc, "restart failed", True)
                self._kill(sid, StageError(f"{exc}; restart failed: {exc2}", sid))
                return
            new.counters = old.counters
            self.stages[sid] = new
            self.restarts[sid] = self.restarts.get(sid, 0) + 1
            how = "from last snapshot" if snap is not None else "fresh from its params"
            self._record(sid, exc, f"restarted {how} ({self.restarts[sid]}/{spec.max_restarts}), "
                                   f"{n_lost} samples lost")
            log.warning("%s; restarted %s (%d/%d), %d samples lost", exc, how, self.restarts[sid],
                        spec.max_restarts, n_lost)
            return
        self._record(sid, exc, "stopped the graph", True)
        self._kill(sid, exc)

    def _kill(self, sid: str, exc: StageError) -> None:
        log.error("%s; stopping the graph", exc)
        self._dead.add(sid)
        self._done_sources.add(sid)
        self._pending.pop(sid, None)
        for e in self.in_edges.get(sid, []):
            self.lost[sid] = self.lost.get(sid, 0) + e.clear()
        self.stop("error")

    # ---- the schedule ------------------------------------------------------------------
    def _emit(self, sid: str, out: Mapping[str, Batch]) -> None:
        for e in self.out_edges.get(sid, []):
            b = out.get(e.spec.src_port)
            if b is not None and len(b):
                self.edges[(e.dst, e.spec.port)].push(b)

    def _blocked(self, sid: str) -> bool:
        return any(e.blocks() for e in self.out_edges.get(sid, []))

    def _cut_duration(self, sid: str, out: dict[str, Batch]) -> dict[str, Batch]:
        if self._t_first is None:
            firsts = [int(b.t_ns[0]) for b in out.values() if len(b)]
            if firsts:
                self._t_first = min(firsts)
        if self._duration_ns is None or self._t_first is None:
            return out
        end = self._t_first + self._duration_ns
        cut: dict[str, Batch] = {}
        for port, b in out.items():
            if len(b) and int(b.t_ns[-1]) >= end:
                self._done_sources.add(sid)
                self._cut = True
                b = b.slice(0, int((b.t_ns < end).sum()))
            cut[port] = b
        return cut

    def _poll_source(self, sid: str) -> dict[str, Batch] | None:
        stage = self.stages[sid]
        try:
            out = stage.poll()
        except StageError as exc:
            self._fail(sid, exc, 0)
            return {}
        self._source_fails.pop(sid, None)
        if out is None:
            return None
        if self.policy(sid) in ("snapshot", "restart"):
            self._last_snap[sid] = stage.snapshot()
        return self._cut_duration(sid, out)

    def _release(self, sid: str, out: dict[str, Batch]) -> None:
        t_last = max(int(b.t_ns[-1]) for b in out.values() if len(b))
        self.clock.advance(t_last)
        self._t_last = t_last if self._t_last is None else max(self._t_last, t_last)
        self._emit(sid, out)

    def _tick_sources(self) -> bool:
        progressed = False
        for sid in self.sources:
            if sid in self._done_sources and sid not in self._pending:
                continue
            for _ in range(CATCHUP_LIMIT if self.clock.realtime else 1):
                out = self._pending.pop(sid, None)
                if out is None:
                    if sid in self._done_sources or self._blocked(sid):
                        break
                    out = self._poll_source(sid)
                    if out is None:
                        self._done_sources.add(sid)
                        break
                    if not any(len(b) for b in out.values()):
                        break
                elif self._blocked(sid):
                    self._pending[sid] = out
                    break
                t_last = max(int(b.t_ns[-1]) for b in out.values() if len(b))
                if self._stop_reason is None and not self.clock.due(t_last):
                    self._pending[sid] = out
                    break
                self._release(sid, out)
                progressed = True
        return progressed

    def _tick_stages(self) -> bool:
        progressed = False
        restart_mode = self.plan.spec.on_stage_error == "restart"
        join = CATCHUP_LIMIT if self.clock.realtime else 1  # realtime: a backlog is taken whole
        for sid in self.plan.order:
            ins = self.in_edges.get(sid)
            if not ins or sid in self._dead or self._blocked(sid):
                continue
            inputs = {e.spec.port: e.pop_joined(join) for e in ins if e.queue}
            if not inputs:
                continue
            stage = self.stages[sid]
            try:
                out = stage.process(inputs)
            except StageError as exc:
                self._fail(sid, exc, sum(len(b) for b in inputs.values()))
                progressed = True
                continue
            if restart_mode:
                self._last_snap[sid] = stage.snapshot()
            self._emit(sid, out)
            progressed = True
        return progressed

    def _queues_empty(self) -> bool:
        return not any(e.queue for e in self.edges.values())

    def _sources_done(self) -> bool:
        return all(s in self._done_sources for s in self.sources) and not self._pending

    def _drain(self) -> None:
        while not self._queues_empty():
            self._service_control()
            if not self._tick_stages():
                break

    def run(self, duration_s: float | None = None) -> RunSummary:
        """Run until end of stream, ``duration_s`` of stream time, ``stop()`` or a fatal stage error."""
        self.open()
        self.running = True
        self.thread = threading.current_thread()
        self._duration_ns = None if duration_s is None else int(round(duration_s * 1e9))
        self._wall0 = self._last_status = time.monotonic()
        try:
            while True:
                self._service_control()
                if self._stop_reason is not None:
                    self._done_sources.update(self.sources)
                progressed = self._tick_sources()
                progressed = self._tick_stages() or progressed
                self._status_tick()
                if self._sources_done() and self._queues_empty():
                    break
                if not progressed:
                    self._idle_wait()
            self._finish()
        finally:
            self._service_control()
            self._close_all()
            self.running = False
            self._finished = True
            self._fail_pending_control()
            self._status_tick(final=True)
        return self.summary()

    def _idle_wait(self) -> None:
        self._wake.clear()
        if self._pending and self.clock.realtime:
            t_next = min(max(int(b.t_ns[-1]) for b in out.values() if len(b)) for out in self._pending.values())
            self.clock.wait_until(t_next, self._wake, MAX_IDLE_WAIT_S)
        else:
            self._wake.wait(0.001)

    def _finish(self) -> None:
        """End of stream: flush each stage in topological order, draining after each flush."""
        self._drain()
        for sid in list(self.plan.order):
            if sid in self._dead:
                continue
            try:
                out = self.stages[sid].flush()
            except StageError as exc:
                self._record(sid, exc, "flush failed")
                log.error("%s", exc)
                continue
            self._emit(sid, out)
            self._drain()

    def _close_all(self) -> None:
        for sid in self.plan.order:
            st = self.stages.get(sid)
            if st is None:
                continue
            try:
                st.close()
            except StageError as exc:
                self._record(sid, exc, "close failed")
                log.error("%s", exc)

    def _fail_pending_control(self) -> None:
        while True:
            try:
                _fn, fut = self._control.get_nowait()
            except queue.Empty:
                return
            if fut.set_running_or_notify_cancel():
                fut.set_exception(RoadstreamError("the runtime stopped before the request was served"))

    # ---- status ------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Counters per stage, queue depths and drops: what the status line and the Zenoh status show."""
        stages: dict[str, dict[str, Any]] = {}
        drops_total = 0
        for sid in self.plan.order:
            st = self.stages.get(sid)
            c = st.counters.as_dict() if st is not None else {}
            ins = self.in_edges.get(sid, [])
            drops = sum(e.dropped_samples for e in ins)
            drops_total += drops
            stages[sid] = {"plugin": self.plan.stages[sid].spec.plugin, "role": self.plan.stages[sid].role, **c,
                           "queue_depth": sum(len(e.queue) for e in ins),
                           "drops": drops, "lost": self.lost.get(sid, 0), "restarts": self.restarts.get(sid, 0),
                           "failures": self.failures.get(sid, 0), "skipped_batches": self.skipped.get(sid, 0),
                           "on_error": self.policy(sid) if sid in self.plan.stages else "stop"}
        t_first = self._t_first or 0
        return {
            "vehicle": self.plan.spec.vehicle_id,
            "state": "running" if self.running else ("done" if self._finished else "ready"),
            "clock": "realtime" if self.clock.realtime else "fast",
            "stream_time_s": ((self._t_last or t_first) - t_first) / 1e9,
            "wall_s": time.monotonic() - self._wall0 if self._wall0 else 0.0,
            "drops": drops_total,
            "lost": sum(self.lost.values()),
            "errors": self.errors_total,
            "swaps": len(self.swaps),
            "stages": stages,
        }

    def status_line(self, status: dict[str, Any] | None = None) -> str:
        s = status or self.status()
        parts = [f"{s['vehicle']} t={s['stream_time_s']:.1f}s"]
        for sid, c in s["stages"].items():
            parts.append(f"{sid} {c.get('samples_out', 0) if c['role'] == 'source' else c.get('samples_in', 0)}"
                         + (f" q{c['queue_depth']}" if c["queue_depth"] else "")
                         + (f" drop{c['drops']}" if c["drops"] else ""))
        return " | ".join(parts)

    def _status_tick(self, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - self._last_status < self.status_interval_s:
            return
        self._last_status = now
        if not self.status_listeners and self.status_stream is None:
            return
        s = self.status()
        if self.status_stream is not None:
            with contextlib.suppress(Exception):
                self.status_stream.write("\r" + self.status_line(s)[:200] + ("\n" if final else ""))
                self.status_stream.flush()
        for fn in list(self.status_listeners):
            try:
                fn(s)
            except Exception as exc:  # a status consumer never stops the stream
                log.warning("status listener failed: %s", exc)

    def summary(self) -> RunSummary:
        s = self.status()
        reason = self._stop_reason or ("duration" if self._cut else "end_of_stream")
        fatal = any(e["action"] in ("stopped the graph", "restart failed") for e in self.errors)
        return RunSummary(reason=reason, wall_s=s["wall_s"], stream_s=s["stream_time_s"],
                          stages={k: dict(v) for k, v in s["stages"].items()}, drops=s["drops"],
                          errors=list(self.errors), swaps=list(self.swaps), ok=not fatal)
