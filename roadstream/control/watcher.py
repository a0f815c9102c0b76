"""``roadstream run --watch``: poll the graph file and its local plugin files, swap on a change.

A change is validated first (a bad edit is reported and the old graph keeps running), then handed
to :meth:`Runtime.request_swap <roadstream.core.runtime.Runtime.request_swap>`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from roadstream.core.errors import RoadstreamError
from roadstream.core.graph import GraphSpec, compile_graph, load_graph
from roadstream.core.swap import SwapResult

if TYPE_CHECKING:
    from roadstream.core.runtime import Runtime

__all__ = ["GraphWatcher"]

log = logging.getLogger("roadstream.watch")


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
        trusted = runtime.plan.spec.plugin_policy  # reload with the trust the run started with
        self.load = load or (lambda: replace(load_graph(self.path), plugin_policy=trusted))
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
