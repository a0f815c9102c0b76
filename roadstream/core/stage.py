"""The one base class every stage derives from (python-can's ``BusABC`` pattern).

Public methods (``process``, ``poll``, ``flush``, ``snapshot``, ``open``, ``close``) do the
shared bookkeeping -- counters, read-only inputs, port checks, errors that name the stage
id -- and call the protected hooks a plugin author overrides (``_process``,
``_process_batch``, ``_poll``, ``_flush``, ``_snapshot``, ``_init``, ``_open``, ``_close``).
See :class:`Stage` for the full contract and an example.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

from .batch import Batch
from .clock import Clock, FastClock
from .errors import StageError, StateError
from .params import NoParams, build_params

__all__ = ["ANY", "Stage", "StageContext", "StageCounters", "StageSnapshot", "ports_compatible"]

ANY = "any"
"""Port type that matches every other port type."""

VARIADIC = "*"
"""An input port named ``"*"`` accepts any port name (e.g. a sink recording many topics)."""


def ports_compatible(out_type: str, in_type: str) -> bool:
    """An output port can feed an input port when the types are equal or either is ``"any"``."""
    return out_type == in_type or ANY in (out_type, in_type)


@dataclass(frozen=True)
class StageSnapshot:
    """Immutable, picklable resume state: ``kind`` and ``version`` say which class can resume it.

    ``state`` is whatever the stage's ``_snapshot()`` returned (a frozen dataclass, a tuple,
    numbers, arrays the stage never writes to again). ``kind`` defaults to the class's
    qualified name, so a reloaded local-file class still resumes its own state.
    """

    kind: str
    version: int
    state: Any = None


@dataclass
class StageCounters:
    """Per-stage bookkeeping kept by the base class (read by the runtime's status)."""

    batches_in: int = 0
    samples_in: int = 0
    batches_out: int = 0
    samples_out: int = 0
    busy_ns: int = 0
    errors: int = 0

    @property
    def ns_per_sample(self) -> float:
        n = max(self.samples_in, self.samples_out)
        return self.busy_ns / n if n else 0.0

    def as_dict(self) -> dict[str, float]:
        d: dict[str, float] = dataclasses.asdict(self)
        d["ns_per_sample"] = round(self.ns_per_sample, 1)
        return d


@dataclass
class StageContext:
    """What the runtime gives a stage besides its params. Stages read time only from ``clock``.

    ``zenoh_session()`` opens the graph's shared Zenoh session on first use (and raises a
    :class:`StageError` when the graph has no ``zenoh`` section).
    """

    stage_id: str = "stage"
    plugin: str = ""
    vehicle_id: str = "vehicle"
    vehicle_params_path: Path | None = None
    #: the vehicle file is a car identified on an earlier drive (the graph's vehicle.start_from was used):
    #: estimators may treat it as identified from the first sample (the narx stage's complementary inverse)
    vehicle_identified: bool = False
    clock: Clock = field(default_factory=FastClock)
    logger: logging.Logger | None = None
    base_dir: Path = field(default_factory=Path.cwd)
    batch_live_ms: int = 10
    batch_replay_samples: int = 1000
    zenoh_provider: Callable[[], Any] | None = None

    def __post_init__(self) -> None:
        if self.logger is None:
            self.logger = logging.getLogger(f"roadstream.stage.{self.stage_id}")

    @property
    def live(self) -> bool:
        """True when the clock paces in real time (small batches)."""
        return bool(self.clock.realtime)

    def batch_samples(self, rate_hz: float) -> int:
        """How many samples a source at ``rate_hz`` puts in one batch: 10 ms live, large in replay."""
        if self.live:
            return max(1, int(round(self.batch_live_ms * rate_hz / 1000.0)))
        return max(1, int(self.batch_replay_samples))

    def zenoh_session(self) -> Any:
        if self.zenoh_provider is None:
            raise StageError(f"stage {self.stage_id!r}: needs Zenoh but the graph has no 'zenoh' section",
                             self.stage_id)
        return self.zenoh_provider()

    def vehicle_params(self) -> Any:
        """The vehicle's :class:`~roadstream.physics.vehicle.VehicleParams` (from the graph's file)."""
        from roadstream.physics.vehicle import VehicleParams

        if self.vehicle_params_path is None:
            raise StageError(f"stage {self.stage_id!r}: the graph has no vehicle.params file", self.stage_id)
        return VehicleParams.from_yaml(self.vehicle_params_path)


_EXAMPLES: dict[type, Any] = {}


def _cached_example(cls: Any) -> Any:
    """``cls.example_input()``, computed once per class and process (some simulate a drive)."""
    if cls not in _EXAMPLES:
        _EXAMPLES[cls] = cls.example_input()
    return _EXAMPLES[cls]


def _freeze(batch: Batch) -> None:
    """The batch's arrays read-only. Reading the flag costs a sixth of setting it, and most arrays of a live
    graph's batches are already read-only (a fan-out's second consumer, columns passed through)."""
    f = batch.t_ns.flags
    if f.writeable:
        f.writeable = False
    for a in batch.data.values():
        if type(a) is np.ndarray or isinstance(a, np.ndarray):
            f = a.flags
            if f.writeable:
                f.writeable = False


class Stage:
    """Base class of every stage: a source (no inputs), an operator, or a sink (no outputs).

    **Declare** (class attributes):

    * ``Params`` -- a frozen dataclass; each field typed, with a default and
      ``metadata={"unit": ..., "doc": ..., "min": ..., "max": ..., "choices": ...}``.
    * ``inputs`` / ``outputs`` -- ``{port: port_type}``; types are strings such as
      ``"suspension"``, ``"road_estimate"``, ``"segments"`` or ``"any"``. Single-port stages
      use ``"in"`` and ``"out"``. An input named ``"*"`` accepts any port name. Override the
      classmethod ``ports(params)`` when the ports depend on the params.
    * ``state_version`` -- bump it when the layout of your state changes; a snapshot of
      another version (or another class) is not resumed: the stage is built fresh.

    **Implement** (protected hooks; the public methods wrap them):

    * ``_init(state)`` -- set up working state: fresh when ``state is None``, otherwise
      from exactly what your ``_snapshot()`` returned (the bytewax ``resume_state`` idea).
    * ``_process_batch(batch) -> Batch | None`` for one-in/one-out stages and sinks, or
      ``_process(inputs) -> {port: Batch}`` for several ports. ``inputs`` holds one batch
      per port that has data (ports without data are absent). Never write into an input:
      the arrays are read-only.
    * sources: ``_poll() -> {port: Batch} | Batch | None`` -- the next batch (``{}`` when
      nothing is ready yet, ``None`` at end of stream). Size batches with
      ``self.context.batch_samples(rate_hz)``; stamp them with sample times (int ns).
    * ``_snapshot()`` -- immutable, picklable state (e.g. a frozen dataclass of copied
      arrays) so that ``Cls(params, resume_state=s.snapshot())`` continues bit-identically.
    * ``_flush() -> {port: Batch}`` -- emit what is buffered at end of stream (optional).
    * ``_open()`` / ``_close()`` -- acquire and release files, devices, sessions (optional;
      ``close()`` calls ``_close()`` at most once).

    **Conformance hooks** (:func:`roadstream.testing.check_stage`; ``tests/core/test_conformance.py``
    runs every registered plugin):

    * ``example_input()`` -- classmethod returning ``{port: Batch}`` for operators and sinks:
      a realistic input of a few hundred samples (deterministic, no randomness at call time).
    * ``example_params()`` -- classmethod returning the raw params mapping to test with
      (default ``{}``: the defaults).
    * ``conformance_setup(work_dir)`` -- classmethod writing the files an instance reads (e.g. a
      recording for a source); ``conformance_feed(stage)`` -- classmethod giving an opened source
      its traffic (frames on a python-can virtual bus, samples on ``context.zenoh_session()``,
      which the suite makes an in-process fake); ``conformance_live = True`` -- a source on a live
      medium, resumed like a fresh one (see :mod:`roadstream.testing.conformance`).
    * ``conformance_skip`` -- a reason string for stages that need a device no fake stands in for.

    The suite checks: class and Params have docstrings / field docs, ``process`` leaves its
    input unchanged, the snapshot pickles and is not altered by later processing, a stage
    resumed from a snapshot continues bit-identically, chunked processing (plus ``flush``)
    equals one pass.

    Example -- a stateful first-order smoother (sequential, so chunked == one pass to the bit)::

        @dataclass(frozen=True)
        class SmoothParams:
            alpha: float = field(default=0.1, metadata={"unit": "1", "doc": "smoothing factor",
                                                        "min": 0.0, "max": 1.0})

        class Smooth(Stage):
            \"\"\"Exponential smoothing of column ``x`` into ``y``.\"\"\"
            Params = SmoothParams
            inputs = {"in": "any"}
            outputs = {"out": "any"}

            def _init(self, state):
                self.y = 0.0 if state is None else state

            def _process_batch(self, batch):
                out = np.empty(len(batch))
                for k, x in enumerate(batch["x"]):
                    self.y += self.params.alpha * (x - self.y)
                    out[k] = self.y
                return Batch(batch.t_ns, {"y": out})

            def _snapshot(self):
                return float(self.y)

            @classmethod
            def example_input(cls):
                return {"in": Batch(np.arange(100) * 10_000_000, {"x": np.sin(np.arange(100.0))})}

    ``roadstream.testing.stages.Iir`` is this stage:

    >>> from roadstream.testing.stages import Iir
    >>> s = Iir({"alpha": 0.5})
    >>> out = s.process({"in": Batch(np.arange(3), {"x": np.ones(3)})})
    >>> out["out"]["y"].tolist(), s.snapshot().state
    ([0.5, 0.75, 0.875], 0.875)
    >>> Iir({"alpha": 0.5}, resume_state=s.snapshot()).process(
    ...     {"in": Batch(np.arange(3, 4), {"x": np.ones(1)})})["out"]["y"].tolist()
    [0.9375]
    """

    Params: ClassVar[type] = NoParams
    inputs: ClassVar[Mapping[str, str]] = {"in": ANY}
    outputs: ClassVar[Mapping[str, str]] = {"out": ANY}
    state_version: ClassVar[int] = 1
    conformance_skip: ClassVar[str | None] = None

    # ---- class-level description -------------------------------------------------
    @classmethod
    def state_kind(cls) -> str:
        """The snapshot kind this class writes and resumes (its qualified name)."""
        return cls.__qualname__

    @classmethod
    def ports(cls, params: Any = None) -> tuple[dict[str, str], dict[str, str]]:
        """``(inputs, outputs)`` as ``{port: type}`` for these params."""
        return dict(cls.inputs), dict(cls.outputs)

    @classmethod
    def role(cls, params: Any = None) -> str:
        ins, outs = cls.ports(params)
        return "source" if not ins else ("sink" if not outs else "operator")

    @classmethod
    def can_resume(cls, snapshot: StageSnapshot, params: Any = None) -> bool:
        """Whether a snapshot can seed this class (same kind and version). Override to also check params."""
        return (isinstance(snapshot, StageSnapshot) and snapshot.kind == cls.state_kind()
                and snapshot.version == cls.state_version)

    @classmethod
    def example_input(cls) -> Mapping[str, Batch] | None:
        """A sample input for the conformance suite (operators and sinks must override)."""
        return None

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        """Raw params for the conformance suite."""
        return {}

    def warm_up_input(self) -> Mapping[str, Batch] | None:
        """What :meth:`warm_up` feeds a copy of this stage: the example input (override where the
        stage's params need other columns)."""
        return _cached_example(type(self))

    def warm_up(self) -> None:
        """Load what the first batch would load (numba's machinery, the kernels' cached code, lazy
        imports) by running :meth:`warm_up_input` through a throwaway copy with the same params.
        Operators only (sources and sinks open files and sessions; they warm their own codecs in
        ``_open``). Best effort: a failure is logged and changes nothing."""
        cls = type(self)
        if not (cls.inputs and cls.outputs):
            return
        try:
            ex = self.warm_up_input()
            if not ex:
                return
            copy = cls(self.params, context=replace(self.context, logger=logging.getLogger("roadstream.warmup")))
            copy.open()
            try:
                copy.process(ex)
                copy.flush()
            finally:
                copy.close()
        except Exception as exc:  # noqa: BLE001 - warming is an optimisation, never a failure
            self.log.debug("stage %r: warm-up skipped: %s", self.stage_id, exc)

    # ---- lifecycle -----------------------------------------------------------------
    def __init__(self, params: Any = None, resume_state: StageSnapshot | None = None,
                 context: StageContext | None = None) -> None:
        self.context = context if context is not None else StageContext(stage_id=type(self).__name__)
        if params is None or isinstance(params, Mapping):
            # convenience for tests and notebooks: a raw mapping is validated like the graph's
            params = build_params(self.Params, params, self.context.stage_id, self.context.base_dir)
        self.params = params
        self.counters = StageCounters()
        self._opened = False
        self._closed = False
        self.in_ports, self.out_ports = type(self).ports(self.params)
        state = None
        if resume_state is not None:
            if not type(self).can_resume(resume_state, self.params):
                kind = getattr(resume_state, "kind", type(resume_state).__name__)
                ver = getattr(resume_state, "version", "?")
                raise StateError(
                    f"stage {self.stage_id!r}: cannot resume from state {kind!r} v{ver}; "
                    f"{type(self).__name__} resumes {self.state_kind()!r} v{self.state_version}", self.stage_id)
            state = resume_state.state
        self._call("init", self._init, state)

    @property
    def stage_id(self) -> str:
        return self.context.stage_id

    @property
    def log(self) -> logging.Logger:
        assert self.context.logger is not None
        return self.context.logger

    def open(self) -> None:
        """Acquire resources (idempotent)."""
        if self._closed:
            raise StageError(f"stage {self.stage_id!r}: open() after close()", self.stage_id)
        if not self._opened:
            self._call("open", self._open)
            self._opened = True

    def close(self) -> None:
        """Release resources; safe to call twice (and without open())."""
        if self._closed:
            return
        self._closed = True
        if self._opened:
            self._call("close", self._close)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Stage":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- data path -----------------------------------------------------------------
    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        """Run one step on ``{port: Batch}``; returns ``{port: Batch}`` (``{}`` for sinks)."""
        self._ready("process")
        variadic = VARIADIC in self.in_ports
        n_in = 0
        for port, batch in inputs.items():
            if port not in self.in_ports and not variadic:
                raise StageError(f"stage {self.stage_id!r}: no input port {port!r}; ports: {sorted(self.in_ports)}",
                                 self.stage_id)
            if not isinstance(batch, Batch):
                raise StageError(f"stage {self.stage_id!r}: input {port!r} is a {type(batch).__name__}, not a Batch",
                                 self.stage_id)
            _freeze(batch)
            n_in += len(batch)
        self.counters.batches_in += 1
        self.counters.samples_in += n_in
        t0 = time.perf_counter_ns()
        out = self._call("process", self._process, inputs)
        self.counters.busy_ns += time.perf_counter_ns() - t0
        return self._outputs(out, "process")

    def poll(self) -> dict[str, Batch] | None:
        """Sources: the next batches ``{port: Batch}``, ``{}`` if none is ready, ``None`` at end of stream."""
        self._ready("poll")
        t0 = time.perf_counter_ns()
        out = self._call("poll", self._poll)
        self.counters.busy_ns += time.perf_counter_ns() - t0
        if out is None:
            return None
        if isinstance(out, Batch):
            if len(self.out_ports) != 1:
                raise StageError(f"stage {self.stage_id!r}: _poll returned one Batch but has ports "
                                 f"{sorted(self.out_ports)}", self.stage_id)
            out = {next(iter(self.out_ports)): out}
        return self._outputs(out, "poll")

    def flush(self) -> dict[str, Batch]:
        """End of stream: emit what is buffered."""
        self._ready("flush")
        return self._outputs(self._call("flush", self._flush), "flush")

    def snapshot(self) -> StageSnapshot:
        """Immutable, picklable resume state (see :class:`StageSnapshot`)."""
        return StageSnapshot(self.state_kind(), self.state_version, self._call("snapshot", self._snapshot))

    # ---- hooks (override) ----------------------------------------------------------
    def _init(self, state: Any) -> None:
        """Set up working state: fresh if ``state`` is None, else from ``_snapshot()``'s value."""

    def _open(self) -> None:
        """Acquire resources."""

    def _close(self) -> None:
        """Release resources (called at most once)."""

    def _process(self, inputs: Mapping[str, Batch]) -> Mapping[str, Batch]:
        """Default: one input port -> ``_process_batch`` -> the one output port (or nothing, for sinks)."""
        if not inputs:
            return {}
        if len(inputs) != 1:
            raise NotImplementedError(f"{type(self).__name__} has several inputs: override _process")
        result = self._process_batch(next(iter(inputs.values())))
        if result is None or not self.out_ports:
            return {}
        if len(self.out_ports) != 1:
            raise NotImplementedError(f"{type(self).__name__} has several outputs: override _process")
        return {next(iter(self.out_ports)): result}

    def _process_batch(self, batch: Batch) -> Batch | None:
        raise NotImplementedError(f"{type(self).__name__} implements neither _process nor _process_batch")

    def _poll(self) -> Mapping[str, Batch] | Batch | None:
        raise NotImplementedError(f"{type(self).__name__} is not a source (no _poll)")

    def _flush(self) -> Mapping[str, Batch]:
        return {}

    def _snapshot(self) -> Any:
        return None

    # ---- internals -----------------------------------------------------------------
    def _ready(self, what: str) -> None:
        if self._closed:
            raise StageError(f"stage {self.stage_id!r}: {what}() after close()", self.stage_id)
        if not self._opened:
            self.open()

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except StageError as exc:
            if exc.stage_id is None:
                exc.stage_id = self.stage_id
            self.counters.errors += 1
            raise
        except Exception as exc:
            self.counters.errors += 1
            plugin = f" ({self.context.plugin})" if self.context.plugin else ""
            raise StageError(f"stage {self.stage_id!r}{plugin}: {what} failed: {type(exc).__name__}: {exc}",
                             self.stage_id) from exc

    def _outputs(self, out: Any, what: str) -> dict[str, Batch]:
        if out is None:
            out = {}
        if not isinstance(out, Mapping):
            raise StageError(f"stage {self.stage_id!r}: {what} returned {type(out).__name__}, "
                             f"expected {{port: Batch}}", self.stage_id)
        result: dict[str, Batch] = {}
        for port, batch in out.items():
            if port not in self.out_ports:
                raise StageError(f"stage {self.stage_id!r}: {what} produced unknown output port {port!r}; "
                                 f"ports: {sorted(self.out_ports)}", self.stage_id)
            if not isinstance(batch, Batch):
                raise StageError(f"stage {self.stage_id!r}: output {port!r} is a {type(batch).__name__}, "
                                 f"not a Batch", self.stage_id)
            result[port] = batch
            self.counters.batches_out += 1
            self.counters.samples_out += len(batch)
        return result
