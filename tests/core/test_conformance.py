"""One conformance suite over every registered plugin (built-ins and entry points) that imports.

Hooks a plugin provides (see :class:`roadstream.core.stage.Stage`): ``example_input()``
(operators and sinks), ``example_params()`` (optional), ``conformance_skip`` (a reason, for
stages that open devices or sessions). Checks:

* the class has its own docstring; every Params field has a ``doc``;
* ``process`` does not mutate its input;
* the snapshot pickles, and later processing does not alter it;
* a stage resumed from a (pickled) snapshot continues bit-identically;
* chunked processing (plus ``flush``) equals one pass; for sources: the stream does not
  depend on the batch size, and an emitted batch is not changed by later polls.
"""

from __future__ import annotations


import dataclasses
import itertools
import pickle
from pathlib import Path
from typing import Mapping

import numpy as np
import pytest

from core_helpers import VEHICLE_YAML
from roadstream.core.batch import Batch
from roadstream.core.clock import FastClock
from roadstream.core.params import NoParams, build_params
from roadstream.core.registry import list_plugins
from roadstream.core.stage import Stage, StageContext

PLUGINS = list_plugins()
IDS = [p.name for p in PLUGINS]
_counter = itertools.count()


def plugin_class(info) -> type[Stage]:
    if info.cls is None:
        pytest.skip(f"does not import: {info.error}")
    if info.cls.conformance_skip:
        pytest.skip(f"{info.name}: {info.cls.conformance_skip}")
    return info.cls


def make(cls: type[Stage], tmp_path: Path, state=None, batch_samples: int = 64) -> Stage:
    work = tmp_path / f"s{next(_counter)}"
    work.mkdir()
    ctx = StageContext(stage_id="under_test", plugin=cls.__name__, vehicle_id="conformance",
                       vehicle_params_path=VEHICLE_YAML, clock=FastClock(), base_dir=work,
                       batch_replay_samples=batch_samples)
    params = build_params(cls.Params, cls.example_params(), "under_test", work)
    stage = cls(params, resume_state=state, context=ctx)
    stage.open()
    return stage


def example(cls: type[Stage]) -> dict[str, Batch]:
    ex = cls.example_input()
    assert ex is not None, f"{cls.__name__}: operators and sinks must implement the classmethod example_input()"
    ex = dict(ex)
    assert ex and all(isinstance(b, Batch) and len(b) >= 4 for b in ex.values()), \
        "example_input() must return {port: Batch} with at least 4 samples per port"
    return ex


def deep_copy(inputs: Mapping[str, Batch]) -> dict[str, Batch]:
    return {p: Batch(b.t_ns.copy(), {k: v.copy() for k, v in b.data.items()}, dict(b.meta))
            for p, b in inputs.items()}


def split(inputs: Mapping[str, Batch], sizes=(1, 3, 7, 16, 33)) -> list[dict[str, Batch]]:
    """Cut each port's batch at the same fractions; steps where a port has nothing omit it."""
    steps: list[dict[str, Batch]] = []
    starts = {p: 0 for p in inputs}
    for size in itertools.cycle(sizes):
        step = {}
        for p, b in inputs.items():
            if starts[p] < len(b):
                stop = min(len(b), starts[p] + size)
                step[p] = b.slice(starts[p], stop)
                starts[p] = stop
        if not step:
            return steps
        steps.append(step)


def halves(inputs: Mapping[str, Batch]) -> tuple[dict[str, Batch], dict[str, Batch]]:
    first = {p: b.slice(0, len(b) // 2) for p, b in inputs.items()}
    second = {p: b.slice(len(b) // 2, len(b)) for p, b in inputs.items()}
    return first, second


def collect(outs: list[dict[str, Batch]]) -> dict[str, Batch]:
    per_port: dict[str, list[Batch]] = {}
    for out in outs:
        for p, b in out.items():
            if len(b):
                per_port.setdefault(p, []).append(b)
    return {p: Batch.concat(bs) for p, bs in per_port.items()}


def assert_same(a: dict[str, Batch], b: dict[str, Batch], what: str) -> None:
    assert sorted(a) == sorted(b), f"{what}: output ports differ: {sorted(a)} vs {sorted(b)}"
    for p in a:
        assert a[p].columns == b[p].columns, f"{what}: port {p!r} columns {a[p].columns} vs {b[p].columns}"
        assert np.array_equal(a[p].t_ns, b[p].t_ns), f"{what}: port {p!r} times differ"
        for c in a[p].columns:
            assert np.array_equal(a[p][c], b[p][c], equal_nan=True), f"{what}: port {p!r} column {c!r} differs"


def run_steps(stage: Stage, steps: list[dict[str, Batch]], flush: bool = True) -> dict[str, Batch]:
    outs = [stage.process(s) for s in steps]
    if flush:
        outs.append(stage.flush())
    return collect(outs)


def poll_n(stage: Stage, n: int) -> list[dict[str, Batch]]:
    outs = []
    for _ in range(n):
        o = stage.poll()
        if o is None:
            break
        outs.append(o)
    return outs


@pytest.mark.parametrize("info", PLUGINS, ids=IDS)
def test_docstrings(info):
    if info.cls is None:
        pytest.skip(f"does not import: {info.error}")
    cls = info.cls
    assert (cls.__dict__.get("__doc__") or "").strip(), f"{cls.__name__} has no docstring"
    if cls.Params is not NoParams:
        assert dataclasses.is_dataclass(cls.Params) and cls.Params.__dataclass_params__.frozen, \
            f"{cls.__name__}.Params must be a frozen dataclass"
        missing = [f.name for f in dataclasses.fields(cls.Params) if not f.metadata.get("doc")]
        assert not missing, f"{cls.__name__}.Params fields without metadata['doc']: {missing}"


@pytest.mark.parametrize("info", PLUGINS, ids=IDS)
def test_process_does_not_mutate_its_input(info, tmp_path):
    cls = plugin_class(info)
    if cls.role(make(cls, tmp_path).params) == "source":
        src = make(cls, tmp_path)
        first = poll_n(src, 1)
        assert first, f"{info.name}: the source emitted nothing"
        kept = deep_copy(first[0])
        poll_n(src, 5)
        assert_same(kept, first[0], "a batch already emitted was changed by later polls")
        return
    ex = example(cls)
    kept = deep_copy(ex)
    make(cls, tmp_path).process(ex)
    assert_same(kept, ex, "process() mutated its input")


@pytest.mark.parametrize("info", PLUGINS, ids=IDS)
def test_snapshot_pickles_and_resumes_bit_identically(info, tmp_path):
    cls = plugin_class(info)
    a = make(cls, tmp_path)
    if a.role(a.params) == "source":
        poll_n(a, 3)
        snap = a.snapshot()
        frozen = pickle.dumps(snap)
        rest_a = collect(poll_n(a, 4))
        assert pickle.dumps(snap) == frozen, "the snapshot changed when the stage went on"
        b = make(cls, tmp_path, state=pickle.loads(frozen))
        assert_same(rest_a, collect(poll_n(b, 4)), "resumed source")
        return
    first, second = halves(example(cls))
    a.process(first)
    snap = a.snapshot()
    frozen = pickle.dumps(snap)
    out_a = run_steps(a, [second])
    assert pickle.dumps(snap) == frozen, "the snapshot changed when the stage went on (copy your arrays)"
    b = make(cls, tmp_path, state=pickle.loads(frozen))
    assert_same(out_a, run_steps(b, [second]), "resumed stage")


@pytest.mark.parametrize("info", PLUGINS, ids=IDS)
def test_chunked_equals_one_pass(info, tmp_path):
    cls = plugin_class(info)
    probe = make(cls, tmp_path)
    if probe.role(probe.params) == "source":
        small = collect(poll_n(make(cls, tmp_path, batch_samples=7), 60))
        large = collect(poll_n(make(cls, tmp_path, batch_samples=500), 2))
        for p in set(small) & set(large):
            n = min(len(small[p]), len(large[p]))
            assert n > 0
            assert_same({p: small[p].slice(0, n)}, {p: large[p].slice(0, n)}, "source batch size")
        return
    ex = example(cls)
    whole = run_steps(make(cls, tmp_path), [ex])
    chunked = run_steps(make(cls, tmp_path), split(ex))
    assert_same(whole, chunked, "chunked vs one pass")


def test_the_suite_covers_the_testing_plugins():
    names = {p.name for p in PLUGINS if p.cls is not None}
    assert {"testing.counter", "testing.iir", "testing.merge", "testing.collect", "passthrough"} <= names



