"""The graph file: load it safely, check it against the JSON Schema, then check its meaning.

``load_graph`` turns YAML into a :class:`GraphSpec` (schema errors, overrides, relative
paths resolved against the graph's folder). ``compile_graph`` turns a spec into a
:class:`GraphPlan` -- plugin classes resolved, params built, ports wired and typed, a
topological order -- without opening anything. Every error is a :class:`GraphError` that
names the stage, the field and the value.

Graph text is untrusted input (it also arrives over the Zenoh control queryable):
:func:`load_yaml` refuses YAML anchors and aliases (no "billion laughs"), and limits the
text's size, nesting depth and node count. ``compile_graph`` checks the graph's structure
-- ids, plugin names against the spec's :class:`~roadstream.core.registry.PluginPolicy`,
wiring to known stages, cycles -- before it imports any plugin, so a rejected graph runs no
plugin code; local-file and ``module:Class`` plugins need ``allow_local_plugins``.

Example graph (see ``config/`` for complete ones)::

    # yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
    version: 1
    vehicle: {id: car1, params: vehicle.yaml}
    clock: fast
    stages:
      - {id: src, plugin: testing.counter, params: {n: 100}}
      - id: smooth
        plugin: testing.iir
        params: {alpha: 0.2}
        inputs: {in: {from: src.out, queue_size: 8, policy: drop_oldest}}
      - {id: sink, plugin: testing.collect, inputs: {in: smooth.out}}

``vehicle.start_from`` (optional): a vehicle file stored on an earlier drive (the ``vehicle_store`` sink
writes the car identified online there); when it exists and is valid the run starts on it, else on
``params``. A fleet vehicle then spends its first ``identify_s`` on the generic vehicle file only once.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import jsonschema
import yaml

from .errors import GraphError, ParamError, PluginError
from .params import build_params
from .registry import TRUSTED, PluginPolicy, check_name, local_file_of, resolve
from .stage import VARIADIC, Stage, ports_compatible

__all__ = [
    "InputSpec", "StageSpec", "ZenohSettings", "GraphSpec", "StagePlan", "GraphPlan",
    "graph_schema", "load_graph", "parse_graph", "compile_graph", "validate_graph_file", "draw_graph",
    "apply_overrides", "load_yaml", "MAX_GRAPH_BYTES",
]

DEFAULT_QUEUE_SIZE = 16

MAX_GRAPH_BYTES = 1 << 20
"""Largest graph file (bytes) ``load_graph`` reads; the control queryable's own limit is lower."""
MAX_YAML_DEPTH = 32
MAX_YAML_NODES = 100_000


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` without anchors or aliases, with a depth and node budget."""

    max_depth = MAX_YAML_DEPTH
    max_nodes = MAX_YAML_NODES

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not allowed in graph files",
                                              event.start_mark)
        if getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, "YAML anchors (&name) are not allowed in graph files",
                                              event.start_mark)
        self._nodes += 1
        if self._nodes > self.max_nodes:
            raise yaml.composer.ComposerError(None, None, f"more than {self.max_nodes} YAML nodes",
                                              event.start_mark)
        self._depth += 1
        try:
            if self._depth > self.max_depth:
                raise yaml.composer.ComposerError(None, None, f"YAML nested deeper than {self.max_depth}",
                                                  event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def load_yaml(text: str | bytes, name: str = "graph", max_bytes: int = MAX_GRAPH_BYTES) -> Any:
    """``yaml.safe_load`` for untrusted text: no anchors/aliases, at most ``max_bytes``, depth and node limits.

    >>> load_yaml("a: [1, 2]")
    {'a': [1, 2]}
    >>> load_yaml("a: &x [1]\\nb: *x")
    Traceback (most recent call last):
    ...
    roadstream.core.errors.GraphError: graph: invalid YAML: YAML anchors (&name) are not allowed ...
    """
    size = len(text.encode("utf-8", "replace") if isinstance(text, str) else text)
    if size > max_bytes:
        raise GraphError(f"{name}: graph text is {size} bytes, more than the limit of {max_bytes}")
    loader = None
    try:
        loader = _StrictLoader(text)  # the reader checks the characters here (a control character: ReaderError)
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise GraphError(f"{name}: invalid YAML: {exc}") from None
    except RecursionError:
        raise GraphError(f"{name}: invalid YAML: nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()


@lru_cache(maxsize=1)
def graph_schema() -> dict[str, Any]:
    """The JSON Schema of graph files (``roadstream/schemas/graph.schema.json``)."""
    text = resources.files("roadstream").joinpath("schemas/graph.schema.json").read_text(encoding="utf-8")
    return json.loads(text)


@dataclass(frozen=True)
class InputSpec:
    """One input port: ``port`` of this stage is fed from ``stage.src_port`` through a bounded queue."""

    port: str
    stage: str
    src_port: str
    queue_size: int = DEFAULT_QUEUE_SIZE
    policy: str = "block"  # "block" or "drop_oldest"


@dataclass(frozen=True)
class StageSpec:
    id: str
    plugin: str
    params: Mapping[str, Any] = field(default_factory=dict)
    inputs: tuple[InputSpec, ...] = ()
    on_error: str | None = None  # stop | skip | restart; None: the graph's on_stage_error


@dataclass(frozen=True)
class ZenohSettings:
    """The graph's ``zenoh`` section (see :mod:`roadstream.io.zenoh_session`)."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    scouting_multicast: bool = False
    tls: Mapping[str, Any] = field(default_factory=dict)
    status_period_s: float = 1.0
    control: bool = False  # the hot-swap queryable: off unless asked for (and then it needs mTLS + ACL)
    config_file: str | None = None  # a Zenoh JSON5 config the settings above are applied on top of
    acl_file: str | None = None  # a JSON5 file with Zenoh's ``access_control`` section (docs/SECURITY.md)


@dataclass(frozen=True)
class GraphSpec:
    """A parsed, schema-valid graph file (not yet checked for meaning: see :func:`compile_graph`)."""

    stages: tuple[StageSpec, ...]
    version: int = 1
    vehicle_id: str = "vehicle"
    vehicle_params: Path | None = None  # the car the run starts on (start_from's file when it was usable)
    clock: str = "realtime"
    batch_live_ms: int = 10
    batch_replay_samples: int = 1000
    zenoh: ZenohSettings | None = None
    on_stage_error: str = "stop"
    max_restarts: int = 3
    path: Path | None = None
    base_dir: Path = field(default_factory=Path.cwd)
    plugin_policy: PluginPolicy = field(default_factory=PluginPolicy)
    vehicle_start_from: Path | None = None  # vehicle.start_from as given (resolved), used or not

    def stage(self, stage_id: str) -> StageSpec:
        for s in self.stages:
            if s.id == stage_id:
                return s
        raise KeyError(stage_id)

    @property
    def name(self) -> str:
        return str(self.path) if self.path else "<graph>"

    def settings_key(self) -> tuple[Any, ...]:
        """The graph-level settings a hot swap cannot change (they need a restart)."""
        return (self.vehicle_id, self.vehicle_params, self.clock, self.batch_live_ms, self.batch_replay_samples,
                self.zenoh)


@dataclass
class StagePlan:
    """A stage ready to build: its class, built params, typed ports and role."""

    spec: StageSpec
    cls: type[Stage]
    params: Any
    in_ports: dict[str, str]
    out_ports: dict[str, str]
    local_file: Path | None = None

    @property
    def role(self) -> str:
        return "source" if not self.in_ports else ("sink" if not self.out_ports else "operator")


@dataclass
class GraphPlan:
    """A validated graph: stages in topological order (file order breaks ties)."""

    spec: GraphSpec
    stages: dict[str, StagePlan]
    order: list[str]

    def edges(self) -> Iterable[tuple[str, InputSpec]]:
        for sid in self.order:
            for inp in self.stages[sid].spec.inputs:
                yield sid, inp

    def local_files(self) -> list[Path]:
        return sorted({p.local_file for p in self.stages.values() if p.local_file is not None})


# ---- loading -----------------------------------------------------------------------------------
def _schema_error_message(err: jsonschema.ValidationError, data: Any, name: str) -> str:
    path = list(err.absolute_path)
    value = err.instance
    prefix = name
    if len(path) >= 2 and path[0] == "stages" and isinstance(path[1], int):
        stages = data.get("stages") or []
        sid = stages[path[1]].get("id") if isinstance(stages[path[1]], Mapping) else None
        prefix = f"{name}: stage {sid!r}" if sid else f"{name}: stages[{path[1]}]"
        path = path[2:]
    where = ".".join(str(p) for p in path) or "(top level)"
    msg = err.message
    if err.validator == "additionalProperties":
        return f"{prefix}: field {where!r}: {msg}"
    if err.validator == "oneOf" and isinstance(value, (str, Mapping)):
        msg = "expected 'stage.port' or {from: 'stage.port', queue_size: N, policy: block|drop_oldest}"
    return f"{prefix}: field {where!r} = {value!r}: {msg}"


def _start_vehicle(start_from: Path, params: Path | None) -> Path | None:
    """The vehicle file a run starts on: ``start_from`` (a car stored by the vehicle_store sink on an earlier
    drive) when it is a readable, valid vehicle file, else ``params``. A missing file is the normal first drive
    (logged at info); an unreadable or invalid one is logged as a warning and never stops the run."""
    import logging

    from roadstream.physics.vehicle import VehicleParams

    log = logging.getLogger("roadstream.graph")
    if not start_from.is_file():
        log.info("vehicle.start_from %s does not exist yet: starting on %s", start_from, params)
        return params
    try:
        VehicleParams.from_yaml(start_from)
    except Exception as exc:  # noqa: BLE001 - any unreadable store falls back to the file, reported
        log.warning("vehicle.start_from %s is not a usable vehicle file (%s: %s): starting on %s instead",
                    start_from, type(exc).__name__, exc, params)
        return params
    log.info("vehicle.start_from: starting on the stored car %s", start_from)
    return start_from


def parse_graph(data: Any, base_dir: Path | None = None, path: Path | None = None, *,
                allow_local_plugins: bool = False) -> GraphSpec:
    """Check ``data`` (a mapping from YAML) against the schema and build a :class:`GraphSpec`.

    ``allow_local_plugins``: the spec may name ``path/file.py:Class`` and ``module:Class`` plugins.
    """
    name = str(path) if path else "graph"
    base_dir = (base_dir or (path.parent if path else Path.cwd())).resolve()
    if not isinstance(data, Mapping):
        raise GraphError(f"{name}: the top level must be a mapping, got {type(data).__name__}")
    validator = jsonschema.Draft202012Validator(graph_schema())
    errors = sorted(validator.iter_errors(data), key=lambda e: (len(list(e.absolute_path)), str(e.absolute_path)))
    if errors:
        best = jsonschema.exceptions.best_match(errors)
        raise GraphError(_schema_error_message(best, data, name))

    stages = []
    for raw in data["stages"]:
        inputs = []
        for port, src in (raw.get("inputs") or {}).items():
            if isinstance(src, str):
                src = {"from": src}
            st, _, sp = src["from"].partition(".")
            inputs.append(InputSpec(port, st, sp, int(src.get("queue_size", DEFAULT_QUEUE_SIZE)),
                                    src.get("policy", "block")))
        stages.append(StageSpec(raw["id"], raw["plugin"], dict(raw.get("params") or {}), tuple(inputs),
                                raw.get("on_error")))

    vehicle = data.get("vehicle") or {}
    vparams = vehicle.get("params")
    vpath = None
    if vparams is not None:
        vpath = Path(vparams).expanduser()
        vpath = (vpath if vpath.is_absolute() else base_dir / vpath).resolve()
    start_from = None
    if vehicle.get("start_from") is not None:
        start_from = Path(vehicle["start_from"]).expanduser()
        start_from = (start_from if start_from.is_absolute() else base_dir / start_from).resolve()
        vpath = _start_vehicle(start_from, vpath)
    batch = data.get("batch") or {}
    zenoh = None
    if data.get("zenoh") is not None:
        z = data["zenoh"]
        tls = {}
        for k, v in (z.get("tls") or {}).items():
            if isinstance(v, str):
                p = Path(v).expanduser()
                v = str(p if p.is_absolute() else (base_dir / p).resolve())
            tls[k] = v
        zenoh = ZenohSettings(z.get("mode", "peer"), tuple(z.get("listen", ())), tuple(z.get("connect", ())),
                              bool(z.get("scouting_multicast", False)), tls,
                              float(z.get("status_period_s", 1.0)), bool(z.get("control", False)))
    return GraphSpec(
        stages=tuple(stages),
        version=int(data["version"]),
        vehicle_id=str(vehicle.get("id", "vehicle")),
        vehicle_params=vpath,
        vehicle_start_from=start_from,
        clock=data.get("clock", "realtime"),
        batch_live_ms=int(batch.get("live_ms", 10)),
        batch_replay_samples=int(batch.get("replay_samples", 1000)),
        zenoh=zenoh,
        on_stage_error=data.get("on_stage_error", "stop"),
        max_restarts=int(data.get("max_restarts", 3)),
        path=path,
        base_dir=base_dir,
        plugin_policy=TRUSTED if allow_local_plugins else PluginPolicy(),
    )


_ZENOH_OVERRIDES = ("listen", "connect", "mode")


def _override_zenoh(spec: GraphSpec, param: str, value: Any, key: str) -> GraphSpec:
    """``--set zenoh.listen=[tcp/127.0.0.1:7450]`` (also ``connect``, ``mode``) on a graph with a zenoh section."""
    if spec.zenoh is None:
        raise GraphError(f"override {key!r}: the graph has no zenoh section")
    if param not in _ZENOH_OVERRIDES:
        raise GraphError(f"override {key!r}: only zenoh.{', zenoh.'.join(_ZENOH_OVERRIDES)} can be set")
    if param == "mode":
        if value not in ("peer", "client", "router"):
            raise GraphError(f"override {key!r}: mode must be peer, client or router, not {value!r}")
        return replace(spec, zenoh=replace(spec.zenoh, mode=value))
    values = [value] if isinstance(value, str) else value
    if not isinstance(values, list) or not all(isinstance(v, str) and v for v in values) or len(values) > 16:
        raise GraphError(f"override {key!r}: expected an endpoint or a list of at most 16 endpoints, not {value!r}")
    endpoints = tuple(values)
    z = replace(spec.zenoh, listen=endpoints) if param == "listen" else replace(spec.zenoh, connect=endpoints)
    return replace(spec, zenoh=z)


def apply_overrides(spec: GraphSpec, overrides: Mapping[str, Any] | Iterable[str] | None) -> GraphSpec:
    """Override stage params: ``{"stage.param": value}`` or ``["stage.param=value", ...]`` (YAML values).

    ``zenoh.listen``, ``zenoh.connect`` and ``zenoh.mode`` set the graph's Zenoh section instead (a
    stage called ``zenoh`` keeps its own params)."""
    if not overrides:
        return spec
    items: list[tuple[str, Any]] = []
    if isinstance(overrides, Mapping):
        items = list(overrides.items())
    else:
        for text in overrides:
            key, sep, value = text.partition("=")
            if not sep:
                raise GraphError(f"override {text!r}: expected 'stage.param=value'")
            try:
                items.append((key.strip(), load_yaml(value, name=f"override {key.strip()!r}", max_bytes=64 * 1024)))
            except GraphError as exc:
                raise GraphError(f"override {text!r}: value is not valid YAML: {exc}") from None
    stages = {s.id: s for s in spec.stages}
    for key, value in items:
        sid, _, param = key.partition(".")
        if sid == "zenoh" and sid not in stages:
            spec = _override_zenoh(spec, param, value, key)
            continue
        if sid not in stages or not param:
            raise GraphError(f"override {key!r}: unknown stage {sid!r}; stages: {sorted(stages)}")
        s = stages[sid]
        stages[sid] = replace(s, params={**s.params, param: value})
    return replace(spec, stages=tuple(stages[s.id] for s in spec.stages))


def load_graph(path: str | Path, *, fast: bool | None = None, vehicle_id: str | None = None,
               overrides: Mapping[str, Any] | Iterable[str] | None = None, text: str | None = None,
               allow_local_plugins: bool = False, max_bytes: int = MAX_GRAPH_BYTES) -> GraphSpec:
    """Read a graph file (:func:`load_yaml`), validate it against the schema, apply CLI overrides.

    ``allow_local_plugins``: trust ``path/file.py:Class`` and ``module:Class`` plugins (``--allow-local-plugins``).
    """
    path = Path(path).expanduser().resolve()
    if text is None:
        try:
            size = path.stat().st_size
            if size > max_bytes:
                raise GraphError(f"{path}: graph file is {size} bytes, more than the limit of {max_bytes}")
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise GraphError(f"{path}: cannot read graph file: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise GraphError(f"{path}: cannot read graph file: not UTF-8 text") from None
    data = load_yaml(text, str(path), max_bytes)
    spec = parse_graph(data, path.parent, path, allow_local_plugins=allow_local_plugins)
    if fast is not None:
        spec = replace(spec, clock="fast" if fast else "realtime")
    if vehicle_id is not None:
        spec = replace(spec, vehicle_id=vehicle_id)
    return apply_overrides(spec, overrides)


# ---- meaning -----------------------------------------------------------------------------------
def _find_cycle(ids: list[str], deps: dict[str, list[str]]) -> list[str]:
    color: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        color[n] = 1
        stack.append(n)
        for m in deps[n]:
            if color.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if color.get(m) is None:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        color[n] = 2
        return None

    for n in ids:
        if color.get(n) is None:
            found = visit(n)
            if found:
                return found
    return []


def _check_structure(spec: GraphSpec, preloaded: Mapping[str, type[Stage]]) -> None:
    """Everything that can be checked without importing a plugin: ids, plugin names, wiring, cycles."""
    name = spec.name
    seen: set[str] = set()
    for s in spec.stages:
        if s.id in seen:
            raise GraphError(f"{name}: stage {s.id!r}: field 'id' = {s.id!r} is used twice")
        seen.add(s.id)
    for s in spec.stages:
        if s.plugin in preloaded:
            continue
        try:
            check_name(s.plugin, spec.base_dir, spec.plugin_policy)
        except PluginError as exc:
            raise GraphError(f"{name}: stage {s.id!r}: field 'plugin' = {s.plugin!r}: {exc}") from None
    for s in spec.stages:
        for inp in s.inputs:
            if inp.stage not in seen:
                raise GraphError(f"{name}: stage {s.id!r}: field {f'inputs.{inp.port}'!r} = "
                                 f"{f'{inp.stage}.{inp.src_port}'!r} comes from unknown stage {inp.stage!r}; "
                                 f"known: {sorted(seen)}")
    cycle = _find_cycle([s.id for s in spec.stages], {s.id: [i.stage for i in s.inputs] for s in spec.stages})
    if cycle:
        flow = list(reversed(cycle))  # deps point downstream -> upstream; show the data flow direction
        raise GraphError(f"{name}: stage {flow[0]!r}: field 'inputs': cycle {' -> '.join(flow)}")
    if spec.vehicle_params is not None and not spec.vehicle_params.is_file():
        raise GraphError(f"{name}: field 'vehicle.params' = {str(spec.vehicle_params)!r}: file does not exist")


def _plan_stage(spec: GraphSpec, s: StageSpec, preloaded: Mapping[str, type[Stage]]) -> StagePlan:
    """One stage's plan: its class (preloaded or resolved under the policy), checked params and ports."""
    name = spec.name
    try:
        cls = preloaded[s.plugin] if s.plugin in preloaded else resolve(s.plugin, spec.base_dir, spec.plugin_policy)
    except PluginError as exc:
        raise GraphError(f"{name}: stage {s.id!r}: field 'plugin' = {s.plugin!r}: {exc}") from None
    try:
        params = build_params(cls.Params, s.params, s.id, spec.base_dir)
    except ParamError as exc:
        raise ParamError(f"{name}: {exc}") from None
    try:
        ins, outs = cls.ports(params)
    except Exception as exc:
        raise GraphError(f"{name}: stage {s.id!r}: plugin {s.plugin!r} cannot list its ports: {exc}") from None
    return StagePlan(s, cls, params, ins, outs, local_file_of(s.plugin, spec.base_dir))


def _check_input(name: str, s: StageSpec, inp: InputSpec, p: StagePlan, plans: Mapping[str, StagePlan]) -> None:
    """One input of stage ``s``: a port it has, from a known stage's output port, of a compatible type."""
    field_name = f"inputs.{inp.port}"
    value = f"{inp.stage}.{inp.src_port}"
    if inp.port not in p.in_ports and VARIADIC not in p.in_ports:
        raise GraphError(f"{name}: stage {s.id!r}: field {field_name!r}: plugin {s.plugin!r} has no input "
                         f"port {inp.port!r}; ports: {sorted(p.in_ports)}")
    if inp.stage not in plans:
        raise GraphError(f"{name}: stage {s.id!r}: field {field_name!r} = {value!r} comes from unknown "
                         f"stage {inp.stage!r}; known: {sorted(plans)}")
    src = plans[inp.stage]
    if inp.src_port not in src.out_ports:
        raise GraphError(f"{name}: stage {s.id!r}: field {field_name!r} = {value!r}: stage "
                         f"{inp.stage!r} ({src.spec.plugin}) has no output port {inp.src_port!r}; "
                         f"ports: {sorted(src.out_ports)}")
    out_type = src.out_ports[inp.src_port]
    in_type = p.in_ports.get(inp.port, p.in_ports.get(VARIADIC, "any"))
    if not ports_compatible(out_type, in_type):
        raise GraphError(f"{name}: stage {s.id!r}: field {field_name!r} = {value!r}: port type mismatch: "
                         f"{value} is {out_type!r}, {s.id}.{inp.port} expects {in_type!r}")


def _check_wiring(name: str, s: StageSpec, plans: Mapping[str, StagePlan]) -> None:
    """Stage ``s``'s inputs against its ports: a source takes none, a consumer needs some, each one valid."""
    p = plans[s.id]
    if not p.in_ports and s.inputs:
        raise GraphError(f"{name}: stage {s.id!r}: field 'inputs' = {[i.port for i in s.inputs]}: "
                         f"plugin {s.plugin!r} is a source and takes no inputs")
    for inp in s.inputs:
        _check_input(name, s, inp, p, plans)
    if p.in_ports and not s.inputs:
        raise GraphError(f"{name}: stage {s.id!r}: field 'inputs' is empty: plugin {s.plugin!r} needs "
                         f"{sorted(p.in_ports)}")


def _topological_order(spec: GraphSpec) -> list[str]:
    """Stage ids, each after the stages it reads from; ties in file order (the graph is acyclic)."""
    ids = [s.id for s in spec.stages]
    deps = {s.id: [i.stage for i in s.inputs] for s in spec.stages}  # acyclic: checked by _check_structure
    order: list[str] = []
    placed: set[str] = set()
    while len(order) < len(ids):
        for sid in ids:
            if sid not in placed and all(d in placed for d in deps[sid]):
                order.append(sid)
                placed.add(sid)
                break
    return order


def compile_graph(spec: GraphSpec, *, preloaded: Mapping[str, type[Stage]] | None = None) -> GraphPlan:
    """Check the graph's meaning; open nothing. Raises :class:`GraphError` naming stage, field and value.

    The structure is checked first (:func:`_check_structure`): a graph rejected there imports no
    plugin. ``preloaded`` maps plugin names to classes already loaded (the running graph's, for a
    swap over control): those are used as they are, neither checked against the policy nor re-imported.
    """
    preloaded = dict(preloaded or {})
    _check_structure(spec, preloaded)

    plans: dict[str, StagePlan] = {}
    # built-ins and entry points first: a param error there rejects the graph before a local file runs
    trusted_first = sorted(spec.stages, key=lambda st: st.plugin not in preloaded
                           and local_file_of(st.plugin, spec.base_dir) is not None)
    for s in trusted_first:
        plans[s.id] = _plan_stage(spec, s, preloaded)

    plans = {s.id: plans[s.id] for s in spec.stages}
    for s in spec.stages:
        _check_wiring(spec.name, s, plans)
    return GraphPlan(spec, plans, _topological_order(spec))


def validate_graph_file(path: str | Path, **kwargs: Any) -> GraphPlan:
    """``compile_graph(load_graph(path, **kwargs))``."""
    return compile_graph(load_graph(path, **kwargs))


def draw_graph(plan: GraphPlan) -> str:
    """The graph as text: settings, then one block per stage in topological order with its wiring."""
    spec = plan.spec
    lines = [f"graph {spec.name}",
             f"  vehicle {spec.vehicle_id!r}  clock {spec.clock}  batch {spec.batch_live_ms} ms live / "
             f"{spec.batch_replay_samples} samples replay  on_stage_error {spec.on_stage_error}"]
    if spec.zenoh is not None:
        z = spec.zenoh
        lines.append(f"  zenoh {z.mode} listen {list(z.listen)} connect {list(z.connect)} "
                     f"multicast {'on' if z.scouting_multicast else 'off'}")
    consumers: dict[str, list[str]] = {}
    for sid, inp in plan.edges():
        consumers.setdefault(f"{inp.stage}.{inp.src_port}", []).append(f"{sid}.{inp.port}")
    for sid in plan.order:
        p = plan.stages[sid]
        lines.append("")
        lines.append(f"[{sid}] {p.spec.plugin} ({p.role}, {p.cls.__name__})"
                     + (f"  on_error {p.spec.on_error}" if p.spec.on_error else ""))
        for inp in p.spec.inputs:
            t = p.in_ports.get(inp.port, p.in_ports.get(VARIADIC, "any"))
            lines.append(f"   {inp.port:<10} <- {inp.stage}.{inp.src_port}  [{t}] queue {inp.queue_size} {inp.policy}")
        for port, t in p.out_ports.items():
            to = consumers.get(f"{sid}.{port}", [])
            lines.append(f"   {port:<10} -> {', '.join(to) if to else '(unused)'}  [{t}]")
    return "\n".join(lines)

