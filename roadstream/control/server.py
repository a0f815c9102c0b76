"""The control queryable: hot swaps and status over Zenoh, for authenticated, authorised peers only.

The queryable at ``roadstream/@v1/vehicle/<id>/control`` is an entry point for other machines,
so (docs/SECURITY.md) it is off unless the graph asks for it, refuses to start on a session
without mutual TLS and access control, and checks every request against a
:class:`ControlPolicy`: size and rate limits, no local-file or ``module:Class`` plugins ever, no
file path outside the allowed directories, whole-graph replacement only when allowed, and
replies that never carry what a stage read from a file (a failed build is reported by stage id
only; the details go to the log). A request that passes becomes
:meth:`Runtime.request_swap <roadstream.core.runtime.Runtime.request_swap>`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import queue
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

from roadstream.core.errors import ConfigError, RoadstreamError
from roadstream.core.graph import GraphPlan, GraphSpec, compile_graph, load_graph
from roadstream.core.registry import PluginPolicy, local_file_of, plugin_kind
from roadstream.core.swap import SwapResult

if TYPE_CHECKING:
    from roadstream.core.runtime import Runtime

__all__ = ["ControlPolicy", "ControlServer", "control_key"]

log = logging.getLogger("roadstream.control")


def control_key(vehicle_id: str) -> str:
    return f"roadstream/@v1/vehicle/{vehicle_id}/control"


@dataclass(frozen=True)
class ControlPolicy:
    """What the control queryable accepts (``roadstream run`` options in brackets).

    * ``allowed_dirs`` [``--control-dir DIR``]: a file path in a changed or added stage's params must
      lie inside one of these (after resolving links); none: no path may change over control;
    * ``allow_graph`` [``--control-allow-graph``]: whole-graph replacement (may remove stages);
      off: only ``{"stage", "params"}`` patches and ``{"status"}``;
    * ``max_request_bytes`` / ``max_reply_bytes``: larger requests are refused unread, larger
      replies are replaced by an error;
    * ``rate_per_s`` / ``burst``: a token bucket over all requests (Zenoh queries carry no
      authenticated sender, so the bucket is shared; the ACL says who may send at all);
    * ``require_auth``: refuse to start unless the session has mTLS and access control
      (``zenoh_session.security_problems``); only tests turn it off.
    """

    allowed_dirs: tuple[Path, ...] = ()
    allow_graph: bool = False
    max_request_bytes: int = 64 * 1024
    max_reply_bytes: int = 256 * 1024
    rate_per_s: float = 2.0
    burst: int = 5
    require_auth: bool = True


_PATH_NAMES = ("path", "file", "dir")


def _path_params(params: Any, base_dir: Path) -> Iterator[tuple[str, Path]]:
    """Every file path in a stage's params: ``Path`` values, and strings in fields named ``*path``, ``*file`` or
    ``*dir``."""
    def walk(where: str, value: Any, named: bool) -> Iterator[tuple[str, Path]]:
        if isinstance(value, Path):
            yield where, value
        elif isinstance(value, str) and named and value:
            p = Path(value).expanduser()
            yield where, p if p.is_absolute() else base_dir / p
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                yield from walk(f"{where}[{i}]", v, named)
        elif isinstance(value, dict):
            for k, v in value.items():
                yield from walk(f"{where}.{k}", v, named or str(k).lower().endswith(_PATH_NAMES))
    if dataclasses.is_dataclass(params):
        for f in dataclasses.fields(params):
            yield from walk(f.name, getattr(params, f.name), f.name.lower().endswith(_PATH_NAMES))


def _inside(path: Path, dirs: tuple[Path, ...]) -> bool:
    real = path.resolve()
    return any(real.is_relative_to(d.resolve()) for d in dirs)


class ControlServer:
    """Zenoh queryable at ``roadstream/@v1/vehicle/<id>/control`` that applies swaps.

    Query payload (JSON, UTF-8), one of::

        {"graph": "<the whole new graph YAML>"}      # only with ControlPolicy.allow_graph
        {"stage": "filter", "params": {"alpha": 0.2}}  # patch one stage's params (merged)
        {"status": true}                               # the runtime status, no change

    Reply payload: ``SwapResult.as_dict()`` as JSON (or ``{"ok": true, "status": {...}, "control": {...}}``);
    a malformed or refused request gets ``{"ok": false, "message": ...}``. ``counters`` (also in the
    status reply and the published status) count accepted and refused requests by reason.

    Requests are served one at a time by a worker thread, not in Zenoh's callback; while one is
    being served, at most ``queue_max`` more wait, the rest are refused as busy.
    """

    def __init__(self, runtime: "Runtime", session: Any, key: str | None = None,
                 spec_from_text: Callable[[str], GraphSpec] | None = None, timeout_s: float = 10.0, *,
                 settings: Any = None, policy: ControlPolicy | None = None, queue_max: int = 4) -> None:
        from roadstream.io.zenoh_session import RateLimiter

        self.runtime = runtime
        self.session = session
        self.key = key or control_key(runtime.plan.spec.vehicle_id)
        self.timeout_s = timeout_s
        self.settings = settings
        self.policy = policy or ControlPolicy()
        self._spec_from_text = spec_from_text
        self._queryable: Any = None
        self._limiter = RateLimiter(self.policy.rate_per_s, self.policy.burst, max_keys=1)
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {"accepted": 0, "refused_size": 0, "refused_rate": 0, "refused_busy": 0,
                                         "refused_policy": 0, "rejected": 0, "failed": 0, "malformed": 0}
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max(1, queue_max))
        self._worker: threading.Thread | None = None

    def _count(self, what: str) -> None:
        with self._lock:
            self.counters[what] = self.counters.get(what, 0) + 1

    def stats(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counters)

    def _text_to_spec(self, text: str) -> GraphSpec:
        if self._spec_from_text is not None:
            return self._spec_from_text(text)
        cur = self.runtime.plan.spec
        path = cur.path or (cur.base_dir / "control.yaml")
        return load_graph(path, text=text, max_bytes=self.policy.max_request_bytes)

    def _refuse(self, what: str, message: str) -> dict[str, Any]:
        self._count(what)
        return {"ok": False, "message": message}

    def _plan_for(self, spec: GraphSpec) -> GraphPlan:
        """Compile a requested spec: never a local-file/module plugin, except the running graph's own (not reloaded)."""
        running = self.runtime.plan
        if spec.settings_key() != running.spec.settings_key():  # before compile: no file-existence oracle
            raise ConfigError("graph-level settings (vehicle, clock, batch, zenoh) cannot change over control")
        preloaded = {}
        for p in running.stages.values():
            if plugin_kind(p.spec.plugin, running.spec.base_dir) in ("local", "module"):
                preloaded[p.spec.plugin] = p.cls
        for s in spec.stages:
            old = running.stages.get(s.id)
            if s.plugin in preloaded and (old is None or old.spec.plugin != s.plugin):
                raise ConfigError(f"stage {s.id!r}: plugin {s.plugin!r}: local-file and 'module:Class' plugins "
                                  "cannot be added or moved over control")
        spec = replace(spec, plugin_policy=PluginPolicy())  # whatever the run allows: not over the network
        plan = compile_graph(spec, preloaded=preloaded)
        for sid, p in plan.stages.items():
            if p.local_file is not None and local_file_of(p.spec.plugin, running.spec.base_dir) != p.local_file:
                raise ConfigError(f"stage {sid!r}: local plugin file {p.spec.plugin!r} cannot change over control")
        return plan

    def _check_paths(self, plan: GraphPlan) -> None:
        """Paths in changed or added stages must stay inside the allowed directories."""
        running = self.runtime.plan
        for sid, p in plan.stages.items():
            old = running.stages.get(sid)
            old_paths = dict(_path_params(old.params, running.spec.base_dir)) if old is not None else {}
            for where, path in _path_params(p.params, plan.spec.base_dir):
                if old_paths.get(where) is not None and old_paths[where].resolve() == path.resolve():
                    continue
                if not self.policy.allowed_dirs:
                    raise ConfigError(f"stage {sid!r}: param {where!r}: file paths cannot change over control "
                                      "(no --control-dir)")
                if not _inside(path, self.policy.allowed_dirs):
                    raise ConfigError(f"stage {sid!r}: param {where!r}: path is outside the allowed "
                                      f"directories {[str(d) for d in self.policy.allowed_dirs]}")

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        """Serve one decoded request (also usable without Zenoh)."""
        if request.get("status"):
            self._count("accepted")
            return {"ok": True, "status": self.runtime.status(), "control": self.stats()}
        try:
            if "graph" in request:
                if not self.policy.allow_graph:
                    return self._refuse("refused_policy", "whole-graph replacement over control is off "
                                        "(roadstream run --control-allow-graph); patch one stage's params instead")
                if not isinstance(request["graph"], str):
                    return self._refuse("malformed", "'graph' must be the graph's YAML text")
                spec = self._text_to_spec(request["graph"])
            elif "stage" in request:
                cur = self.runtime.plan.spec
                sid = str(request["stage"])
                patch = request.get("params") or {}
                if not isinstance(patch, dict):
                    return self._refuse("malformed", "'params' must be a mapping")
                try:
                    st = cur.stage(sid)
                except KeyError:
                    return self._refuse("rejected", f"unknown stage {sid!r}; stages: {[s.id for s in cur.stages]}")
                new_stage = replace(st, params={**st.params, **patch})
                spec = replace(cur, stages=tuple(new_stage if s.id == sid else s for s in cur.stages))
            else:
                return self._refuse("malformed", "request needs 'graph', 'stage'+'params' or 'status'")
            plan = self._plan_for(spec)
            self._check_paths(plan)
        except RoadstreamError as exc:
            self._count("rejected")
            return SwapResult.rejected(f"new graph rejected, old graph keeps running: {exc}").as_dict()
        try:
            result = self.runtime.request_swap(plan).result(timeout=self.timeout_s)
        except Exception as exc:
            self._count("failed")
            return {"ok": False, "message": f"swap not applied: {type(exc).__name__}"}
        reply = result.as_dict()
        if result.ok:
            self._count("accepted")
        else:
            self._count("failed")
            log.warning("control: %s", result.message)  # the full message (it may quote a file) stays local
            if result.failed_stage is not None:
                reply["message"] = (f"swap failed, old graph keeps running: stage {result.failed_stage!r} failed "
                                    "to build (details in the vehicle's log)")
        return reply

    def _serve(self, payload: bytes) -> dict[str, Any]:
        try:
            request = json.loads(payload.decode("utf-8")) if payload else {}
        except (ValueError, RecursionError) as exc:
            return self._refuse("malformed", f"bad control request: not UTF-8 JSON ({type(exc).__name__})")
        if not isinstance(request, dict):
            return self._refuse("malformed", "bad control request: the request must be a JSON object")
        try:
            return self.handle(request)
        except Exception as exc:  # a bug: say what kind, keep the rest local
            log.warning("control request failed", exc_info=True)
            return self._refuse("failed", f"control request failed: {type(exc).__name__}")

    def _reply(self, query: Any, reply: dict[str, Any]) -> None:
        text = json.dumps(reply, default=str)
        if len(text.encode()) > self.policy.max_reply_bytes:
            text = json.dumps({"ok": reply.get("ok", False), "message": f"reply larger than "
                               f"{self.policy.max_reply_bytes} bytes, not sent"})
        try:
            query.reply(self.key, text)
        except Exception as exc:
            log.warning("control reply failed: %s", exc)
        with contextlib.suppress(Exception):
            query.drop()

    def _on_query(self, query: Any) -> None:
        """Zenoh's callback: size and rate checks only; the request waits for the worker."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
        except Exception:  # noqa: BLE001
            payload = b""
        if len(payload) > self.policy.max_request_bytes:
            self._reply(query, self._refuse("refused_size", f"request larger than "
                                            f"{self.policy.max_request_bytes} bytes"))
            return
        if not self._limiter.allow("control"):
            self._reply(query, self._refuse("refused_rate", "too many control requests: rate limited"))
            return
        try:
            self._queue.put_nowait((query, payload))
        except queue.Full:
            self._reply(query, self._refuse("refused_busy", "control is busy: try again"))

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            query, payload = item
            self._reply(query, self._serve(payload))

    def start(self) -> "ControlServer":
        if self.policy.require_auth:
            from roadstream.io.zenoh_session import security_problems

            problems = security_problems(self.settings)
            if problems:
                raise ConfigError("zenoh.control needs a session that admits only authenticated, authorised "
                                  "peers (mutual TLS + access control): " + "; ".join(problems)
                                  + " (docs/SECURITY.md; or set zenoh.control: false)")
        self._worker = threading.Thread(target=self._work, name="roadstream-control", daemon=True)
        self._worker.start()
        self._queryable = self.session.declare_queryable(self.key, self._on_query)
        return self

    def stop(self) -> None:
        if self._queryable is not None:
            with contextlib.suppress(Exception):
                self._queryable.undeclare()
            self._queryable = None
        if self._worker is not None:
            with contextlib.suppress(queue.Full):
                self._queue.put(None, timeout=self.timeout_s)
            self._worker.join(timeout=self.timeout_s + 1)
            self._worker = None
