"""The segments stage gives the same rows, to the bit, however its input is split into batches (issue 13 item 5).

The input is a simulated drive's road (truth elevation, distance, speed, stroke rate) with what a
real stream carries: no GPS position before the first fix, a 10 Hz position in between, a stretch
where every other sample is missing (the sample period changes), and a dropout flagged as a gap.
Before the fix the stage took the sample period of the Eq. 2 IRI from the last 200 samples of its
buffer, which ends wherever the current batch ends: ``iri_stroke`` changed with the split.
"""

from __future__ import annotations

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from roadstream.core.batch import Batch  # noqa: E402
from roadstream.stages.segments import SegmentAnalysis  # noqa: E402

PARAMS = {"length_m": 30.0, "lead_in_m": 10.0, "uncertainty_draws": 4}


def _drive() -> Batch:
    from roadstream.scenarios import get_scenario, simulate

    d = simulate(get_scenario("P2"), seed=5, duration_s=36.0)
    n = d.t_ns.size
    tr = d.truth
    # GPS: NaN before the first fix at 1.3 s, then the 10 Hz fixes held between them (as the resampler's grid)
    lat = 48.137 + tr["distance"] * 9e-6
    lon = 11.575 + tr["distance"] * 1.3e-5
    held = (np.arange(n) // 10) * 10
    lat, lon = lat[held], lon[held]
    lat[:130] = lon[:130] = np.nan
    cols = {"elevation": tr["elevation"], "sigma": np.full(n, 1e-3), "distance": tr["distance"],
            "speed": tr["speed"], "stroke_rate": tr["vs"] - tr["vu"], "latitude": lat, "longitude": lon,
            "gap": np.zeros(n)}
    keep = np.ones(n, bool)
    keep[1200:2000:2] = False  # 50 Hz for 8 s: the sample period changes inside the stream
    keep[2600:2750] = False  # a 1.5 s dropout ...
    cols["gap"][2750] = 1.0  # ... flagged on the first sample after it
    return Batch(d.t_ns[keep], {c: a[keep] for c, a in cols.items()})


DRIVE = None


def drive() -> Batch:
    global DRIVE
    if DRIVE is None:
        DRIVE = _drive()
    return DRIVE


def run(parts: list[Batch]) -> Batch:
    s = SegmentAnalysis(PARAMS)
    outs = [s.process({"in": b}).get("out") for b in parts]
    outs.append(s.flush().get("out"))
    return Batch.concat([o for o in outs if o is not None and len(o)])


def split(b: Batch, cuts: list[int]) -> list[Batch]:
    edges = [0, *sorted(set(cuts)), len(b)]
    return [b.slice(a, c) for a, c in zip(edges[:-1], edges[1:], strict=True)]


def same(a: Batch, b: Batch) -> bool:
    return (a.columns == b.columns and np.array_equal(a.t_ns, b.t_ns)
            and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a.columns))


REF: list[Batch] = []


def reference() -> Batch:
    if not REF:
        REF.append(run([drive()]))
    return REF[0]


def test_the_reference_has_positions_events_and_a_gap():
    ref = reference()
    assert len(ref) >= 10
    assert np.isfinite(ref["start_lat"][0]) and np.isfinite(ref["end_lat"]).all()
    assert np.any(ref["flags"].astype(int) & 2)  # the gap
    assert np.isfinite(ref["iri_stroke"]).sum() >= len(ref) - 1


def test_the_old_buffer_tail_period_differs_from_one_pass():
    """The finding: one cut inside the 50 Hz stretch changed iri_stroke (kept as the regression case)."""
    b = drive()
    assert same(run(split(b, [1500])), reference())
    assert same(run(split(b, [1000, 1010, 1700])), reference())


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(min_value=1, max_value=3300), min_size=0, max_size=60))
def test_any_split_gives_the_same_segments_to_the_bit(cuts):
    b = drive()
    cuts = [c for c in cuts if c < len(b)]
    assert same(run(split(b, cuts)), reference())


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(min_value=1, max_value=7))
def test_one_sample_batches_around_segment_ends(width):
    """Small batches everywhere (the live case): every segment end falls between two batches at some point."""
    b = drive()
    assert same(run(split(b, list(range(width, len(b), width)))), reference())
