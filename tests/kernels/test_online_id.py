"""Online identification: counted runs (chunked == one pass), a load change found, gaps skipped, hysteresis."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from roadstream.kernels.online_id import (
    OnlineIdParams,
    online_id_init,
    online_id_step,
    significant_change,
    usable_stretch,
)
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate

P = OnlineIdParams(first_s=20.0, window_s=30.0, every_s=30.0)


@cache
def load_change() -> tuple[np.ndarray, VehicleParams, VehicleParams]:
    """50 s of the nominal car, then 60 s of the same car 35 % heavier (a load change)."""
    light, heavy = VehicleParams(), VehicleParams().scaled(ms=1.35)
    parts = []
    for seed, car, seconds in ((1, light, 50.0), (2, heavy, 60.0)):
        d = simulate(custom_scenario(f"C:{seconds * 10 + 20:.0f}", 36.0, 0.03), seed=seed, duration_s=seconds,
                     truth_vehicle=car)
        parts.append(np.stack([d.suspension["acc_sprung"], d.suspension["acc_unsprung"]], axis=1))
    return np.concatenate(parts), light, heavy


def run(acc: np.ndarray, cuts: list[int]) -> tuple[object, list]:
    st = online_id_init(P)
    events = []
    bounds = [0, *cuts, acc.shape[0]]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        st, ev = online_id_step(P, st, acc[a:b, 0], acc[a:b, 1], VehicleParams())
        events += [(a + off, res, ok) for off, res, ok in ev]
    return st, events


def test_load_change_is_found_and_chunking_does_not_matter() -> None:
    acc, light, heavy = load_change()
    st, ev = run(acc, [])
    assert [(e[0], e[2]) for e in ev] == [(2000, True), (5000, False), (8000, True), (11000, False)]
    first, after = ev[0][1], ev[2][1]
    assert ev[0][2] and first.coefficients["ks_l/ms"] == pytest.approx(light.ks_l / light.ms, rel=0.02)
    assert ev[2][2] and after.coefficients["ks_l/ms"] == pytest.approx(heavy.ks_l / heavy.ms, rel=0.02)
    assert st.current is after and st.switches == 2
    rng = np.random.default_rng(0)
    cuts = sorted(rng.choice(np.arange(1, acc.shape[0]), 25, replace=False).tolist())
    st2, ev2 = run(acc, cuts)
    assert [(e[0], e[2]) for e in ev2] == [(e[0], e[2]) for e in ev]
    assert st2.current.coefficients == st.current.coefficients


def test_hysteresis_keeps_the_car_when_nothing_changed() -> None:
    acc, light, _ = load_change()
    st, ev = run(np.concatenate([acc[:5000], acc[:5000]]), [])  # the same car again: no switch at 50 s
    assert ev[0][2] and not ev[1][2] and st.switches == 1
    assert not significant_change(ev[1][1], ev[0][1], P)


def test_gaps_are_filled_or_skipped_not_fatal() -> None:
    acc, light, _ = load_change()
    a = acc[:3000].copy()
    rng = np.random.default_rng(1)
    a[rng.choice(3000, 60, replace=False), 0] = np.nan  # 2 % single missing samples: interpolated
    st, ev = run(a, [])
    assert ev[0][2] and ev[0][1].coefficients["ks_l/ms"] == pytest.approx(light.ks_l / light.ms, rel=0.03)
    b = acc[:3000].copy()
    b[::700] = np.nan
    b[100:1900] = np.nan  # one long gap: the longest clean stretch is too short at 20 s
    st, ev = run(b, [])
    assert ev[0][1] is None and st.skipped == 1 and st.current is None


def test_usable_stretch() -> None:
    x = np.arange(20.0).reshape(10, 2)
    x[3, 0] = np.nan
    np.testing.assert_allclose(usable_stretch(x, 1)[3], [6.0, 7.0])
    x[5:8] = np.nan
    assert usable_stretch(x, 1).shape[0] == 5  # rows 0-4, the gap 5-7 too long to fill


def test_absurd_finite_values_skip_the_window_not_the_stage() -> None:
    acc, _, _ = load_change()
    a = acc[:3000].copy()
    a[::50, 1] = 1e300  # finite, but the FFT overflows
    st, ev = run(a, [])
    assert ev[0][1] is None and not ev[0][2] and st.skipped == 1 and st.current is None
