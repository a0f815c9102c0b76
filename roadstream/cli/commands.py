"""The functions behind the CLI (``roadstream run | graph | plugins | replay``).

Each returns an exit code and prints errors as one line on stderr, never a traceback:

* ``0`` success;
* ``2`` bad input: the graph file is invalid, a plugin or file is missing, a param is wrong
  (:class:`~roadstream.core.errors.ConfigError`) -- nothing was opened;
* ``1`` internal failure: a stage failed while running, a session would not open, a bug.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import IO, Any, Iterable, Mapping

from roadstream.core.errors import ConfigError, RoadstreamError
from roadstream.core.graph import GraphSpec, compile_graph, draw_graph, load_graph
from roadstream.core.params import param_table
from roadstream.core.registry import list_plugins

from .exit_codes import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK

__all__ = ["EXIT_OK", "EXIT_FAILURE", "EXIT_BAD_INPUT", "cmd_run", "cmd_graph", "cmd_plugins", "cmd_replay"]


log = logging.getLogger("roadstream")


def _err(message: str, stream: IO[str] | None = None) -> None:
    print(f"roadstream: error: {message}", file=stream or sys.stderr)


def _exit_code(exc: BaseException) -> int:
    return EXIT_BAD_INPUT if isinstance(exc, ConfigError) else EXIT_FAILURE


def _secure_spec(spec: GraphSpec, security: Mapping[str, Any] | None, allow_insecure: bool) -> GraphSpec:
    """The spec with the CLI's Zenoh security options; refuses plaintext off loopback unless allowed."""
    from roadstream.io.zenoh_session import check_network_exposure, with_security

    if security:
        if spec.zenoh is None:
            raise ConfigError(f"{spec.name}: Zenoh security options given, but the graph has no 'zenoh' section")
        spec = replace(spec, zenoh=with_security(spec.zenoh, dict(security)))
    if spec.zenoh is not None:
        check_network_exposure(spec.zenoh, allow_insecure)
    return spec


def _compile_checked(spec: GraphSpec, control_policy: Any) -> Any:
    """The spec's plan; a ``zenoh.control`` graph must also have mutual TLS and an ACL (unless the policy waives it).

    Raises :class:`ConfigError` (bad input: nothing is opened yet).
    """
    plan = compile_graph(spec)
    if spec.zenoh is not None and spec.zenoh.control and getattr(control_policy, "require_auth", True):
        from roadstream.io.zenoh_session import security_problems

        problems = security_problems(spec.zenoh)
        if problems:
            raise ConfigError("zenoh.control: true needs mutual TLS and access control: " + "; ".join(problems)
                              + " (docs/SECURITY.md; or set zenoh.control: false)")
    return plan


class _Services:
    """What ``run_spec`` starts around the runtime (control queryable, status publisher, file watcher, session).

    Each is recorded as soon as it is started, so that :meth:`close` stops exactly what was started, even when a
    later one fails to start.
    """

    def __init__(self, provider: Any) -> None:
        self.provider = provider
        self.control: Any = None
        self.publisher: Any = None
        self.watcher: Any = None

    def start_zenoh(self, rt: Any, spec: GraphSpec, reload: Any, control_policy: Any) -> None:
        """The control queryable (``zenoh.control``) and the status publisher (``zenoh.status_period_s > 0``)."""
        from roadstream.control.server import ControlServer
        from roadstream.io.zenoh_session import StatusPublisher

        if self.provider is None or spec.zenoh is None:
            return
        if spec.zenoh.control:
            text_loader = None
            if reload is not None:
                def text_loader(text: str) -> GraphSpec:
                    return reload(text)
            self.control = ControlServer(rt, self.provider(), spec_from_text=text_loader,
                                         settings=self.provider.settings, policy=control_policy).start()
        if spec.zenoh.status_period_s > 0:
            extra = {"control": self.control.stats} if self.control is not None else None
            self.publisher = StatusPublisher(self.provider(), spec.vehicle_id, extra=extra)
            rt.status_listeners.append(self.publisher)

    def start_watcher(self, rt: Any, watch_path: Path | None, reload: Any, err: IO[str]) -> None:
        """Reload the graph when ``watch_path`` changes (``--watch``)."""
        from roadstream.control.watcher import GraphWatcher

        if watch_path is not None:
            self.watcher = GraphWatcher(rt, watch_path, load=reload and (lambda: reload(None)),
                                        report=lambda m: print(f"roadstream: {m}", file=err)).start()

    def close(self) -> None:
        """Stop what was started, the session last."""
        if self.watcher is not None:
            self.watcher.stop()
        if self.control is not None:
            self.control.stop()
        if self.publisher is not None:
            self.publisher.close()
        if self.provider is not None:
            self.provider.close()


def _make_runtime(plan: Any, spec: GraphSpec, provider: Any, err: IO[str], status: bool | None,
                  rate: float | None) -> Any:
    """The runtime: status line on ``err`` when asked (default: when it is a terminal), paced at ``rate`` x real
    time when given."""
    from roadstream.core.runtime import Runtime

    show = status if status is not None else bool(getattr(err, "isatty", lambda: False)())
    interval = spec.zenoh.status_period_s if spec.zenoh is not None and spec.zenoh.status_period_s > 0 else 1.0
    clock = None
    if rate:
        from roadstream.core.clock import RealtimeClock

        clock = RealtimeClock(speed=rate)  # paced replay: `rate` x real time
    return Runtime(plan, clock=clock, status_stream=err if show else None, status_interval_s=interval,
                   zenoh_provider=provider)


def _summary_exit(summary: Any, err: IO[str]) -> int:
    """Print the run's summary; a run that stopped on a stage failure exits 1 with that failure's message."""
    print(summary.format(), file=err)
    if not summary.ok:
        first = next(e for e in summary.errors if e["action"] in ("stopped the graph", "restart failed"))
        _err(f"{first['message']}", err)
        return EXIT_FAILURE
    return EXIT_OK


def run_spec(spec: GraphSpec, *, watch_path: Path | None = None, reload: Any = None, duration: float | None = None,
             status: bool | None = None, out: IO[str] | None = None, rate: float | None = None,
             control_policy: Any = None) -> int:
    """Run a loaded spec with its Zenoh services, optional file watch, signals; print the summary.

    ``control_policy``: the :class:`~roadstream.control.server.ControlPolicy` of the control queryable
    (when the graph turns ``zenoh.control`` on; it then needs mTLS and an ACL, docs/SECURITY.md).
    """
    from roadstream.core.runtime import install_signal_handlers
    from roadstream.io.zenoh_session import SharedSession

    err = out or sys.stderr
    try:
        plan = _compile_checked(spec, control_policy)
    except ConfigError as exc:
        _err(str(exc), err)
        return EXIT_BAD_INPUT
    services = _Services(SharedSession(spec.zenoh) if spec.zenoh is not None else None)
    rt = _make_runtime(plan, spec, services.provider, err, status, rate)
    try:
        rt.open()
        services.start_zenoh(rt, spec, reload, control_policy)
        services.start_watcher(rt, watch_path, reload, err)
        with install_signal_handlers(rt):
            summary = rt.run(duration)
    except RoadstreamError as exc:
        _err(str(exc), err)
        return _exit_code(exc)
    except Exception as exc:  # a bug: one line, and the traceback only in the debug log
        log.debug("internal failure", exc_info=True)
        _err(f"internal failure: {type(exc).__name__}: {exc}", err)
        return EXIT_FAILURE
    finally:
        services.close()
    return _summary_exit(summary, err)


def cmd_run(graph_path: str | Path, watch: bool = False, duration: float | None = None, fast: bool | None = None,
            vehicle_id: str | None = None, overrides: Mapping[str, Any] | Iterable[str] | None = None,
            status: bool | None = None, out: IO[str] | None = None, *, allow_local_plugins: bool = False,
            security: Mapping[str, Any] | None = None, allow_insecure: bool = False,
            control_dirs: Iterable[str | Path] = (), control_allow_graph: bool = False,
            foxglove: str | None = None) -> int:
    """``roadstream run GRAPH [--watch] [--duration S] [--fast] [--vehicle-id ID] [--set stage.param=value]``.

    ``duration`` is in stream seconds (sample time); ``fast`` overrides the graph's clock;
    ``status`` forces the status line on or off (default: on when stderr is a terminal).
    ``allow_local_plugins``: trust ``file.py:Class`` and ``module:Class`` plugins (``--allow-local-plugins``);
    ``security``: the fields of ``zenoh_session.security_from_args`` (``--tls-*``, ``--acl``, ``--zenoh-config``);
    ``allow_insecure``: allow plaintext endpoints off loopback; ``control_dirs`` / ``control_allow_graph``:
    the control queryable's :class:`~roadstream.control.server.ControlPolicy`; ``foxglove``: also serve the
    streams live on this ``HOST:PORT`` (a foxglove sink wired like the MCAP sink).
    """
    from roadstream.control.server import ControlPolicy
    from roadstream.resources import packaged_graph, rebase_outputs

    packaged = packaged_graph(graph_path)  # `roadstream run live`: a graph shipped in the package
    path = packaged or Path(graph_path)

    def reload(text: str | None) -> GraphSpec:
        spec = load_graph(path, fast=fast, vehicle_id=vehicle_id, overrides=overrides, text=text,
                          allow_local_plugins=allow_local_plugins)
        if packaged is not None:
            spec = rebase_outputs(spec)
        if foxglove:  # --foxglove HOST:PORT: a foxglove sink beside the MCAP sink (docs/foxglove.md)
            from roadstream.stages.foxglove_sink import with_foxglove

            spec = with_foxglove(spec, foxglove)
        return _secure_spec(spec, security, allow_insecure)

    try:
        spec = reload(None)
    except ConfigError as exc:
        _err(str(exc), out)
        return EXIT_BAD_INPUT
    policy = ControlPolicy(allowed_dirs=tuple(Path(d).expanduser().resolve() for d in control_dirs),
                           allow_graph=control_allow_graph)
    return run_spec(spec, watch_path=path if watch else None, reload=reload, duration=duration, status=status,
                    out=out, control_policy=policy)


def cmd_graph(graph_path: str | Path, out: IO[str] | None = None, *, allow_local_plugins: bool = False) -> int:
    """``roadstream graph GRAPH [--allow-local-plugins]``: validate, then draw the graph as text on stdout.

    The graph's structure is checked before any plugin is imported; local-file and ``module:Class``
    plugins are refused (and never run) without ``allow_local_plugins``.
    """
    try:
        plan = compile_graph(load_graph(graph_path, allow_local_plugins=allow_local_plugins))
    except ConfigError as exc:
        _err(str(exc), out if out is not None else None)
        return EXIT_BAD_INPUT
    except Exception as exc:
        _err(f"internal failure: {type(exc).__name__}: {exc}", out)
        return EXIT_FAILURE
    print(draw_graph(plan), file=out or sys.stdout)
    print("graph is valid", file=out or sys.stdout)
    return EXIT_OK


def _fmt_default(v: Any) -> str:
    text = repr(v) if not isinstance(v, str) else v
    return text if len(text) < 30 else text[:27] + "..."


def cmd_plugins(out: IO[str] | None = None) -> int:
    """``roadstream plugins``: every stage with its ports and params; stages that fail to import are marked."""
    stream = out or sys.stdout
    rows = list_plugins()
    for info in rows:
        if info.cls is None:
            print(f"{info.name:<20} UNAVAILABLE ({info.origin} {info.target}): {info.error}", file=stream)
            continue
        cls = info.cls
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "(no docstring)"
        try:
            ins, outs = cls.ports(None)
        except Exception:
            ins, outs = dict(cls.inputs), dict(cls.outputs)
        print(f"{info.name:<20} {doc}", file=stream)
        print(f"    {info.origin}: {info.target}", file=stream)
        ports = ", ".join([f"in {p}:{t}" for p, t in ins.items()] + [f"out {p}:{t}" for p, t in outs.items()])
        print(f"    ports: {ports or '(none)'}", file=stream)
        for row in param_table(cls.Params):
            unit = f" [{row['unit']}]" if row["unit"] else ""
            bounds = f" {row['bounds']}" if row["bounds"] else ""
            print(f"    {row['name']}: {row['type']} = {_fmt_default(row['default'])}{unit}{bounds}  {row['doc']}",
                  file=stream)
    ok = sum(1 for r in rows if r.cls is not None)
    print(f"{ok} of {len(rows)} plugins available", file=stream)
    return EXIT_OK


def cmd_replay(in_path: str | Path, out_path: str | Path | None = None, graph: str | Path | None = None,
               status: bool | None = None, out: IO[str] | None = None, rate: float | None = None, *,
               allow_local_plugins: bool = False) -> int:
    """``roadstream replay IN.mcap [--out OUT.mcap] [--graph G]`` (fast clock).

    Convention: the graph (default: the packaged ``replay`` graph, config/replay.yaml) has a
    recording source stage (plugin ``recording``, or its aliases ``mcap_source``, ``can_source``,
    ``csv_source``) and an ``mcap_sink``; their ``path`` params are set to ``IN`` (any supported
    recording, by extension) and ``OUT`` (default ``IN`` with ``.replay.mcap``).
    """
    in_path = Path(in_path).resolve()
    if not in_path.is_file():
        _err(f"replay: input file {str(in_path)!r} does not exist", out)
        return EXIT_BAD_INPUT
    out_file = Path(out_path).resolve() if out_path else in_path.with_suffix(".replay.mcap")
    from roadstream.resources import packaged_graph, rebase_outputs

    packaged = packaged_graph(graph or "replay")
    graph_path = packaged or Path(graph or "replay")
    try:
        spec = load_graph(graph_path, fast=True, allow_local_plugins=allow_local_plugins)
        if packaged is not None:
            spec = rebase_outputs(spec)
        stages = []
        found = {"mcap_source": False, "mcap_sink": False}
        for s in spec.stages:
            if s.plugin in ("mcap_source", "recording", "can_source", "csv_source"):
                s = replace(s, plugin="recording", params={**s.params, "path": str(in_path)})
                found["mcap_source"] = True
            elif s.plugin == "mcap_sink":
                s = replace(s, params={**s.params, "path": str(out_file)})
                found["mcap_sink"] = True
            stages.append(s)
        missing = [k for k, v in found.items() if not v]
        if missing:
            raise ConfigError(f"{graph_path}: replay graph needs stages with plugin {missing}")
        spec = replace(spec, stages=tuple(stages))
    except ConfigError as exc:
        _err(str(exc), out)
        return EXIT_BAD_INPUT
    code = run_spec(spec, status=status if status is not None else True, out=out, rate=rate)
    if code == EXIT_OK:
        print(f"roadstream: replay written to {out_file}", file=out or sys.stderr)
    return code



