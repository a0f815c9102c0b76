"""Hot swap: replace stages of a running graph at a batch boundary, keeping their state.

The contract (bytewax's ``resume_state``)::

    new = NewCls(new_params, resume_state=old.snapshot())   # when NewCls.can_resume(snapshot)
    new = NewCls(new_params)                                 # otherwise: fresh, and the result says so

A swap, given a validated new :class:`~roadstream.core.graph.GraphPlan`:

1. *diff* (:func:`diff_plans`, here) -- a stage is **changed** when its plugin class or its params
   differ, **added** or **removed** when its id appears or disappears, **rewired** when only its
   inputs differ. Graph-level settings (vehicle, clock, batch sizes, zenoh) cannot change while
   running: such a graph is refused.
2. *build* (:meth:`Runtime.apply_swap <roadstream.core.runtime.Runtime.apply_swap>`, at the boundary,
   in the runtime's thread) -- each changed stage is built from the old one's snapshot when
   compatible, fresh otherwise; added stages fresh. If one fails, every stage built so far is
   closed and the old graph keeps running (rollback).
3. *commit* -- a stage replaced fresh first flushes its old self downstream (its buffered
   samples are not lost); queues whose endpoints did not change are kept with their
   contents, so no sample is lost or duplicated; old and removed stages are closed. A flush or
   close error of an old stage does not undo the swap (the new stages are in): it is recorded in
   the runtime's errors (status, summary), logged, and listed in ``SwapResult.errors``.

The time from 2 to the end of 3 is the stream's pause, reported in ``SwapResult.pause_s``.
Swaps are requested with :meth:`Runtime.request_swap <roadstream.core.runtime.Runtime.request_swap>`:
by ``roadstream run --watch`` (:class:`roadstream.control.watcher.GraphWatcher`) or over Zenoh
(:class:`roadstream.control.server.ControlServer`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .errors import RoadstreamError
from .graph import GraphPlan

__all__ = ["PlanDiff", "SwapResult", "diff_plans"]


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
    failed_stage: str | None = None  # the stage whose build failed (a rejected swap)
    errors: tuple[str, ...] = ()  # flush/close errors of the swapped-out stages (the swap still completed)

    @classmethod
    def rejected(cls, message: str, failed_stage: str | None = None) -> "SwapResult":
        return cls(False, message, failed_stage=failed_stage)

    def as_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "message": self.message, "resumed": list(self.resumed), "fresh": list(self.fresh),
                "added": list(self.added), "removed": list(self.removed), "rewired": list(self.rewired),
                "pause_ms": round(self.pause_s * 1000, 3), "notes": list(self.notes),
                "errors": list(self.errors)}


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
