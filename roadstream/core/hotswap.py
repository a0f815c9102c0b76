"""Hot swap: replace stages of a running graph at a batch boundary, keeping their state.

The contract (bytewax's ``resume_state``)::

    new = NewCls(new_params, resume_state=old.snapshot())   # when NewCls.can_resume(snapshot)
    new = NewCls(new_params)                                 # otherwise: fresh, and the result says so

A swap, given a validated new :class:`~roadstream.core.graph.GraphPlan`:

1. *diff* -- a stage is **changed** when its plugin class or its params differ, **added**
   or **removed** when its id appears or disappears, **rewired** when only its inputs
   differ. Graph-level settings (vehicle, clock, batch sizes, zenoh) cannot change
   while running: such a graph is refused.
2. *build* (at the boundary, in the runtime's thread) -- each changed stage is built from
   the old one's snapshot when compatible, fresh otherwise; added stages fresh. If one
   fails, every stage built so far is closed and the old graph keeps running (rollback).
3. *commit* -- a stage replaced fresh first flushes its old self downstream (its buffered
   samples are not lost); queues whose endpoints did not change are kept with their
   contents, so no sample is lost or duplicated; old and removed stages are closed.

The time from 2 to the end of 3 is the stream's pause, reported in ``SwapResult.pause_s``.

Swaps come from ``roadstream run --watch`` (:class:`GraphWatcher`, polling the mtimes of
the graph file and its local plugin files) or over Zenoh (:class:`ControlServer`, a
queryable at ``roadstream/@v1/vehicle/<id>/control``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from .errors import RoadstreamError, StageError
from .graph import GraphPlan, GraphSpec, compile_graph, load_graph
from .stage import Stage

if TYPE_CHECKING:
    from .runtime import Runtime

__all__ = ["SwapResult", "diff_plans", "swap_at_boundary", "GraphWatcher", "ControlServer", "control_key"]

log = logging.getLogger("roadstream.hotswap")


def control_key(vehicle_id: str) -> str:
    return f"roadstream/@v1/vehicle/{vehicle_id}/control"


@dataclass(frozen=True)
class SwapResult:
    """The outcome of one swap request; ``ok=False`` means the old graph is still running unchanged."""

    ok: bool
    message: str
    resumed: tuple[str, ...] = ()
    fresh: tuple[str, ...] = ()
    added: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
    rewired: tuple[str, ...] = ()
    pause_s: float = 0.0
    notes: tuple[str, ...] = field(default=())

    @classmethod
    def rejected(cls, message: str) -> "SwapResult":
        return cls(False, message)

    def as_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "message": self.message, "resumed": list(self.resumed), "fresh": list(self.fresh),
                "added": list(self.added), "removed": list(self.removed), "rewired": list(self.rewired),
                "pause_ms": round(self.pause_s * 1000, 3), "notes": list(self.notes)}


@dataclass(frozen=True)
class PlanDiff:
    changed: tuple[str, ...]
    added: tuple[str, ...]
    removed: tuple[str, ...]
    rewired: tuple[str, ...]

    @property
    def empty(self) -> bool:
        return not (self.changed or self.added or self.removed or self.rewired)


def diff_plans(old: GraphPlan, new: GraphPlan) -> PlanDiff:
    """Which stages a swap from ``old`` to ``new`` touches."""
    if old.spec.settings_key() != new.spec.settings_key():
        raise RoadstreamError("graph-level settings (vehicle, clock, batch, zenoh) changed: restart the run "
                              "to apply them")
    changed, added, rewired = [], [], []
    for sid in new.order:
        n = new.stages[sid]
        o = old.stages.get(sid)
        if o is None:
            added.append(sid)
        elif o.cls is not n.cls or o.params != n.params:
            changed.append(sid)
        elif o.spec.inputs != n.spec.inputs:
            rewired.append(sid)
    removed = [sid for sid in old.order if sid not in new.stages]
    return PlanDiff(tuple(changed), tuple(added), tuple(removed), tuple(rewired))


def swap_at_boundary(rt: "Runtime", new: GraphPlan) -> SwapResult:
    """Apply ``new`` to the running ``rt``. Called by the runtime between two ticks (its own thread)."""
    t0 = time.perf_counter()
    try:
        d = diff_plans(rt.plan, new)
    except RoadstreamError as exc:
        return SwapResult.rejected(f"swap refused, old graph keeps running: {exc}")
    if d.empty:
        return SwapResult(True, "no change")

    built: dict[str, Stage] = {}
    resumed, fresh, notes = [], [], []
    try:
        for sid in d.changed:
            old = rt.stages[sid]
            cls, params = new.stages[sid].cls, new.stages[sid].params
            snap = old.snapshot()
            if cls.can_resume(snap, params):
                built[sid] = rt.build_stage(sid, new, snap)
                resumed.append(sid)
            else:
                built[sid] = rt.build_stage(sid, new, None)
                fresh.append(sid)
                notes.append(f"stage {sid!r}: state {snap.kind!r} v{snap.version} does not fit "
                             f"{cls.__name__} ({cls.state_kind()!r} v{cls.state_version}): built fresh")
        for sid in d.added:
            built[sid] = rt.build_stage(sid, new, None)
    except (RoadstreamError, Exception) as exc:
        for st in built.values():
            with contextlib.suppress(Exception):
                st.close()
        msg = str(exc) if isinstance(exc, StageError) else f"{type(exc).__name__}: {exc}"
        return SwapResult.rejected(f"swap failed, old graph keeps running: {msg}")

    # commit: from here on nothing may fail half-way
    replaced: list[Stage] = []
    for sid in fresh:
        with contextlib.suppress(StageError):
            rt._emit(sid, rt.stages[sid].flush())
    for sid in d.removed:
        with contextlib.suppress(StageError):
            rt._emit(sid, rt.stages[sid].flush())
    for sid, st in built.items():
        if sid in rt.stages:
            st.counters = rt.stages[sid].counters
            replaced.append(rt.stages[sid])
        rt.stages[sid] = st
        rt.restarts.setdefault(sid, 0)
    for sid in d.removed:
        replaced.append(rt.stages.pop(sid))
        rt._pending.pop(sid, None)
        rt._done_sources.discard(sid)
    rt.plan = new
    rt.wire(new)
    if new.spec.on_stage_error == "restart":
        for sid in built:
            rt._last_snap[sid] = rt.stages[sid].snapshot()
    for st in replaced:
        with contextlib.suppress(Exception):
            st.close()
    pause = time.perf_counter() - t0
    result = SwapResult(
        True,
        f"swapped: {len(resumed)} resumed, {len(fresh)} fresh, {len(d.added)} added, {len(d.removed)} removed, "
        f"{len(d.rewired)} rewired; pause {pause * 1000:.2f} ms",
        tuple(resumed), tuple(fresh), d.added, d.removed, d.rewired, pause, tuple(notes))
    rt.swaps.append(result.as_dict())
    return result


class GraphWatcher:
    """Polls the graph file and its local plugin files; on a change, validates and requests a swap.

    ``load`` rebuilds the spec the run started from (same ``--fast``, ``--vehicle-id`` and
    overrides); ``report`` gets one line per event (default: the logger).
    """

    def __init__(self, runtime: "Runtime", path: str | Path, load: Callable[[], GraphSpec] | None = None,
                 interval_s: float = 0.5, report: Callable[[str], None] | None = None,
                 settle_s: float = 0.05) -> None:
        self.runtime = runtime
        self.settle_s = settle_s
        self.path = Path(path).resolve()
        self.load = load or (lambda: load_graph(self.path))
        self.interval_s = interval_s
        self.report = report or log.info
        self.results: list[SwapResult] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stamps = self._read_stamps()

    def _watched(self) -> list[Path]:
        return [self.path, *self.runtime.plan.local_files()]

    def _read_stamps(self) -> dict[Path, tuple[int, int] | None]:
        stamps: dict[Path, tuple[int, int] | None] = {}
        for p in self._watched():
            try:
                st = p.stat()
                stamps[p] = (st.st_mtime_ns, st.st_size)
            except OSError:
                stamps[p] = None
        return stamps

    def check(self) -> SwapResult | None:
        """One poll: None when nothing changed, else the swap's result (also reported)."""
        stamps = self._read_stamps()
        if stamps == self._stamps:
            return None
        # editors write in several steps: wait until the files stop changing
        for _ in range(20):
            time.sleep(self.settle_s)
            again = self._read_stamps()
            if again == stamps:
                break
            stamps = again
        self._stamps = stamps
        try:
            plan = compile_graph(self.load())
        except RoadstreamError as exc:
            result = SwapResult.rejected(f"graph change rejected, old graph keeps running: {exc}")
        else:
            try:
                result = self.runtime.request_swap(plan).result(timeout=30)
            except Exception as exc:
                result = SwapResult.rejected(f"swap not applied: {exc}")
        self._stamps = self._read_stamps()  # local files may have been added by the new graph
        self.results.append(result)
        self.report(("hot swap: " if result.ok else "hot swap FAILED: ") + result.message
                    + "".join(f"\n  {n}" for n in result.notes))
        return result

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.check()
            except Exception as exc:  # the watcher must never take the stream down
                self.report(f"hot swap watcher error: {type(exc).__name__}: {exc}")

    def start(self) -> "GraphWatcher":
        self._thread = threading.Thread(target=self._loop, name="roadstream-watch", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


class ControlServer:
    """Zenoh queryable at ``roadstream/@v1/vehicle/<id>/control`` that applies swaps.

    Query payload (JSON, UTF-8), one of::

        {"graph": "<the whole new graph YAML>"}      # relative paths resolve as in the running graph
        {"stage": "filter", "params": {"alpha": 0.2}}  # patch one stage's params (merged)
        {"status": true}                               # the runtime status, no change

    Reply payload: ``SwapResult.as_dict()`` as JSON (or ``{"ok": true, "status": {...}}``);
    a malformed request gets ``{"ok": false, "message": ...}``.
    """

    def __init__(self, runtime: "Runtime", session: Any, key: str | None = None,
                 spec_from_text: Callable[[str], GraphSpec] | None = None, timeout_s: float = 10.0) -> None:
        self.runtime = runtime
        self.session = session
        self.key = key or control_key(runtime.plan.spec.vehicle_id)
        self.timeout_s = timeout_s
        self._spec_from_text = spec_from_text
        self._queryable: Any = None

    def _text_to_spec(self, text: str) -> GraphSpec:
        if self._spec_from_text is not None:
            return self._spec_from_text(text)
        cur = self.runtime.plan.spec
        path = cur.path or (cur.base_dir / "control.yaml")
        return load_graph(path, text=text)

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        """Serve one decoded request (also usable without Zenoh)."""
        if request.get("status"):
            return {"ok": True, "status": self.runtime.status()}
        try:
            if "graph" in request:
                spec = self._text_to_spec(str(request["graph"]))
            elif "stage" in request:
                cur = self.runtime.plan.spec
                sid = str(request["stage"])
                patch = request.get("params") or {}
                if not isinstance(patch, dict):
                    return {"ok": False, "message": "'params' must be a mapping"}
                try:
                    st = cur.stage(sid)
                except KeyError:
                    return {"ok": False, "message": f"unknown stage {sid!r}; stages: {[s.id for s in cur.stages]}"}
                new_stage = replace(st, params={**st.params, **patch})
                spec = replace(cur, stages=tuple(new_stage if s.id == sid else s for s in cur.stages))
            else:
                return {"ok": False, "message": "request needs 'graph', 'stage'+'params' or 'status'"}
        except RoadstreamError as exc:
            return SwapResult.rejected(f"new graph rejected, old graph keeps running: {exc}").as_dict()
        try:
            result = self.runtime.request_swap(spec).result(timeout=self.timeout_s)
        except Exception as exc:
            return {"ok": False, "message": f"swap not applied: {exc}"}
        return result.as_dict()

    def _on_query(self, query: Any) -> None:
        try:
            payload = query.payload.to_string() if query.payload is not None else ""
            request = json.loads(payload) if payload else {}
            if not isinstance(request, dict):
                raise ValueError("the request must be a JSON object")
            reply = self.handle(request)
        except Exception as exc:
            reply = {"ok": False, "message": f"bad control request: {type(exc).__name__}: {exc}"}
        try:
            query.reply(self.key, json.dumps(reply, default=str))
        except Exception as exc:
            log.warning("control reply failed: %s", exc)

    def start(self) -> "ControlServer":
        self._queryable = self.session.declare_queryable(self.key, self._on_query)
        return self

    def stop(self) -> None:
        if self._queryable is not None:
            with contextlib.suppress(Exception):
                self._queryable.undeclare()
            self._queryable = None
