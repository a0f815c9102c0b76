import numpy as np
import pytest

from roadstream.core.batch import Batch
from roadstream.stages.resampler import Resampler

MS = 1_000_000


def _susp(t: np.ndarray, f=lambda t: np.sin(2 * np.pi * 1.3 * t / 1e9)) -> Batch:
    return Batch(t.astype(np.int64), {"acc_sprung": f(t), "acc_unsprung": 2 * f(t)})


def _speed(t: np.ndarray, v: float = 10.0) -> Batch:
    return Batch(t.astype(np.int64), {"speed": np.full(t.size, v)})


def _run(r: Resampler, inputs: dict) -> Batch:
    out = [r.process(inputs).get("out"), r.flush().get("out")]
    return Batch.concat([b for b in out if b is not None])


def test_on_grid_input_passes_through_exactly() -> None:
    t = np.arange(500) * 10 * MS
    b = _susp(t)
    out = _run(Resampler(), {"suspension": b, "speed": _speed(t[::2])})
    assert np.array_equal(out.t_ns, t)
    assert np.array_equal(out["acc_sprung"], b["acc_sprung"])
    assert out["distance"][-1] == pytest.approx(10.0 * 4.99)
    assert np.all(out["gap"] == 0)


def test_jitter_duplicates_and_out_of_order_are_handled_and_counted() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(1000) * 10 * MS + rng.integers(-2 * MS, 2 * MS, 1000)
    b = _susp(t)
    order = np.arange(1000)
    order[100], order[101] = 101, 100  # one swapped pair
    dup = np.concatenate([order, [500, 501]])  # two duplicates
    bad = Batch(b.t_ns[dup], {k: v[dup] for k, v in b.data.items()})
    r = Resampler()
    out = _run(r, {"suspension": bad, "speed": _speed(np.arange(500) * 20 * MS)})
    assert np.all(np.diff(out.t_ns) == 10 * MS)
    assert r.issues["duplicates"] == 2 and r.issues["out_of_order"] >= 1
    expected = np.sin(2 * np.pi * 1.3 * out.t_ns / 1e9)
    assert np.abs(out["acc_sprung"] - expected).max() < 2e-3  # linear interpolation of a 1.3 Hz sine


def test_late_samples_are_dropped_and_counted() -> None:
    r = Resampler()
    t = np.arange(200) * 10 * MS
    r.process({"suspension": _susp(t), "speed": _speed(np.arange(0, 2100, 20) * MS)})
    late = _susp(np.array([500 * MS]))
    r.process({"suspension": late})
    assert r.issues["late"] == 1


def test_gap_is_flagged_not_filled() -> None:
    t = np.concatenate([np.arange(100), np.arange(300, 400)]) * 10 * MS
    out = _run(Resampler(), {"suspension": _susp(t), "speed": _speed(np.arange(0, 4000, 20) * MS)})
    assert out.t_ns.size == 200
    assert np.flatnonzero(out["gap"]).tolist() == [100]
    assert out.t_ns[100] == 3000 * MS


def test_fast_input_is_low_passed_before_decimation() -> None:
    t = np.arange(0, 5000) * 2 * MS  # 500 Hz
    # 1 Hz signal plus a 120 Hz tone that would alias to 20 Hz at 100 Hz
    f = lambda tt: np.sin(2 * np.pi * 1.0 * tt / 1e9) + 0.5 * np.sin(2 * np.pi * 120.0 * tt / 1e9)  # noqa: E731
    out = _run(Resampler(), {"suspension": _susp(t, f), "speed": _speed(np.arange(0, 10000, 20) * MS)})
    clean = np.sin(2 * np.pi * 1.0 * out.t_ns / 1e9)
    resid = out["acc_sprung"][200:] - clean[200:]
    # the 40 Hz anti-alias filter removes the 120 Hz tone (phase lag of the 1 Hz part stays small)
    assert np.std(resid) < 0.05


def test_chunked_equals_one_pass() -> None:
    inp = Resampler.example_input()
    whole = _run(Resampler(), dict(inp))
    r = Resampler()
    parts = []
    for k in range(0, 310, 13):
        t0, t1 = k * 10 * MS, (k + 13) * 10 * MS
        chunk = {}
        for port, b in inp.items():
            i0, i1 = np.searchsorted(b.t_ns, [t0, t1])
            chunk[port] = b.slice(i0, i1)
        parts.append(r.process(chunk).get("out"))
    parts.append(r.flush().get("out"))
    assert Batch.concat([p for p in parts if p is not None]).equals(whole)


def test_gps_is_interpolated_and_speed_integrated() -> None:
    inp = Resampler.example_input()
    out = _run(Resampler(), dict(inp))
    g = inp["gps"]
    assert np.nanmax(np.abs(out["latitude"] - np.interp(out.t_ns, g.t_ns, g["latitude"]))) < 1e-12
    assert out["distance"][-1] == pytest.approx(30.0, rel=0.01)  # 3 s at 36 km/h
