"""The faster identify takes the same numbers: vectorised cost grids, blocks in one Welch call, the fit data
shared by the suspension and damper-curve fits and the reduced bounded least squares each equal (to the bit,
or for the bounded least squares to ~1e-13) what they replace."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from scipy.signal import csd, welch

from roadstream.kernels import tyre_spectra as tsp
from roadstream.kernels import vehicle_id as vid
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import custom_scenario, simulate


@cache
def accs(seconds: float = 33.37) -> tuple[np.ndarray, np.ndarray]:
    car = VehicleParams().scaled(ms=0.8, cs_l=1.2)
    d = simulate(custom_scenario("C:400", 36.0, 0.03), seed=2, duration_s=seconds, truth_vehicle=car)
    return d.suspension["acc_sprung"], d.suspension["acc_unsprung"]


def spectra() -> tsp._TyreSpectra:
    a_s, a_u = accs()
    return tsp._tyre_spectra(a_s, a_u, 100.0, band=(3.0, 25.0), noise_sigma=0.03, waviness=2.0, block_s=5.0,
                             nperseg=128, antialias_hz=40.0, antialias_order=4)


def test_block_spectra_in_one_call_equal_block_by_block() -> None:
    a_s, a_u = accs()
    f, spec = tsp._block_spectra(a_s, a_u, 100.0, 128, 5.0)
    n_b = int(a_s.size // 500)
    length = a_s.size // n_b
    assert spec.shape[0] == n_b
    for b in range(n_b):
        sl = slice(b * length, (b + 1) * length)
        np.testing.assert_array_equal(spec[b, 0], welch(a_s[sl], 100.0, nperseg=128)[1])
        np.testing.assert_array_equal(spec[b, 1], welch(a_u[sl], 100.0, nperseg=128)[1])
        np.testing.assert_array_equal(spec[b, 2], csd(a_u[sl], a_s[sl], 100.0, nperseg=128)[1].real)


def reference_cost(ts: tsp._TyreSpectra, r: float, w2: float, rows: np.ndarray | None = None) -> float:
    """The cost as it was written before (one grid point per call)."""
    g = (2 * np.pi * ts.f) ** 2 / w2
    sss, suu, sus = (ts.sss, ts.suu, ts.sus) if rows is None else (ts.sss[rows], ts.suu[rows], ts.sus[rows])
    s = (1 - g) ** 2 * suu + (r * g) ** 2 * sss - 2 * r * g * (1 - g) * sus
    if np.any(~(s > 0)):
        return 1e3
    ls = np.log(s) - ts.slope * np.log(ts.f)
    ls = ls - ls.mean(axis=1, keepdims=True)
    return float(np.mean(ls**2))


def test_cost_grids_and_subsets_equal_the_scalar_cost_to_the_bit() -> None:
    ts = spectra()
    rng = np.random.default_rng(5)
    r = 5.7 * np.exp(rng.normal(0, 0.6, 200))
    w2 = 2850.0 * np.exp(rng.normal(0, 0.8, 200))
    # and a cross-spectrum so large that the quadratic form turns negative at some points (cost 1e3)
    odd = tsp._TyreSpectra(ts.f, ts.sss, ts.suu, 3.0 * ts.sus, ts.slope)
    for t in (ts, odd):
        ref = np.array([reference_cost(t, a, b) for a, b in zip(r, w2, strict=True)])
        assert (ref < 1e3).any()
        np.testing.assert_array_equal(t.costs(r, w2), ref)
        assert [t.cost(a, b) for a, b in zip(r, w2, strict=True)] == ref.tolist()
    assert (ref == 1e3).any()
    rows = np.array([0, 2, 3, 5])
    sub = ts.subset(rows)
    assert [sub.cost(a, b) for a, b in zip(r[:20], w2[:20], strict=True)] == \
        [reference_cost(ts, a, b, rows) for a, b in zip(r[:20], w2[:20], strict=True)]
    assert ts.cost(r[7], w2[7], rows) == reference_cost(ts, r[7], w2[7], rows)


def test_reduced_bounded_least_squares_gives_the_tall_problems_solution() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3000, 9))
    b = a @ np.array([1.0, -2.0, 0.5, 0.0, 3.0, -0.1, 0.2, 1.5, -1.0]) + rng.normal(0, 0.5, 3000)
    ra, rb = vid._reduced_lsq(a, b)
    assert ra.shape == (10, 9)
    x = rng.normal(size=9)
    assert np.linalg.norm(ra @ x - rb) == pytest.approx(np.linalg.norm(a @ x - b), rel=1e-10)
    full, red = lsq_linear(a, b, bounds=(0.0, np.inf)), lsq_linear(ra, rb, bounds=(0.0, np.inf))
    assert red.active_mask.tolist() == full.active_mask.tolist() and (red.active_mask != 0).any()
    np.testing.assert_allclose(red.x, full.x, rtol=1e-9, atol=1e-12)
    singular = np.concatenate([a[:, :3], a[:, :1]], axis=1)  # a'a not positive definite: the problem as it is
    s_a, s_b = vid._reduced_lsq(singular, b)
    assert s_a is singular and s_b is b


def test_identify_with_shared_fit_data_equals_the_separate_fits() -> None:
    a_s, a_u = accs()
    nominal = VehicleParams()
    res = vid.identify(a_s, a_u, 100.0, nominal, damper="curve", antialias_hz=40.0)
    n_blocks = int(min(10, max(3, (a_s.size / 100.0) // 5.0)))
    sf = vid.suspension_fit(a_s, a_u, 100.0, nominal, n_blocks=n_blocks)
    cf = vid.damper_curve_fit(a_s, a_u, 100.0)
    assert [res.coefficients[f"{k}/ms"] for k in vid.TERMS] == sf.theta.tolist()
    assert res.sensors["sigma_sprung"] == sf.resid_sigma
    assert res.damper_model == "curve" and res.suspension_r2 == cf.r2
    forces = [f for _v, f in res.vehicle.damper_curve.rebound] if hasattr(res.vehicle.damper_curve, "rebound") \
        else None
    assert forces is None or all(math.isfinite(f) for f in forces)


@pytest.mark.parametrize("seconds, seed, ms, cs", [(33.37, 2, 0.8, 1.2), (45.0, 5, 1.3, 0.8)])
def test_quadratic_jackknife_tracks_the_nelder_mead_one(seconds: float, seed: int, ms: float, cs: float) -> None:
    """One local quadratic step per leave-one-out subset stands in for a Nelder-Mead run from the full optimum:
    the free tyre fit's standard errors agree within 10 %, and every decision they gate (ms/mu, kt/mu) is the
    same, so the car identified is the same to the bit."""
    car = VehicleParams().scaled(ms=ms, cs_l=cs)
    d = simulate(custom_scenario("C:400", 54.0, 0.03), seed=seed, duration_s=seconds, truth_vehicle=car)
    a_s, a_u = d.suspension["acc_sprung"], d.suspension["acc_unsprung"]
    ref = vid.identify(a_s, a_u, 100.0, VehicleParams(), antialias_hz=40.0, jackknife="nelder-mead")
    new = vid.identify(a_s, a_u, 100.0, VehicleParams(), antialias_hz=40.0)
    assert math.isfinite(ref.stderr["ms/mu_free"])
    assert new.stderr["ms/mu_free"] == pytest.approx(ref.stderr["ms/mu_free"], rel=0.10)
    assert new.gated == ref.gated and new.vehicle == ref.vehicle and new.ok == ref.ok


def test_quadratic_step_finds_a_quadratic_bowls_minimum() -> None:
    """On the real spectra, the step from a point off the optimum lands near the Nelder-Mead optimum."""
    ts = spectra()
    r0, w0 = VehicleParams().ms / VehicleParams().mu, VehicleParams().kt / VehicleParams().mu
    r, w2, _c = tsp._fit_r_w2(ts, r0, w0)
    est = tsp._loo_quadratic(ts, r * 1.01, w2 * 0.99)
    assert est is not None
    assert est[0] == pytest.approx(r, rel=2e-3) and est[1] == pytest.approx(w2, rel=2e-3)
    with pytest.raises(vid.VehicleIdError, match="jackknife"):
        vid.identify(*accs(), 100.0, VehicleParams(), jackknife="bfgs")  # type: ignore[arg-type]
