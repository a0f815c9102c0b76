"""The conformance suite of the Stage contract, for any Stage class (river's ``check_estimator``).

A third-party plugin author runs it from their own tests::

    from roadstream.testing import check_stage

    def test_my_stage_conforms(tmp_path):
        check_stage(MyStage, work_dir=tmp_path)

Hooks a stage provides (see :class:`roadstream.core.stage.Stage`):

* ``example_input()`` (operators and sinks);
* ``example_params()`` (optional; relative paths resolve inside the work directory, so a stage
  that writes a file writes it there);
* ``conformance_setup(work_dir)`` (optional classmethod; writes the files a stage reads, e.g. a
  recording for a source), called before each instance is built;
* ``conformance_feed(stage)`` (optional classmethod; a source fed from outside, a bus or a
  subscription, gets its traffic here, right after ``open()``: e.g. frames sent on a python-can
  virtual bus, or samples put on the session ``stage.context.zenoh_session()`` returns). Every
  instance is fed the same traffic, from its start;
* ``conformance_live`` (optional, default False): the source reads a live medium whose past is
  gone when it restarts (a bus, a subscription); its snapshot carries counters only. The resume
  check then compares a resumed instance with a fresh one fed the same traffic, instead of with
  the continuation of the first;
* ``conformance_skip`` (a reason, for stages that need a device no fake stands in for).

Zenoh: each instance gets its own :class:`~roadstream.testing.fakes.FakeZenohSession` as
``context.zenoh_session()`` (in-process, synchronous delivery: no network, no timing), unless
``check_stage(..., zenoh_session=factory)`` passes another factory (one call per instance).

The checks (each also callable alone):

* :func:`check_docs`: the class has its own docstring; Params is a frozen dataclass whose every
  field has a ``doc``;
* :func:`check_no_mutation`: ``process`` does not mutate its input; a source's emitted batch is
  not changed by later polls;
* :func:`check_resume`: the snapshot pickles, later processing does not alter it, and a stage
  resumed from it continues bit-identically;
* :func:`check_chunking`: chunked processing (plus ``flush``) equals one pass; for sources, the
  stream does not depend on the batch size.

Each raises :class:`AssertionError` naming the stage and what differs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import pickle
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.clock import FastClock
from roadstream.core.params import NoParams, build_params
from roadstream.core.stage import Stage, StageContext

__all__ = ["CHECKS", "StageSkipped", "assert_same", "check_chunking", "check_docs", "check_no_mutation",
           "check_resume", "check_stage", "maker", "split"]

_counter = itertools.count()


class StageSkipped(Exception):
    """The stage declares ``conformance_skip`` (the reason is the message)."""


def _default_vehicle() -> Path:
    from roadstream.resources import config_dir

    return config_dir() / "vehicle.yaml"


class _Maker:
    """Builds fresh, opened (and fed) instances of one stage class in their own work directories."""

    def __init__(self, cls: type[Stage], work_dir: Path, vehicle_params: Path | None,
                 zenoh_session: Callable[[], Any] | None = None) -> None:
        self.cls, self.work_dir, self.vehicle_params = cls, Path(work_dir), vehicle_params
        self.zenoh_session = zenoh_session if zenoh_session is not None else _fake_session
        self.opened: list[Stage] = []
        self.sessions: list[Any] = []

    def _session_provider(self) -> Callable[[], Any]:
        box: list[Any] = []

        def provide() -> Any:  # opened on first use, as the runtime's shared session is
            if not box:
                box.append(self.zenoh_session())
                self.sessions.append(box[0])
            return box[0]
        return provide

    def __call__(self, state: Any = None, batch_samples: int = 64) -> Stage:
        work = self.work_dir / f"s{next(_counter)}"
        work.mkdir(parents=True)
        setup = getattr(self.cls, "conformance_setup", None)
        if setup is not None:
            setup(work)
        ctx = StageContext(stage_id="under_test", plugin=self.cls.__name__, vehicle_id="conformance",
                           vehicle_params_path=self.vehicle_params, clock=FastClock(), base_dir=work,
                           batch_replay_samples=batch_samples, zenoh_provider=self._session_provider())
        params = build_params(self.cls.Params, self.cls.example_params(), "under_test", work)
        stage = self.cls(params, resume_state=state, context=ctx)
        self.opened.append(stage)
        stage.open()
        feed = getattr(self.cls, "conformance_feed", None)
        if feed is not None:
            feed(stage)
        return stage

    def close_all(self) -> None:
        """Close every instance made, then their sessions (a close error is not what these checks are about)."""
        for closable in [*self.opened, *self.sessions]:
            with contextlib.suppress(Exception):
                closable.close()
        self.opened.clear()
        self.sessions.clear()


def _fake_session() -> Any:
    from roadstream.testing.fakes import FakeZenohSession

    return FakeZenohSession()


def _example(cls: type[Stage]) -> dict[str, Batch]:
    ex = cls.example_input()
    assert ex is not None, f"{cls.__name__}: operators and sinks must implement the classmethod example_input()"
    ex = dict(ex)
    assert ex and all(isinstance(b, Batch) and len(b) >= 4 for b in ex.values()), \
        f"{cls.__name__}: example_input() must return {{port: Batch}} with at least 4 samples per port"
    return ex


def _deep_copy(inputs: Mapping[str, Batch]) -> dict[str, Batch]:
    return {p: Batch(b.t_ns.copy(), {k: v.copy() for k, v in b.data.items()}, dict(b.meta))
            for p, b in inputs.items()}


def split(inputs: Mapping[str, Batch], sizes: Iterable[int] = (1, 3, 7, 16, 33)) -> list[dict[str, Batch]]:
    """Cut each port's batch at the same sizes in turn; steps where a port has nothing omit it."""
    steps: list[dict[str, Batch]] = []
    starts = {p: 0 for p in inputs}
    for size in itertools.cycle(tuple(sizes)):
        step = {}
        for p, b in inputs.items():
            if starts[p] < len(b):
                stop = min(len(b), starts[p] + size)
                step[p] = b.slice(starts[p], stop)
                starts[p] = stop
        if not step:
            return steps
        steps.append(step)
    raise AssertionError("unreachable")  # pragma: no cover


def _halves(inputs: Mapping[str, Batch]) -> tuple[dict[str, Batch], dict[str, Batch]]:
    first = {p: b.slice(0, len(b) // 2) for p, b in inputs.items()}
    second = {p: b.slice(len(b) // 2, len(b)) for p, b in inputs.items()}
    return first, second


def _collect(outs: Iterable[Mapping[str, Batch]]) -> dict[str, Batch]:
    per_port: dict[str, list[Batch]] = {}
    for out in outs:
        for p, b in out.items():
            if len(b):
                per_port.setdefault(p, []).append(b)
    return {p: Batch.concat(bs) for p, bs in per_port.items()}


def assert_same(a: Mapping[str, Batch], b: Mapping[str, Batch], what: str) -> None:
    """Two ``{port: Batch}`` results are bit-identical (NaN equal to NaN)."""
    assert sorted(a) == sorted(b), f"{what}: output ports differ: {sorted(a)} vs {sorted(b)}"
    for p in a:
        assert a[p].columns == b[p].columns, f"{what}: port {p!r} columns {a[p].columns} vs {b[p].columns}"
        assert np.array_equal(a[p].t_ns, b[p].t_ns), f"{what}: port {p!r} times differ"
        for c in a[p].columns:
            assert np.array_equal(a[p][c], b[p][c], equal_nan=True), f"{what}: port {p!r} column {c!r} differs"


def _run_steps(stage: Stage, steps: Iterable[Mapping[str, Batch]], flush: bool = True) -> dict[str, Batch]:
    outs = [stage.process(s) for s in steps]
    if flush:
        outs.append(stage.flush())
    return _collect(outs)


def _poll_n(stage: Stage, n: int) -> list[dict[str, Batch]]:
    outs = []
    for _ in range(n):
        o = stage.poll()
        if o is None:
            break
        outs.append(o)
    return outs


def _is_source(make: _Maker) -> bool:
    probe = make()
    return probe.role(probe.params) == "source"


def check_docs(cls: type[Stage]) -> None:
    """The class has its own docstring; Params is a frozen dataclass and every field has a ``doc``."""
    assert (cls.__dict__.get("__doc__") or "").strip(), f"{cls.__name__} has no docstring"
    if cls.Params is not NoParams:
        dc_params = getattr(cls.Params, "__dataclass_params__", None)  # set by @dataclass
        assert dataclasses.is_dataclass(cls.Params) and dc_params is not None and dc_params.frozen, \
            f"{cls.__name__}.Params must be a frozen dataclass"
        missing = [f.name for f in dataclasses.fields(cls.Params) if not f.metadata.get("doc")]
        assert not missing, f"{cls.__name__}.Params fields without metadata['doc']: {missing}"


def check_no_mutation(make: _Maker) -> None:
    """``process`` leaves its input untouched; a source's emitted batch is not changed by later polls."""
    cls = make.cls
    if _is_source(make):
        src = make()
        first = _poll_n(src, 1)
        assert first, f"{cls.__name__}: the source emitted nothing"
        kept = _deep_copy(first[0])
        _poll_n(src, 5)
        assert_same(kept, first[0], f"{cls.__name__}: a batch already emitted was changed by later polls")
        return
    ex = _example(cls)
    kept = _deep_copy(ex)
    make().process(ex)
    assert_same(kept, ex, f"{cls.__name__}: process() mutated its input")


def check_resume(make: _Maker) -> None:
    """The snapshot pickles, is not altered by later processing, and resumes bit-identically."""
    cls = make.cls
    a = make()
    if a.role(a.params) == "source":
        _poll_n(a, 3)
        snap = a.snapshot()
        frozen = pickle.dumps(snap)
        rest_a = _collect(_poll_n(a, 4))
        assert pickle.dumps(snap) == frozen, f"{cls.__name__}: the snapshot changed when the stage went on"
        b = make(state=pickle.loads(frozen))
        if getattr(cls, "conformance_live", False):
            # a live medium: what the source missed while down is gone, so a resumed instance
            # reads the traffic as a fresh one does
            assert_same(_collect(_poll_n(make(), 4)), _collect(_poll_n(b, 4)),
                        f"{cls.__name__}: resumed live source vs a fresh one")
        else:
            assert_same(rest_a, _collect(_poll_n(b, 4)), f"{cls.__name__}: resumed source")
        return
    first, second = _halves(_example(cls))
    a.process(first)
    snap = a.snapshot()
    frozen = pickle.dumps(snap)
    out_a = _run_steps(a, [second])
    assert pickle.dumps(snap) == frozen, \
        f"{cls.__name__}: the snapshot changed when the stage went on (copy your arrays)"
    b = make(state=pickle.loads(frozen))
    assert_same(out_a, _run_steps(b, [second]), f"{cls.__name__}: resumed stage")


def check_chunking(make: _Maker) -> None:
    """Chunked processing plus flush equals one pass; a source's stream does not depend on its batch size."""
    cls = make.cls
    if _is_source(make):
        small = _collect(_poll_n(make(batch_samples=7), 60))
        large = _collect(_poll_n(make(batch_samples=500), 2))
        common = set(small) & set(large)
        assert common, f"{cls.__name__}: the source emitted nothing"
        for p in common:
            n = min(len(small[p]), len(large[p]))
            assert n > 0, f"{cls.__name__}: port {p!r} emitted nothing"
            assert_same({p: small[p].slice(0, n)}, {p: large[p].slice(0, n)}, f"{cls.__name__}: source batch size")
        return
    ex = _example(cls)
    whole = _run_steps(make(), [ex])
    chunked = _run_steps(make(), split(ex))
    assert_same(whole, chunked, f"{cls.__name__}: chunked vs one pass")


CHECKS: dict[str, Callable[[_Maker], None]] = {
    "no_mutation": check_no_mutation,
    "resume": check_resume,
    "chunking": check_chunking,
}


def check_stage(cls: type[Stage], *, work_dir: str | Path | None = None, vehicle_params: str | Path | None = None,
                checks: Iterable[str] | None = None, zenoh_session: Callable[[], Any] | None = None) -> None:
    """Run the conformance checks on ``cls`` (all by default, or the named ones of :data:`CHECKS` plus
    ``"docs"``). ``work_dir``: where instances write (default: a temporary directory);
    ``vehicle_params``: the vehicle file the stages get (default: the packaged car);
    ``zenoh_session``: makes the session each instance gets as ``context.zenoh_session()`` (default:
    a new :class:`~roadstream.testing.fakes.FakeZenohSession`; it is closed with the instances).

    Raises :class:`StageSkipped` when the class sets ``conformance_skip``, AssertionError on a failure.
    """
    names = list(checks) if checks is not None else ["docs", *CHECKS]
    unknown = sorted(set(names) - set(CHECKS) - {"docs"})
    if unknown:
        raise ValueError(f"check_stage: unknown checks {unknown}; known: docs, {', '.join(CHECKS)}")
    if "docs" in names:
        check_docs(cls)
    if cls.conformance_skip:
        raise StageSkipped(f"{cls.__name__}: {cls.conformance_skip}")
    vp = Path(vehicle_params) if vehicle_params is not None else _default_vehicle()
    with tempfile.TemporaryDirectory(prefix="rs-conformance-") as tmp:
        make = _Maker(cls, Path(work_dir) if work_dir is not None else Path(tmp), vp, zenoh_session)
        try:
            for name in names:
                if name != "docs":
                    CHECKS[name](make)
        finally:
            make.close_all()


def maker(cls: type[Stage], work_dir: str | Path, vehicle_params: str | Path | None = None,
          zenoh_session: Callable[[], Any] | None = None) -> _Maker:
    """A factory of opened instances of ``cls`` (for a test that runs one check at a time; call
    ``close_all()`` on it when done)."""
    return _Maker(cls, Path(work_dir), Path(vehicle_params) if vehicle_params is not None else _default_vehicle(),
                  zenoh_session)
