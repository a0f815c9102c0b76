"""Online identification with the resampler's ``filled`` mask: none flagged = as without it; the mask follows
the samples through chunking and the background path; a filled window is accepted."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np

from roadstream.kernels.gap_fill import fill_nan_runs
from roadstream.kernels.online_id import OnlineIdParams, memo_clear, online_id_init, online_id_step
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate

P = OnlineIdParams(first_s=20.0, window_s=30.0, every_s=30.0)


@cache
def acc_bits() -> tuple[np.ndarray, np.ndarray]:
    """30 s of a car 20 % heavier than the file's; 2 % of a_u nulled and filled as the resampler does
    (6-point Lagrange), with the resampler's bit mask (2: acc_unsprung filled)."""
    d = simulate(custom_scenario("C:320", 36.0, 0.03), seed=5, duration_s=30.0,
                 truth_vehicle=VehicleParams().scaled(ms=1.2))
    v = d.suspension["acc_unsprung"].copy()
    v[np.random.default_rng(11).random(v.size) < 0.02] = np.nan
    out, filled, _ = fill_nan_runs(np.arange(v.size, dtype=np.int64) * 10_000_000, v, 5, 3, final=True)
    return np.stack([d.suspension["acc_sprung"], out], axis=1), np.where(filled, 2, 0)


def run(params, acc, bits, cuts):
    st = online_id_init(params)
    events = []
    bounds = [0, *cuts, acc.shape[0]]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        st, ev = online_id_step(params, st, acc[a:b, 0], acc[a:b, 1], VehicleParams(),
                                filled=None if bits is None else bits[a:b])
        events += [(a + off, res, ok) for off, res, ok in ev]
    return st, events


def key(events):
    return [(o, ok, None if r is None else tuple(sorted(r.coefficients.items()))) for o, r, ok in events]


def test_no_flag_same_as_without() -> None:
    acc, bits = acc_bits()
    memo_clear()
    _, ref = run(P, acc, None, [])
    memo_clear()
    _, zero = run(P, acc, np.zeros_like(bits), [777, 1500])
    assert key(zero) == key(ref)
    assert ref[0][1] is not None


def test_filled_accepted_chunked_and_delayed_equal_one_pass() -> None:
    acc, bits = acc_bits()
    memo_clear()
    st, one = run(P, acc, bits, [])
    assert one and one[0][1] is not None and one[0][1].ok and one[0][2]
    assert st.fbuf is not None and st.fbuf.shape[0] == st.buf.shape[0]
    memo_clear()
    _, blind = run(P, acc, None, [])  # the fills taken as measured: another (worse) fit
    assert key(blind) != key(one)
    memo_clear()
    _, chunked = run(P, acc, bits, [5, 999, 2000, 2001])
    assert key(chunked) == key(one)
    memo_clear()
    pd = replace(P, apply_delay_s=0.5)
    _, delayed = run(pd, acc, bits, [1000, 2040])
    assert [(o - 50, ok, c) for o, ok, c in key(delayed)] == key(one)


def test_state_without_fbuf_field_still_steps() -> None:
    """A state saved before the field existed (no ``fbuf`` attribute) takes a batch with a mask."""
    acc, bits = acc_bits()
    st = online_id_init(P)
    st, _ = online_id_step(P, st, acc[:100, 0], acc[:100, 1], VehicleParams())
    object.__delattr__(st, "fbuf")
    st, _ = online_id_step(P, st, acc[100:200, 0], acc[100:200, 1], VehicleParams(), filled=bits[100:200])
    assert st.fbuf is not None and st.fbuf.shape[0] == st.buf.shape[0] == 200
