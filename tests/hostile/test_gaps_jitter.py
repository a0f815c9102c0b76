"""Gaps and jitter (issue 13, item 4): null accelerations and late samples on an independent truth.

One population car (tools/population: its own quarter car, road and sensors on the independent truth
path; a shared-evaluation seed, the held-out set is kept for tools/gap_study.py) through the shipped
replay graph, fed in 10 ms batches of arrival time by tools/gap_study.py's arrival source:

* 1 % of the suspension samples 25 ms late: merged in place inside the resampler's reorder window,
  so the estimate is bit-identical to the clean run's;
* 2 % null values per acceleration channel: the issue's target (at most 0.01 of fused in-band R^2
  lost) is NOT met on a car's first drive -- until the car is identified the inverse's double
  integration of a_u turns each fill error into a wheel velocity step (docs/RELIABILITY.md, "Gaps and
  jitter"); that test is an expected failure that turns into an error (strict) the day it is met. On a
  later drive, started on the car the first one stored, it is met (a test of its own).

And determinism: the resampler with null runs, time gaps and fills gives the same rows however its
input is cut, and so does the PASCKF stage with ``filled: inflate`` behind it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from roadstream.core.batch import Batch  # noqa: E402
from roadstream.stages.resampler import Resampler  # noqa: E402

MS = 1_000_000
SEED = 900_004  # shared evaluation set: a joint route (all five classes)
DURATION_S = 40.0


@pytest.fixture(scope="module")
def drive():
    gs = pytest.importorskip("tools.gap_study")
    truth, rec, plan, ratios = gs.make_drive(SEED, DURATION_S)
    return gs, truth, rec, plan, ratios


def _r2(gs, drive_, deg, overrides=None):
    from tools.population.drives import rng_for

    _gs, truth, rec, plan, ratios = drive_
    res = gs.run_graph(gs.recording_arrivals(rec, deg, rng_for(SEED, 77), 10.0), overrides)
    return res, gs.score(res, truth, plan.duration_s, ratios)


@pytest.fixture(scope="module")
def clean(drive):
    return _r2(drive[0], drive, None)


def test_late_samples_inside_the_reorder_window_change_nothing(drive, clean) -> None:
    gs = drive[0]
    res, sc = _r2(gs, drive, gs.Degradation(null=0.0, late=0.01, late_ms=25.0))
    assert res.resampler["out_of_order"] > 0 and res.resampler["late"] == 0  # they came late, none dropped
    assert res.estimate.equals(clean[0].estimate)
    assert sc["r2_fused"] == clean[1]["r2_fused"] and clean[1]["r2_fused"] > 0.9


@pytest.mark.xfail(
    strict=True,
    reason="issue 13 item 4 target not met: a null a_u costs the inverse's double "
    "integration a wheel-velocity step (docs/RELIABILITY.md, Gaps and jitter)",
)
def test_two_percent_null_and_one_percent_late_cost_at_most_0p01_of_r2(drive, clean) -> None:
    gs = drive[0]
    res, sc = _r2(gs, drive, gs.Degradation())
    assert res.resampler["filled"] > 0 and np.count_nonzero(res.estimate["filled"]) > 0
    assert clean[1]["r2_fused"] - sc["r2_fused"] <= 0.01


@pytest.fixture(scope="module")
def stored_graph(drive, tmp_path_factory):
    """A later drive's graph: the car first drove another plan (clean) and stored the car it identified."""
    gs = drive[0]
    graph, info = gs.stored_car_graph(SEED, DURATION_S, tmp_path_factory.mktemp("stored"))
    assert info["exit"] == 0 and info["stored"], info
    return graph


@pytest.fixture(scope="module")
def later(drive, stored_graph):
    """Clean and degraded runs of the later drive: {name: (result, scores)}."""
    from tools.population.drives import rng_for

    gs, truth, rec, plan, ratios = drive
    runs = {}
    for name, deg in (("clean", None), ("degraded", gs.Degradation())):
        res = gs.run_graph(gs.recording_arrivals(rec, deg, rng_for(SEED, 77), 10.0), None, stored_graph)
        runs[name] = (res, gs.score(res, truth, plan.duration_s, ratios))
    return runs


def test_on_a_later_drive_nulls_cost_a_small_fraction_of_what_they_cost_a_first_drive(later) -> None:
    """A vehicle's later drive starts on the car its earlier drive stored (vehicle_store, vehicle.start_from),
    so the complementary inverse is open from the first filled sample: on this car the first drive loses
    0.36 of fused R^2 to the degradation (0.986 -> 0.625, the strict xfail above), the later one 0.015."""
    res, sc = later["degraded"]
    assert res.resampler["filled"] > 0 and np.count_nonzero(res.estimate["filled"]) > 0
    assert later["clean"][1]["r2_fused"] > 0.95
    assert later["clean"][1]["r2_fused"] - sc["r2_fused"] <= 0.03


@pytest.mark.xfail(strict=True, reason="issue 13 item 4 target met on a later drive on 3 of 5 cars only "
                   "(tools/gap_study.py --later-drive: held-out losses -0.0002, 0.0084, -0.0056, 0.0124; this car "
                   "0.015): the 8 Hz complementary band leaves the fills' error above it")
def test_on_a_later_drive_two_percent_null_and_one_percent_late_cost_at_most_0p01_of_r2(later) -> None:
    assert later["clean"][1]["r2_fused"] - later["degraded"][1]["r2_fused"] <= 0.01


# ---- determinism --------------------------------------------------------------------------------
def _hostile_suspension(n: int = 3000, seed: int = 3) -> tuple[Batch, Batch]:
    """100 Hz, 4 ms off the grid: a 1.3 Hz + 11 Hz signal, 3 % null values per channel (runs of 1-7),
    rows missing (1-4 in a row) and one 0.5 s gap."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 10 * MS + 4 * MS
    f = lambda tt: np.sin(2 * np.pi * 1.3 * tt / 1e9) + 0.3 * np.sin(2 * np.pi * 11.0 * tt / 1e9)  # noqa: E731
    cols = {"acc_sprung": f(t), "acc_unsprung": 3 * f(t + 7 * MS)}
    for c in cols:
        for i in rng.choice(n - 10, size=n // 60, replace=False):
            cols[c][i : i + int(rng.integers(1, 8))] = np.nan
    keep = np.ones(n, bool)
    for i in rng.choice(n - 10, size=n // 100, replace=False):
        keep[i : i + int(rng.integers(1, 5))] = False
    keep[1500:1550] = False
    speed_t = np.arange(0, n * 10 + 20, 20) * MS
    return (
        Batch(t[keep], {c: v[keep] for c, v in cols.items()}),
        Batch(speed_t, {"speed": np.full(speed_t.size, 12.0)}),
    )


def _resample(susp: Batch, speed: Batch, cuts: list[int], params: dict | None = None) -> Batch:
    """The resampler over ``susp`` cut at ``cuts``, each piece with the speed samples up to its last time."""
    r = Resampler(params or {})
    out, j = [], 0
    edges = [0, *cuts, len(susp)]
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        j1 = int(np.searchsorted(speed.t_ns, susp.t_ns[b - 1], side="right"))
        out.append(r.process({"suspension": susp.slice(a, b), "speed": speed.slice(j, j1)}).get("out"))
        j = j1
    out.append(r.process({"speed": speed.slice(j, len(speed))}).get("out"))
    out.append(r.flush().get("out"))
    return Batch.concat([b for b in out if b is not None and len(b)])


@pytest.mark.parametrize("split", ["ones", "random"])
def test_resampler_with_gaps_chunked_equals_one_pass(split: str) -> None:
    susp, speed = _hostile_suspension()
    whole = _resample(susp, speed, [])
    n = len(susp)
    cuts = (
        list(range(1, n))
        if split == "ones"
        else sorted(np.random.default_rng(5).choice(np.arange(1, n), size=200, replace=False).tolist())
    )
    got = _resample(susp, speed, cuts)
    assert got.equals(whole)
    filled = whole["filled"]
    assert np.count_nonzero(filled) > 100 and set(np.unique(filled).tolist()) <= {0.0, 1.0, 2.0, 3.0}
    assert whole["gap"].sum() == 1  # the 0.5 s gap; the short ones are filled
    # null runs longer than fill_samples (5) stay NaN (not measured), the short ones are gone
    for c in ("acc_sprung", "acc_unsprung"):
        bad = np.isnan(susp[c])
        edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
        long_run = np.zeros(bad.size, bool)
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            long_run[a:b] = b - a > 5
        g = whole.t_ns[np.isnan(whole[c])]
        i = np.searchsorted(susp.t_ns, g)
        assert g.size > 0 and np.all(long_run[i] | long_run[np.maximum(i - 1, 0)])
        assert np.isfinite(
            whole[c][(whole["filled"].astype(int) & (1 if c == "acc_sprung" else 2)) > 0]
        ).all()


def test_filled_values_are_accurate_and_flagged() -> None:
    """An 11 Hz tone with isolated null values: the 6-point fill is within 3 % of the amplitude where linear
    interpolation is off by ~20 %; every grid point next to a null value is flagged, no other."""
    t = np.arange(2000) * 10 * MS + 4 * MS
    x = np.sin(2 * np.pi * 11.0 * t / 1e9)
    bad = np.zeros(t.size, bool)
    bad[np.arange(20, 1980, 37)] = True
    susp = Batch(t, {"acc_sprung": np.where(bad, np.nan, x), "acc_unsprung": x.copy()})
    speed = Batch(np.arange(0, 20100, 20) * MS, {"speed": np.full(1005, 10.0)})
    got = _resample(susp, speed, [])
    ref = _resample(Batch(t, {"acc_sprung": x, "acc_unsprung": x.copy()}), speed, [])
    f = got["filled"] == 1.0
    assert f.sum() == 2 * bad.sum() and not np.any(got["filled"] >= 2.0)
    err = np.abs(got["acc_sprung"] - ref["acc_sprung"])
    # a grid point not flagged carries the fill error only through the outer weights of the resampler's 6-point
    # interpolation stencil (interp_points 3): well under the fill's own; exact with linear interpolation
    assert err[f].max() < 0.03 and err[~f].max() < 0.2 * err[f].max()
    exact = _resample(susp, speed, [], {"interp_points": 1})
    ref1 = _resample(Batch(t, {"acc_sprung": x, "acc_unsprung": x.copy()}), speed, [], {"interp_points": 1})
    assert np.abs(exact["acc_sprung"] - ref1["acc_sprung"])[exact["filled"] == 0].max() == 0.0
    lin = _resample(susp, speed, [], {"fill_points": 1})
    assert np.abs(lin["acc_sprung"] - ref["acc_sprung"])[f].max() > 0.1


def test_pasckf_inflate_chunked_equals_one_pass() -> None:
    from roadstream.stages.pasckf import Pasckf

    susp, speed = _hostile_suspension(1500)
    rows = _resample(susp, speed, [])
    rows = rows.with_columns(narx_gq=np.full(len(rows), 64e-6))
    params = {"filled": "inflate", "identify_s": 0.0}

    def run(sizes: list[int]) -> Batch:
        st = Pasckf(params)
        out, i = [], 0
        for k in sizes:
            out.append(st.process({"in": rows.slice(i, i + k)}).get("out"))
            i += k
        out.append(st.flush().get("out"))
        return Batch.concat([b for b in out if b is not None and len(b)])

    whole = run([len(rows)])
    assert run([7] * (len(rows) // 7 + 1)).equals(whole)
    assert np.isfinite(whole["pasckf_elevation"][:-1]).all()  # the last row is held back (measurement delay)
    assert np.count_nonzero(rows["filled"]) > 50
