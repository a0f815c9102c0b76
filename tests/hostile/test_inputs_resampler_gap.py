"""A time gap of 1e8 samples made the resampler build the whole grid (5 GB): a gap beyond ``max_gap_s``
restarts the grid after it, flagged (issue 13, item 2)."""

from __future__ import annotations

import resource

import numpy as np
import pytest

try:
    from inputs_helpers import memory_cap
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import memory_cap  # type: ignore

from roadstream.core.batch import Batch
from roadstream.stages.resampler import Resampler

MS = 1_000_000
GAP = 10**8 * 10 * MS  # 1e8 samples at 100 Hz (about 11.6 days)


def _susp(t: np.ndarray) -> Batch:
    f = np.sin(2 * np.pi * 1.3 * t / 1e9)
    return Batch(t.astype(np.int64), {"acc_sprung": f, "acc_unsprung": 2 * f})


def _speed(t: np.ndarray, v: float = 10.0) -> Batch:
    return Batch(t.astype(np.int64), {"speed": np.full(t.size, v)})


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@pytest.mark.parametrize("chunked", [False, True], ids=["one-batch", "gap-between-batches"])
def test_resampler_gap_of_1e8_samples_is_bounded(chunked: bool) -> None:
    before = np.arange(300) * 10 * MS
    after = GAP + np.arange(300) * 10 * MS
    t = np.concatenate([before, after])
    sp = np.concatenate([np.arange(0, 3000, 20) * MS, GAP + np.arange(0, 3000, 20) * MS])
    r = Resampler()
    rss0 = _rss_mb()
    with memory_cap(1 << 30):  # the dense grid of the gap: 1e8 points x 15 arrays (12 GB)
        if chunked:
            outs = [r.process({"suspension": _susp(before), "speed": _speed(sp[:150])}).get("out"),
                    r.process({"suspension": _susp(after), "speed": _speed(sp[150:])}).get("out")]
        else:
            outs = [r.process({"suspension": _susp(t), "speed": _speed(sp)}).get("out")]
        outs.append(r.flush().get("out"))
    out = Batch.concat([b for b in outs if b is not None and len(b)])
    assert _rss_mb() - rss0 < 200
    assert np.array_equal(out.t_ns, t)  # on-grid input: every sample, none invented in the gap
    first_after = int(np.searchsorted(out.t_ns, GAP))
    assert out["gap"][first_after] == 1.0 and out["gap"].sum() == 1.0  # flagged: the estimators reset
    assert r.issues["long_gaps"] == 1 and r.issues["gaps"] == 1
    # the distance still integrates the speed over the gap (10 m/s for GAP seconds)
    assert out["distance"][first_after] - out["distance"][first_after - 1] == pytest.approx(
        10.0 * (GAP - 2990 * MS) / 1e9, rel=1e-9)


def _run(r: Resampler, inputs: dict) -> Batch:
    out = [r.process(inputs).get("out"), r.flush().get("out")]
    return Batch.concat([b for b in out if b is not None])


def test_short_gaps_are_unchanged() -> None:
    """Below max_gap_s the old behaviour holds: not filled, flagged, distance integrated on the grid;
    above it (here 1 s) the same samples, flags and distance come out of the restarted grid."""
    t = np.concatenate([np.arange(100), np.arange(300, 400)]) * 10 * MS
    sp = np.arange(0, 4000, 20) * MS
    a, b = Resampler(), Resampler({"max_gap_s": 1.0})
    out_a = _run(a, {"suspension": _susp(t), "speed": _speed(sp)})
    out_b = _run(b, {"suspension": _susp(t), "speed": _speed(sp)})
    assert np.array_equal(out_a.t_ns, t) and np.array_equal(out_b.t_ns, t)
    assert np.array_equal(out_a["gap"], out_b["gap"]) and out_a["gap"].sum() == 1
    assert np.allclose(out_a["distance"], out_b["distance"], rtol=0, atol=1e-9)
    assert a.issues.get("long_gaps", 0) == 0 and b.issues["long_gaps"] == 1
