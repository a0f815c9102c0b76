"""Each estimator stage alone gives the same output, bit for bit, however its input is split (issue 13 item 5).

The whole-graph property test (test_determinism_graph.py) covers config/replay.yaml end to end; this one
pins each stage on its own, so a split dependence is named by its stage: the resampler (its three ports cut
at the same random times), then narx, pasckf, arbiter (fusion mode, as in the replay graph), passthrough and
the fixed-lag smoother (short windows, so a split falls inside many); one port, cut at random rows, batches
of one row included. The input is a simulated P1 drive through the chain, computed once in one batch per
stage; every split must reproduce that stage's output exactly (times and the bytes of every column) and
leave the same state (snapshot). The arbiter's paper mode holds a missing PASCKF value across batches
(its own test below).
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from roadstream.core.batch import Batch  # noqa: E402
from roadstream.core.stage import StageContext  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
VEHICLE = REPO / "config" / "vehicle.yaml"
PROP = settings(max_examples=8, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def make(plugin: str, params: dict | None = None) -> Any:
    from roadstream.stages.arbiter import Arbiter
    from roadstream.stages.narx import Narx
    from roadstream.stages.pasckf import Pasckf
    from roadstream.stages.passthrough import Passthrough
    from roadstream.stages.resampler import Resampler
    from roadstream.stages.smoother import Smoother

    cls = {"resampler": Resampler, "narx": Narx, "pasckf": Pasckf, "arbiter": Arbiter,
           "passthrough": Passthrough, "smoother": Smoother}[plugin]
    st_ = cls(params or {}, context=StageContext(stage_id=plugin, plugin=plugin, vehicle_params_path=VEHICLE,
                                                 base_dir=REPO))
    st_.open()
    return st_


def same(a: Batch | None, b: Batch | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if a.columns != b.columns or a.t_ns.tobytes() != b.t_ns.tobytes():
        return False
    return all(np.ascontiguousarray(a[c]).tobytes() == np.ascontiguousarray(b[c]).tobytes() for c in a.columns)


def _concat(parts: list[Batch | None]) -> Batch | None:
    parts = [p for p in parts if p is not None and len(p)]
    return Batch.concat(parts) if parts else None


def feed(stage: Any, pieces: list[dict[str, Batch]]) -> tuple[Batch | None, Any]:
    out = [stage.process(p).get("out") for p in pieces]
    out.append(stage.flush().get("out"))
    return _concat(out), stage.snapshot().state


def first_difference(u: Any, v: Any, path: str = "state") -> str | None:
    """Where two snapshots' states differ (arrays by their bytes, dataclasses field by field), None if nowhere."""
    if type(u) is not type(v):
        return f"{path}: {type(u).__name__} != {type(v).__name__}"
    if dataclasses.is_dataclass(u):
        return next((d for f in dataclasses.fields(u)
                     if (d := first_difference(getattr(u, f.name), getattr(v, f.name), f"{path}.{f.name}"))), None)
    if isinstance(u, dict):
        if sorted(map(str, u)) != sorted(map(str, v)):  # the order of a dict's keys is no state
            return f"{path}: keys {sorted(map(str, u))} != {sorted(map(str, v))}"
        return next((d for k in u if (d := first_difference(u[k], v[k], f"{path}[{k!r}]"))), None)
    if isinstance(u, (list, tuple)):
        if len(u) != len(v):
            return f"{path}: length {len(u)} != {len(v)}"
        return next((d for i, (a, b) in enumerate(zip(u, v, strict=True))
                     if (d := first_difference(a, b, f"{path}[{i}]"))), None)
    if isinstance(u, np.ndarray):
        ok = u.dtype == v.dtype and u.shape == v.shape and np.ascontiguousarray(u).tobytes() == \
            np.ascontiguousarray(v).tobytes()
        return None if ok else f"{path}: arrays differ ({u.dtype}{u.shape} vs {v.dtype}{v.shape})"
    if isinstance(u, Batch):
        return None if same(u, v) else f"{path}: batches differ"
    if isinstance(u, float) and math.isnan(u) and math.isnan(v):
        return None
    if hasattr(u, "__dict__") and not isinstance(u, type):
        return first_difference(vars(u), vars(v), path)
    return None if pickle.dumps(u) == pickle.dumps(v) else f"{path}: {u!r:.80} != {v!r:.80}"


@pytest.fixture(scope="module")
def chain() -> dict[str, Any]:
    """The drive's resampler input, and each stage's input and output in one batch."""
    from roadstream.stages.synthetic import SyntheticSource

    src = SyntheticSource({"scenario": "P1", "seed": 11, "duration_s": 25.0},
                          context=StageContext(stage_id="src", batch_replay_samples=100_000))
    src.open()
    polls: dict[str, list[Batch]] = {}
    while (out := src.poll()) is not None:
        for port, b in out.items():
            polls.setdefault(port, []).append(b)
    raw = {p: Batch.concat(polls[p]) for p in ("suspension", "speed", "gps")}
    res: dict[str, Any] = {"raw": raw}
    res["resampler"] = feed(make("resampler"), [raw])
    x = res["resampler"][0]
    for plugin in ("narx", "pasckf", "arbiter"):
        res[f"{plugin}_in"] = x
        res[plugin] = feed(make(plugin, PARAMS.get(plugin)), [{"in": x}])
        x = res[plugin][0]
    res["passthrough_in"] = res["smoother_in"] = res["narx_in"]
    res["passthrough"] = feed(make("passthrough"), [{"in": res["narx_in"]}])
    res["smoother"] = feed(make("smoother", SMOOTHER), [{"in": res["narx_in"]}])
    return res


def test_the_chain_carries_estimates(chain):
    for plugin in ("resampler", "narx", "pasckf", "arbiter", "passthrough", "smoother"):
        out = chain[plugin][0]
        assert out is not None and len(out) > 1000, plugin
    assert np.isfinite(chain["arbiter"][0]["iri"] if "iri" in chain["arbiter"][0].columns
                       else chain["arbiter"][0][chain["arbiter"][0].columns[0]]).any()


def _row_pieces(b: Batch, fracs: list[float], ones: int) -> list[dict[str, Batch]]:
    n = len(b)
    cuts = sorted({int(f * n) for f in fracs} | ({*range(int(fracs[0] * n), min(n, int(fracs[0] * n) + ones))}
                                                 if fracs else set()))
    edges = [0, *[c for c in cuts if 0 < c < n], n]
    return [{"in": b.slice(a, z)} for a, z in zip(edges[:-1], edges[1:], strict=True)]


SMOOTHER = {"lag_s": 4.0, "block_s": 3.0, "bias": "none", "class_source": "fixed"}  # short windows: many blocks
PARAMS = {"smoother": SMOOTHER, "arbiter": {"mode": "fusion"}}  # fusion: config/replay.yaml's (paper: below)
CUTS = st.lists(st.floats(0.0, 1.0), min_size=1, max_size=25)


@pytest.mark.parametrize("plugin", ["narx", "pasckf", "arbiter", "passthrough", "smoother"])
@PROP
@given(fracs=CUTS, ones=st.integers(0, 30))
def test_one_port_stages_do_not_depend_on_the_split(chain, plugin, fracs, ones):
    ref_out, ref_state = chain[plugin]
    out, state = feed(make(plugin, PARAMS.get(plugin)), _row_pieces(chain[f"{plugin}_in"], fracs, ones))
    assert same(out, ref_out), plugin
    assert first_difference(state, ref_state) is None, first_difference(state, ref_state)


@PROP
@given(fracs=CUTS)
def test_the_resampler_does_not_depend_on_the_split(chain, fracs):
    raw = chain["raw"]
    t0 = min(int(b.t_ns[0]) for b in raw.values())
    t1 = max(int(b.t_ns[-1]) for b in raw.values()) + 1
    times = sorted({t0 + int(f * (t1 - t0)) for f in fracs})
    edges = [t0, *times, t1]
    pieces = []
    for a, z in zip(edges[:-1], edges[1:], strict=True):
        piece = {}
        for port, b in raw.items():
            i0, i1 = np.searchsorted(b.t_ns, [a, z])
            piece[port] = b.slice(int(i0), int(i1))
        pieces.append(piece)
    out, state = feed(make("resampler"), pieces)
    ref_out, ref_state = chain["resampler"]
    assert same(out, ref_out)
    assert first_difference(state, ref_state) is None, first_difference(state, ref_state)


def _with_missing_pasckf(b: Batch, a: int, z: int) -> Batch:
    cols = dict(b.data)
    zp = cols["pasckf_elevation"].copy()
    zp[a:z] = np.nan
    cols["pasckf_elevation"] = zp
    return Batch(b.t_ns, cols, b.meta)


def test_paper_mode_does_not_depend_on_a_split_inside_missing_pasckf_values(chain):
    """100 missing PASCKF samples, the batch boundary in the middle of them. Before the kernel carried the last
    valid value across batches (ArbiterLanes.hp_last), 872 of the 901 rows after the run differed, by up to 7.7 mm."""
    x = _with_missing_pasckf(chain["arbiter_in"], 1500, 1600)
    whole, _ = feed(make("arbiter", {"mode": "paper"}), [{"in": x}])
    split, _ = feed(make("arbiter", {"mode": "paper"}), [{"in": x.slice(0, 1550)}, {"in": x.slice(1550, len(x))}])
    assert same(whole, split)
    for cut in (1500, 1501, 1599, 1600):  # the run's edges too
        again, _ = feed(make("arbiter", {"mode": "paper"}), [{"in": x.slice(0, cut)}, {"in": x.slice(cut, len(x))}])
        assert same(whole, again), cut


def test_fusion_mode_does_not_depend_on_a_split_inside_missing_pasckf_values(chain):
    x = _with_missing_pasckf(chain["arbiter_in"], 1500, 1600)
    whole, s1 = feed(make("arbiter", {"mode": "fusion"}), [{"in": x}])
    split, s2 = feed(make("arbiter", {"mode": "fusion"}), [{"in": x.slice(0, 1550)}, {"in": x.slice(1550, len(x))}])
    assert same(whole, split) and first_difference(s1, s2) is None
