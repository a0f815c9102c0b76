"""Square-root cubature RTS smoother: beats the filter, shrinks the uncertainty, survives breaks."""

from __future__ import annotations

import numpy as np
from kernels_sim import inband, simulate

from roadstream.kernels.sckf import FLAG_REINIT, SckfParams, sckf_init
from roadstream.kernels.sckf_numba import SckfTrace, sckf_run_traced
from roadstream.kernels.smoother import srcks_smooth


def test_smoother_beats_filter() -> None:
    d = simulate(20.0, 10.0, "C", 0.001, seed=21)
    p = SckfParams()
    _, out, tr = sckf_run_traced(sckf_init(p), d.t_ns, d.z, d.speed, p)
    sm = srcks_smooth(tr, p)
    r2_f, rmse_f, _ = inband(out.x[:, 4], d.truth[:, 4], 0.1, 300)
    r2_s, rmse_s, _ = inband(sm.x[:, 4], d.truth[:, 4], 0.1, 300)
    assert r2_s > 0.98 and r2_s > r2_f and rmse_s < 0.5 * rmse_f, (r2_f, r2_s)
    assert np.all(sm.sigma_zr <= out.sigma_zr * (1 + 1e-9) + 1e-15)
    np.testing.assert_array_equal(sm.x[-1], out.x[-1])  # the last sample: smoothed = filtered


def test_smoother_across_gaps_and_reinit() -> None:
    d = simulate(8.0, 10.0, "C", 0.001, seed=22)
    t = d.t_ns.copy()
    z = d.z.copy()
    t[300:] += 2_000_000_000  # re-init
    t[500:] += 100_000_000  # 10 steps propagated
    t[600] = t[599]  # repeated time stamp
    z[400:405] = np.nan
    p = SckfParams()
    st, out, tr1 = sckf_run_traced(sckf_init(p), t[:450], z[:450], d.speed, p)
    _, out2, tr2 = sckf_run_traced(st, t[450:], z[450:], d.speed, p)
    tr = SckfTrace.concat([tr1, tr2])
    sm = srcks_smooth(tr, p)
    assert np.all(np.isfinite(sm.x)) and np.all(np.isfinite(sm.S))
    assert out.flags[300] & FLAG_REINIT and tr.link[300] == -1 and tr.link[500] == 11 and tr.link[600] == 0
    np.testing.assert_array_equal(sm.x[299], tr.x[299])  # segment end
    np.testing.assert_array_equal(sm.x[599], sm.x[600])
