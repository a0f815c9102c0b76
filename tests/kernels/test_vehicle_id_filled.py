"""Identification on filled samples (issue 13 item 4): the filled unsprung samples re-estimated from the
suspension equation, the fit accepted again; no filled sample: the same result as without the mask."""

from __future__ import annotations

from functools import cache

import numpy as np

from roadstream.kernels.gap_fill import fill_nan_runs
from roadstream.kernels.vehicle_id import identify, refill_unsprung
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate

FS = 100.0


@cache
def drive() -> tuple[np.ndarray, np.ndarray, VehicleParams]:
    """30 s of a car 20 % heavier than the file's (the file as nominal)."""
    truth = VehicleParams().scaled(ms=1.2)
    d = simulate(custom_scenario("C:320", 36.0, 0.03), seed=5, duration_s=30.0, truth_vehicle=truth)
    return d.suspension["acc_sprung"].copy(), d.suspension["acc_unsprung"].copy(), truth


@cache
def degraded(null: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """a_u with ``null`` of its samples nulled and filled as the resampler does (6-point Lagrange, runs <= 5),
    and the resampler's bit mask (2: acc_unsprung filled)."""
    _, a_u, _ = drive()
    rng = np.random.default_rng(11)
    v = a_u.copy()
    v[rng.random(v.size) < null] = np.nan
    t = np.arange(v.size, dtype=np.int64) * 10_000_000
    out, filled, _ = fill_nan_runs(t, v, 5, 3, final=True)
    assert np.all(np.isfinite(out))
    return out, np.where(filled, 2, 0)


def same(a, b) -> None:
    assert a.ok == b.ok and a.coefficients == b.coefficients and a.stderr == b.stderr and a.notes == b.notes
    assert a.vehicle == b.vehicle


def test_no_filled_sample_is_bit_identical() -> None:
    a_s, a_u, _ = drive()
    ref = identify(a_s, a_u, FS, VehicleParams(), antialias_hz=40.0)
    same(identify(a_s, a_u, FS, VehicleParams(), antialias_hz=40.0, filled=None), ref)
    same(identify(a_s, a_u, FS, VehicleParams(), antialias_hz=40.0, filled=np.zeros(a_s.size)), ref)
    # only sprung samples flagged: the unsprung channel is what is re-estimated, so nothing changes
    same(identify(a_s, a_u, FS, VehicleParams(), antialias_hz=40.0, filled=np.ones(a_s.size)), ref)


def test_refill_removes_known_fill_errors() -> None:
    """Isolated flagged samples carrying a known error of 20 m/s^2 (a Lagrange fill's error at speed): the
    refill takes most of it out; unflagged samples stay as they are."""
    a_s, a_u, _ = drive()
    rng = np.random.default_rng(3)
    idx = np.sort(rng.choice(np.arange(300, a_u.size - 300, 25), 40, replace=False))
    err = 20.0 * rng.choice([-1.0, 1.0], idx.size)
    bad = a_u.copy()
    bad[idx] += err
    bits = np.zeros(a_u.size, np.int64)
    bits[idx] = 2
    fixed = refill_unsprung(a_s, bad, FS, VehicleParams(), bits)
    left = np.sqrt(np.mean((fixed - a_u)[idx] ** 2))
    assert left < 0.3 * 20.0
    m = bits == 0
    np.testing.assert_array_equal(fixed[m], bad[m])


def test_filled_window_accepted_and_close_to_clean() -> None:
    a_s, a_u, truth = drive()
    u_f, bits = degraded()
    nominal = VehicleParams()
    clean = identify(a_s, a_u, FS, nominal, antialias_hz=40.0)
    blind = identify(a_s, u_f, FS, nominal, antialias_hz=40.0)  # the fills taken as measured
    masked = identify(a_s, u_f, FS, nominal, antialias_hz=40.0, filled=bits)
    assert clean.ok and masked.ok
    k_true = truth.ks_l / truth.ms
    err = {name: abs(r.coefficients["ks_l/ms"] / k_true - 1) for name, r in
           (("clean", clean), ("blind", blind), ("masked", masked))}
    assert err["masked"] < 0.5 * err["blind"]
    assert err["masked"] < err["clean"] + 0.03
    assert masked.stderr["ks/ms"] < blind.stderr["ks/ms"]
    assert abs(masked.coefficients["cs_l/ms"] / clean.coefficients["cs_l/ms"] - 1) < 0.02
    assert any("re-estimated" in n for n in masked.notes)
