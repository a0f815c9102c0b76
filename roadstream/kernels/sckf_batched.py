"""Batched compiled SCKF: many vehicles filtered side by side, the vehicle axis in SIMD lanes.

The same filter, equations (Eq. 16-25, the fixed-lag augmentation and both lag_points rules)
and hostile-input bookkeeping as `sckf_numba.sckf_run`, for V vehicles that share one
SckfParams (one vehicle model, dt, noise); each vehicle has its own times, accelerations,
speed, Gq and state. tests/kernels/test_sckf_batched.py checks it against V separate
sckf_run calls (1e-9) and chunked == one pass (bitwise).

Layout. Inputs: t_ns (N,) shared or (N, V); z (N, V, 2); speed and gq scalar, (N,) or (N, V).
Outputs: the SckfOutputs fields with a vehicle axis after the sample axis (x (N, V, nx),
sigma_zr (N, V), z_pred (N, V, 2), flags (N, V), ...). Inside the kernel every working array
has the lane (vehicle) axis LAST and contiguous, x (nx, B), S (nx, nx, B), points (nx, 2n, B),
Tria workspace (2 + nx, 3 nx + 5, B), so every innermost loop runs over lanes with unit
stride and LLVM vectorises it (the scalar kernel's loops are 5-17 long with data-dependent
control flow; across vehicles the arithmetic is identical, lane by lane). Vehicles are
processed in blocks of `block` lanes (default 64) through the whole record, so a block's
working set stays in L1/L2 (V = 1000 in one block would be ~3 MB per step).

Per-lane control flow becomes masks: a block runs max_l(steps_l) predict steps and keeps a
lane's old (x, S) where it needed fewer; a lane whose sample is invalid runs the update on
z := z- (no NaN enters) and keeps its predicted (x, S); re-initialisation is a per-lane
select. The arithmetic of each lane is the scalar kernel's, in the same order.

>>> import numpy as np
>>> from roadstream.kernels.sckf import SckfParams
>>> p = SckfParams()
>>> t = np.arange(4, dtype=np.int64) * 10_000_000
>>> st, out = sckf_run_batched(batch_init(p, 3), t, np.zeros((4, 3, 2)), 10.0, p)
>>> out.x.shape, st.x.shape
((4, 3, 7), (3, 7))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numba as nb
import numpy as np

from roadstream.kernels.sckf import (
    C_AS,
    C_DIV,
    C_DT,
    C_DV,
    C_GQNOM,
    C_HI,
    C_LAGCORE,
    C_LAM,
    C_LO,
    C_MAXGAP,
    C_NLAG,
    C_NSUB,
    C_POSB,
    C_SAT,
    C_SR0,
    C_SR1,
    C_USEQM,
    C_VELB,
    C_VMAX,
    C_WARM,
    FLAG_CONVERGED,
    FLAG_GAP,
    FLAG_INVALID,
    FLAG_REINIT,
    FLAG_UPDATED,
    NX,
    NZ,
    SckfOutputs,
    SckfParams,
    SckfState,
    sckf_init,
)
from roadstream.kernels.sckf_numba import _accel, _model_arrays, _rk4_car

__all__ = ["SckfBatchState", "batch_init", "sckf_run_batched"]

_jit = nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True)
# small per-lane pieces (and the halves of a Householder step): inlined at numba IR level, so splitting
# the loops into functions costs no calls
_jit_inline = nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True, inline="always")


@dataclass(frozen=True)
class SckfBatchState:
    """SckfState of V vehicles: x (V, nx), S (V, nx, nx), t_ns, started, v_last, nis_ema,
    n_since_init, n_reinit (V,)."""

    x: np.ndarray
    S: np.ndarray
    t_ns: np.ndarray
    started: np.ndarray
    v_last: np.ndarray
    nis_ema: np.ndarray
    n_since_init: np.ndarray
    n_reinit: np.ndarray

    @property
    def n_vehicles(self) -> int:
        return self.x.shape[0]

    @staticmethod
    def stack(states: Sequence[SckfState]) -> "SckfBatchState":
        return SckfBatchState(
            x=np.array([s.x for s in states], dtype=np.float64), S=np.array([s.S for s in states], dtype=np.float64),
            t_ns=np.array([s.t_ns for s in states], np.int64), started=np.array([s.started for s in states], bool),
            v_last=np.array([s.v_last for s in states], np.float64),
            nis_ema=np.array([s.nis_ema for s in states], np.float64),
            n_since_init=np.array([s.n_since_init for s in states], np.int64),
            n_reinit=np.array([s.n_reinit for s in states], np.int64),
        )

    def vehicle(self, i: int) -> SckfState:
        return SckfState(x=self.x[i].copy(), S=self.S[i].copy(), t_ns=int(self.t_ns[i]), started=bool(self.started[i]),
                         v_last=float(self.v_last[i]), nis_ema=float(self.nis_ema[i]),
                         n_since_init=int(self.n_since_init[i]), n_reinit=int(self.n_reinit[i]))

    def unstack(self) -> list[SckfState]:
        return [self.vehicle(i) for i in range(self.n_vehicles)]


def batch_init(params: SckfParams, n_vehicles: int, x0: np.ndarray | None = None) -> SckfBatchState:
    """V initial states (sckf_init of each; x0 (V, nx) or None)."""
    return SckfBatchState.stack([sckf_init(params, None if x0 is None else x0[i]) for i in range(n_vehicles)])


# ------------------------------------------------------------------------------------------
# lane-vectorised pieces (last axis = lanes, nb of them used)
# ------------------------------------------------------------------------------------------


@_jit_inline
def _householder_row(W: np.ndarray, i: int, m: int, nl: int, nrm2: np.ndarray, v0: np.ndarray,
                     beta: np.ndarray) -> None:
    """The Householder reflector that zeroes row i of W right of the diagonal, lane by lane (v0, beta)."""
    for ll in range(nl):
        nrm2[ll] = 0.0
    for j in range(i, m):
        for ll in range(nl):
            nrm2[ll] += W[i, j, ll] * W[i, j, ll]
    for ll in range(nl):
        nrm = math.sqrt(nrm2[ll])
        x0 = W[i, i, ll]
        alpha = -nrm if x0 > 0.0 else nrm
        vv = x0 - alpha
        vnorm2 = nrm2[ll] - x0 * x0 + vv * vv
        ok = nrm > 0.0 and vnorm2 > 0.0
        v0[ll] = vv
        beta[ll] = 2.0 / vnorm2 if ok else 0.0
        # (with nrm == 0 the row is already [.., 0, 0, ..] and alpha = 0 = W[i, i])
        W[i, i, ll] = alpha if nrm > 0.0 else x0


@_jit_inline
def _reflect_rows(W: np.ndarray, i: int, n: int, m: int, nl: int, v0: np.ndarray, beta: np.ndarray,
                  dot: np.ndarray) -> None:
    """Apply row i's reflector to the rows below it, then clear row i right of the diagonal."""
    for r in range(i + 1, n):
        for ll in range(nl):
            dot[ll] = W[r, i, ll] * v0[ll]
        for j in range(i + 1, m):
            for ll in range(nl):
                dot[ll] += W[r, j, ll] * W[i, j, ll]
        for ll in range(nl):
            d = dot[ll] * beta[ll]
            dot[ll] = d
            if beta[ll] != 0.0:
                W[r, i, ll] -= d * v0[ll]
        for j in range(i + 1, m):
            for ll in range(nl):
                if beta[ll] != 0.0:
                    W[r, j, ll] -= dot[ll] * W[i, j, ll]
    for j in range(i + 1, m):
        for ll in range(nl):
            W[i, j, ll] = 0.0


@_jit
def _tria_b(W: np.ndarray, n: int, m: int, L: np.ndarray, nl: int, t0: np.ndarray, t1: np.ndarray,
            t2: np.ndarray, t3: np.ndarray) -> None:
    """tria_nb lane by lane: L[:, :, l] L^T = W[:n, :m, l] W^T; W overwritten. t*: (nl,) scratch."""
    nrm2, v0, beta, dot = t0, t1, t2, t3
    for i in range(n):
        _householder_row(W, i, m, nl, nrm2, v0, beta)
        _reflect_rows(W, i, n, m, nl, v0, beta, dot)
    for i in range(n):
        for r in range(n):
            for ll in range(nl):
                sgn = -1.0 if W[i, i, ll] < 0.0 else 1.0
                L[r, i, ll] = W[r, i, ll] * sgn if r >= i else 0.0


@_jit
def _points_b(x: np.ndarray, S: np.ndarray, X: np.ndarray, npt: int, nl: int) -> None:
    n = x.shape[0]
    sq_n = math.sqrt(npt)
    for i in range(npt):
        for r in range(n):
            for ll in range(nl):
                d = sq_n * S[r, i, ll]
                X[r, i, ll] = x[r, ll] + d
                X[r, i + npt, ll] = x[r, ll] - d


@_jit
def _f_b(veh: np.ndarray, X: np.ndarray, a_t: np.ndarray, h: float, n_sub: int, Y: np.ndarray, n_pts: int,
         n_core: int, nl: int) -> None:
    """RK4 of every point of every lane (the arithmetic of sckf_numba._f_point)."""
    n = X.shape[0]
    for col in range(n_pts):
        for ll in range(nl):
            s0, s1, s2, s3, s4 = _rk4_car(veh, X[0, col, ll], X[1, col, ll], X[2, col, ll], X[3, col, ll],
                                          X[4, col, ll], a_t[ll], h, n_sub)
            Y[0, col, ll] = s0
            Y[1, col, ll] = s1
            Y[2, col, ll] = s2
            Y[3, col, ll] = s3
            Y[4, col, ll] = s4
        for r in range(NX, n_core):
            for ll in range(nl):
                Y[r, col, ll] = X[r, col, ll]
        if n > n_core:
            for ll in range(nl):
                Y[n_core, col, ll] = X[4, col, ll]
            for r in range(n_core + 1, n):
                for ll in range(nl):
                    Y[r, col, ll] = X[r - 1, col, ll]


@_jit
def _predict_b(x, S, vv, gg, veh, cfg, sq_tab, qm, X, Y, W, nl, npt, n_core, a_t, iv, tmp):
    """Eq. 16-19 for every lane: the cubature points through the quarter car, their mean, and S from tria."""
    n = x.shape[0]
    n_pts = 2 * npt
    cc = 1.0 / math.sqrt(n_pts)
    _points_b(x, S, X, npt, nl)
    n_sub = int(cfg[C_NSUB])
    h = cfg[C_DT] / n_sub
    for ll in range(nl):
        a_t[ll] = cfg[C_AS] * vv[ll]
        iv[ll] = int(vv[ll] / cfg[C_DV] + 0.5)
        tmp[0, ll] = math.sqrt(gg[ll])
    _f_b(veh, X, a_t, h, n_sub, Y, n_pts, n_core, nl)
    s = tmp[1]
    for r in range(n):
        for ll in range(nl):
            s[ll] = 0.0
        for c in range(n_pts):
            for ll in range(nl):
                s[ll] += Y[r, c, ll]
        for ll in range(nl):
            x[r, ll] = s[ll] / n_pts
    m = _predict_matrix(x, S, Y, W, cfg, sq_tab, qm, iv, tmp, nl, npt, n_core, cc)
    _tria_b(W, n, m, S, nl, tmp[2], tmp[3], tmp[4], tmp[5])


@_jit
def _predict_matrix(x, S, Y, W, cfg, sq_tab, qm, iv, tmp, nl, npt, n_core, cc) -> int:
    """Eq. 19's compound matrix [points - mean, the lag block, sqrt(Q)] in W; returns its column count."""
    n = x.shape[0]
    n_pts = 2 * npt
    n_h = n - npt
    use_qm = cfg[C_USEQM] > 0.0
    nq = qm.shape[0]
    m = n_pts + n_h + NX + (nq if use_qm else 0)
    for r in range(n):
        for c in range(n_pts):
            for ll in range(nl):
                W[r, c, ll] = (Y[r, c, ll] - x[r, ll]) * cc
        for c in range(n_h):
            for ll in range(nl):
                W[r, n_pts + c, ll] = S[r - 1, npt + c, ll] if r > n_core else 0.0
        for c in range(NX):
            if r < NX:
                for ll in range(nl):
                    W[r, n_pts + n_h + c, ll] = tmp[0, ll] * sq_tab[iv[ll], r, c]
            else:
                for ll in range(nl):
                    W[r, n_pts + n_h + c, ll] = 0.0
        if use_qm:
            for c in range(nq):
                q = qm[r] if r == c else 0.0
                for ll in range(nl):
                    W[r, n_pts + n_h + NX + c, ll] = q
    return m


@_jit_inline
def _reset_lane(ll: int, x, S, S0, n_reinit, n_init, nis_ema) -> None:
    """Re-initialise lane ``ll``: x = 0, S = S0, counters as after a fresh start (FLAG_REINIT is the caller's)."""
    nx = x.shape[0]
    for r in range(nx):
        x[r, ll] = 0.0
        for c in range(nx):
            S[r, c, ll] = S0[r, c]
    n_reinit[ll] += 1
    n_init[ll] = 0
    nis_ema[ll] = float(NZ)


@_jit
def _copy_state(x, S, xd, Sd, nl: int) -> None:
    """(xd, Sd) = (x, S) over all lanes (the fallback kept while some lanes predict or fail to update)."""
    nx = x.shape[0]
    for r in range(nx):
        for ll in range(nl):
            xd[r, ll] = x[r, ll]
        for c in range(nx):
            for ll in range(nl):
                Sd[r, c, ll] = S[r, c, ll]


@_jit_inline
def _restore_lane(ll: int, x, S, xs, Ss) -> None:
    nx = x.shape[0]
    for r in range(nx):
        x[r, ll] = xs[r, ll]
        for c in range(nx):
            S[r, c, ll] = Ss[r, c, ll]


@_jit
def _lane_inputs(k: int, v0: int, nl: int, t, speed, gq, sv: int, sg: int, cfg, S0, x, S, started, t_last, n_init,
                 n_reinit, v_last, nis_ema, vv, gg, steps, fl) -> int:
    """Sample k's speed, gq and prediction steps per lane (a gap beyond max_gap re-initialises the lane);
    returns the most steps any lane takes."""
    per_vehicle_t = t.ndim == 2 and t.shape[1] > 1
    dt_ns = cfg[C_DT] * 1e9
    max_gap = int(cfg[C_MAXGAP])
    max_steps = 0
    for ll in range(nl):
        vi = v0 + ll
        f = 0
        v = speed[k, vi * sv]
        if not math.isfinite(v):
            v = v_last[ll]
        v = min(abs(v), cfg[C_VMAX])
        v_last[ll] = v
        vv[ll] = v
        g = gq[k, vi * sg]
        if not (math.isfinite(g) and g > 0.0):
            g = cfg[C_GQNOM]
        gg[ll] = g
        tk = t[k, vi] if per_vehicle_t else t[k, 0]
        st = 0
        if started[ll] != 0:
            st = int(math.floor((tk - t_last[ll]) / dt_ns + 0.5))
            if st > max_gap:
                _reset_lane(ll, x, S, S0, n_reinit, n_init, nis_ema)
                f |= FLAG_REINIT
                st = 0
            elif st > 1:
                f |= FLAG_GAP
        st = max(st, 0)
        steps[ll] = st
        max_steps = max(max_steps, st)
        started[ll] = 1
        t_last[ll] = tk
        fl[ll] = f
    return max_steps


@_jit
def _measure(k: int, v0: int, nl: int, z, veh, cfg, x, S, X, Z, zm, zz, valid, npt: int, bias: bool, o_zp) -> bool:
    """Eq. 20-21: the predicted measurement zm from the cubature points; zz the measurement used (the
    prediction where a sample is invalid or saturated); returns whether any lane's sample is invalid."""
    n_pts = 2 * npt
    sat = cfg[C_SAT]
    _points_b(x, S, X, npt, nl)
    for ll in range(nl):
        zm[0, ll] = 0.0
        zm[1, ll] = 0.0
    for c in range(n_pts):
        for ll in range(nl):
            a_s, a_u = _accel(veh, X[0, c, ll], X[1, c, ll], X[2, c, ll], X[3, c, ll], X[4, c, ll])
            if bias:
                a_s += X[NX, c, ll]
                a_u += X[NX + 1, c, ll]
            Z[0, c, ll] = a_s
            Z[1, c, ll] = a_u
            zm[0, ll] += a_s
            zm[1, ll] += a_u
    any_invalid = False
    for ll in range(nl):
        zm[0, ll] /= n_pts
        zm[1, ll] /= n_pts
        o_zp[k, v0 + ll, 0] = zm[0, ll]
        o_zp[k, v0 + ll, 1] = zm[1, ll]
        z0 = z[k, v0 + ll, 0]
        z1 = z[k, v0 + ll, 1]
        ok = math.isfinite(z0) and math.isfinite(z1) and abs(z0) < sat and abs(z1) < sat
        valid[ll] = ok
        zz[0, ll] = z0 if ok else zm[0, ll]
        zz[1, ll] = z1 if ok else zm[1, ll]
        if not ok:
            any_invalid = True
    return any_invalid


@_jit
def _update(nl: int, cfg, x, S, X, Z, zm, zz, W, L, tmp, npt: int) -> None:
    """Eq. 22-25: the square-root measurement update of every lane (e0, e1 left in tmp[6], tmp[7])."""
    nx = x.shape[0]
    m = _update_matrix(nl, cfg, x, S, X, Z, zm, W, npt)
    _tria_b(W, NZ + nx, m, L, nl, tmp[2], tmp[3], tmp[4], tmp[5])
    e0 = tmp[6]
    e1 = tmp[7]
    for ll in range(nl):
        e0[ll] = (zz[0, ll] - zm[0, ll]) / L[0, 0, ll]
        e1[ll] = (zz[1, ll] - zm[1, ll] - L[1, 0, ll] * e0[ll]) / L[1, 1, ll]
    for r in range(nx):
        for ll in range(nl):
            x[r, ll] += L[NZ + r, 0, ll] * e0[ll] + L[NZ + r, 1, ll] * e1[ll]
        for c in range(nx):
            for ll in range(nl):
                S[r, c, ll] = L[NZ + r, NZ + c, ll]


@_jit
def _update_matrix(nl: int, cfg, x, S, X, Z, zm, W, npt: int) -> int:
    """Eq. 23's compound matrix [measurement and state deviations, sqrt(R), the lag block] in W; returns its
    column count."""
    nx = x.shape[0]
    n_pts = 2 * npt
    cc = 1.0 / math.sqrt(n_pts)
    m = n_pts + NZ + (nx - npt)
    for r in range(NZ + nx):
        for c in range(m):
            for ll in range(nl):
                W[r, c, ll] = 0.0
    for c in range(n_pts):
        for ll in range(nl):
            W[0, c, ll] = (Z[0, c, ll] - zm[0, ll]) * cc
            W[1, c, ll] = (Z[1, c, ll] - zm[1, ll]) * cc
        for r in range(nx):
            for ll in range(nl):
                W[NZ + r, c, ll] = (X[r, c, ll] - x[r, ll]) * cc
    for ll in range(nl):
        W[0, n_pts, ll] = cfg[C_SR0]
        W[1, n_pts + 1, ll] = cfg[C_SR1]
    for c in range(nx - npt):
        for r in range(nx):
            for ll in range(nl):
                W[NZ + r, n_pts + NZ + c, ll] = S[r, npt + c, ll]
    return m


@_jit_inline
def _lane_healthy(ll: int, x, S, cfg, n_core: int) -> bool:
    """No NaN or inf in (x, S), and positions and velocities inside the divergence bounds."""
    nx = x.shape[0]
    for r in range(nx):
        if not math.isfinite(x[r, ll]):
            return False
        for c in range(nx):
            if not math.isfinite(S[r, c, ll]):
                return False
    pb = cfg[C_POSB]
    vb = cfg[C_VELB]
    if (abs(x[0, ll]) > pb or abs(x[2, ll]) > pb or abs(x[4, ll]) > pb
            or abs(x[1, ll]) > vb or abs(x[3, ll]) > vb):
        return False
    for r in range(n_core, nx):
        if abs(x[r, ll]) > pb:
            return False
    return True


@_jit
def _finish_lanes(k: int, v0: int, nl: int, fl, valid, zz, zm, e0, e1, x, S, xs, Ss, S0, veh, cfg, n_core: int,
                  i_lag: int, bias: bool, n_init, n_reinit, nis_ema, o_x, o_szr, o_zq, o_in, o_nis, o_ema, o_fl,
                  o_zl, o_szl) -> None:
    """Every lane after sample k: the innovation and NIS (or the state kept on an invalid sample), the
    divergence guard, the convergence flag and the outputs."""
    lam = cfg[C_LAM]
    for ll in range(nl):
        vi = v0 + ll
        f = fl[ll]
        if valid[ll]:
            nis = e0[ll] * e0[ll] + e1[ll] * e1[ll]
            f |= FLAG_UPDATED
            o_in[k, vi, 0] = zz[0, ll] - zm[0, ll]
            o_in[k, vi, 1] = zz[1, ll] - zm[1, ll]
            o_nis[k, vi] = nis
            nis_ema[ll] = (1.0 - lam) * nis_ema[ll] + lam * nis
        else:
            _restore_lane(ll, x, S, xs, Ss)
            f |= FLAG_INVALID
            o_in[k, vi, 0] = 0.0
            o_in[k, vi, 1] = 0.0
            o_nis[k, vi] = 0.0
        n_init[ll] += 1
        if not _lane_healthy(ll, x, S, cfg, n_core) or not (nis_ema[ll] <= cfg[C_DIV]):
            _reset_lane(ll, x, S, S0, n_reinit, n_init, nis_ema)
            f |= FLAG_REINIT
        if n_init[ll] >= cfg[C_WARM] and cfg[C_LO] <= nis_ema[ll] <= cfg[C_HI]:
            f |= FLAG_CONVERGED
        _lane_outputs(k, vi, ll, f, x, S, veh, i_lag, bias, nis_ema, o_x, o_szr, o_zq, o_ema, o_fl, o_zl, o_szl)


@_jit_inline
def _lane_outputs(k: int, vi: int, ll: int, f: int, x, S, veh, i_lag: int, bias: bool, nis_ema, o_x, o_szr, o_zq,
                  o_ema, o_fl, o_zl, o_szl) -> None:
    nx = x.shape[0]
    p44 = 0.0
    pll = 0.0
    for c in range(nx):
        o_x[k, vi, c] = x[c, ll]
        p44 += S[4, c, ll] * S[4, c, ll]
        pll += S[i_lag, c, ll] * S[i_lag, c, ll]
    o_szr[k, vi] = math.sqrt(p44)
    o_zl[k, vi] = x[i_lag, ll]
    o_szl[k, vi] = math.sqrt(pll)
    a_s, a_u = _accel(veh, x[0, ll], x[1, ll], x[2, ll], x[3, ll], x[4, ll])
    if bias:
        a_s += x[NX, ll]
        a_u += x[NX + 1, ll]
    o_zq[k, vi, 0] = a_s
    o_zq[k, vi, 1] = a_u
    o_ema[k, vi] = nis_ema[ll]
    o_fl[k, vi] = f


@_jit
def _block(v0: int, nl: int, x_all, S_all, ist_all, fst_all, t, z, speed, gq, veh, cfg, sq_tab, qm, S0,
           o_x, o_szr, o_zp, o_zq, o_in, o_nis, o_ema, o_fl, o_zl, o_szl) -> None:
    """The filter loop for lanes v0 .. v0 + nl - 1, all samples (lane-last working arrays)."""
    n = t.shape[0]
    nx = x_all.shape[1]
    n_lag = int(cfg[C_NLAG])
    n_core = nx - n_lag
    bias = n_core > NX
    i_lag = nx - 1 if n_lag > 0 else 4
    npt = n_core if cfg[C_LAGCORE] > 0.0 else nx
    V = z.shape[1]
    sv = 1 if speed.shape[1] == V else 0  # a speed (gq) column per vehicle, or one for all
    sg = 1 if gq.shape[1] == V else 0
    x = np.empty((nx, nl))
    S = np.empty((nx, nx, nl))
    xs = np.empty((nx, nl))
    Ss = np.empty((nx, nx, nl))
    X = np.empty((nx, 2 * nx, nl))
    Y = np.empty((nx, 2 * nx, nl))
    Z = np.empty((NZ, 2 * nx, nl))
    zm = np.empty((NZ, nl))
    W = np.empty((NZ + nx, 3 * nx + NX, nl))
    L = np.empty((NZ + nx, NZ + nx, nl))
    tmp = np.empty((8, nl))
    a_t = np.empty(nl)
    iv = np.empty(nl, np.int64)
    vv = np.empty(nl)
    gg = np.empty(nl)
    steps = np.empty(nl, np.int64)
    fl = np.empty(nl, np.int64)
    valid = np.empty(nl, np.bool_)
    zz = np.empty((NZ, nl))
    started = np.empty(nl, np.int64)
    t_last = np.empty(nl, np.int64)
    n_init = np.empty(nl, np.int64)
    n_reinit = np.empty(nl, np.int64)
    v_last = np.empty(nl)
    nis_ema = np.empty(nl)
    _load_lanes(v0, nl, x_all, S_all, ist_all, fst_all, x, S, started, t_last, n_init, n_reinit, v_last, nis_ema)
    for k in range(n):
        max_steps = _lane_inputs(k, v0, nl, t, speed, gq, sv, sg, cfg, S0, x, S, started, t_last, n_init,
                                 n_reinit, v_last, nis_ema, vv, gg, steps, fl)
        for s_i in range(max_steps):
            partial = False
            for ll in range(nl):
                if steps[ll] <= s_i:
                    partial = True
            if partial:
                _copy_state(x, S, xs, Ss, nl)
            _predict_b(x, S, vv, gg, veh, cfg, sq_tab, qm, X, Y, W, nl, npt, n_core, a_t, iv, tmp)
            if partial:
                for ll in range(nl):
                    if steps[ll] <= s_i:
                        _restore_lane(ll, x, S, xs, Ss)
        if _measure(k, v0, nl, z, veh, cfg, x, S, X, Z, zm, zz, valid, npt, bias, o_zp):
            _copy_state(x, S, xs, Ss, nl)
        _update(nl, cfg, x, S, X, Z, zm, zz, W, L, tmp, npt)
        _finish_lanes(k, v0, nl, fl, valid, zz, zm, tmp[6], tmp[7], x, S, xs, Ss, S0, veh, cfg, n_core, i_lag,
                      bias, n_init, n_reinit, nis_ema, o_x, o_szr, o_zq, o_in, o_nis, o_ema, o_fl, o_zl, o_szl)
    _store_lanes(v0, nl, x_all, S_all, ist_all, fst_all, x, S, started, t_last, n_init, n_reinit, v_last, nis_ema)


@_jit
def _load_lanes(v0: int, nl: int, x_all, S_all, ist_all, fst_all, x, S, started, t_last, n_init, n_reinit,
                v_last, nis_ema) -> None:
    nx = x.shape[0]
    for ll in range(nl):
        for r in range(nx):
            x[r, ll] = x_all[v0 + ll, r]
            for c in range(nx):
                S[r, c, ll] = S_all[v0 + ll, r, c]
        started[ll] = ist_all[v0 + ll, 0]
        t_last[ll] = ist_all[v0 + ll, 1]
        n_init[ll] = ist_all[v0 + ll, 2]
        n_reinit[ll] = ist_all[v0 + ll, 3]
        v_last[ll] = fst_all[v0 + ll, 0]
        nis_ema[ll] = fst_all[v0 + ll, 1]


@_jit
def _store_lanes(v0: int, nl: int, x_all, S_all, ist_all, fst_all, x, S, started, t_last, n_init, n_reinit,
                 v_last, nis_ema) -> None:
    nx = x.shape[0]
    for ll in range(nl):
        for r in range(nx):
            x_all[v0 + ll, r] = x[r, ll]
            for c in range(nx):
                S_all[v0 + ll, r, c] = S[r, c, ll]
        ist_all[v0 + ll, 0] = started[ll]
        ist_all[v0 + ll, 1] = t_last[ll]
        ist_all[v0 + ll, 2] = n_init[ll]
        ist_all[v0 + ll, 3] = n_reinit[ll]
        fst_all[v0 + ll, 0] = v_last[ll]
        fst_all[v0 + ll, 1] = nis_ema[ll]


@_jit
def sckf_batched_kernel(block: int, x_all, S_all, ist_all, fst_all, t, z, speed, gq, veh, cfg, sq_tab, qm, S0,
                        o_x, o_szr, o_zp, o_zq, o_in, o_nis, o_ema, o_fl, o_zl, o_szl) -> None:
    V = z.shape[1]
    for v0 in range(0, V, block):
        nl = min(block, V - v0)
        _block(v0, nl, x_all, S_all, ist_all, fst_all, t, z, speed, gq, veh, cfg, sq_tab, qm, S0,
               o_x, o_szr, o_zp, o_zq, o_in, o_nis, o_ema, o_fl, o_zl, o_szl)


def _as_nv(a: np.ndarray | float, n: int, V: int, name: str) -> np.ndarray:
    """(N, 1) for a scalar or (N,), (N, V) for (N, V): contiguous float64."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0:
        return np.full((n, 1), float(arr))
    if arr.shape == (n,):
        return np.ascontiguousarray(arr.reshape(n, 1))
    if arr.shape == (n, V):
        return np.ascontiguousarray(arr)
    raise ValueError(f"{name} must be a scalar, ({n},) or ({n}, {V}), got {arr.shape}")


def sckf_run_batched(states: SckfBatchState | Sequence[SckfState], t_ns: np.ndarray, z: np.ndarray,
                     speed: np.ndarray | float, params: SckfParams, gq: np.ndarray | float | None = None,
                     block: int = 64) -> tuple[SckfBatchState, SckfOutputs]:
    """SCKF of V vehicles over N samples: z (N, V, 2); t_ns (N,) shared or (N, V); speed, gq:
    scalar, (N,) or (N, V) (gq None: params.gq_nominal). Returns the new SckfBatchState and
    SckfOutputs with a vehicle axis (x (N, V, nx), sigma_zr (N, V), flags (N, V), ...)."""
    st = states if isinstance(states, SckfBatchState) else SckfBatchState.stack(list(states))
    zz = np.ascontiguousarray(z, dtype=np.float64)
    if zz.ndim != 3 or zz.shape[2] != NZ:
        raise ValueError(f"z must have shape (N, V, {NZ}), got {zz.shape}")
    n, V = zz.shape[0], zz.shape[1]
    if st.n_vehicles != V:
        raise ValueError(f"{st.n_vehicles} states for {V} vehicles")
    nx = params.nx
    if st.x.shape != (V, nx):
        raise ValueError(f"state x has shape {st.x.shape}, params want ({V}, {nx})")
    t = np.asarray(t_ns, dtype=np.int64)
    if t.shape == (n,):
        t = np.ascontiguousarray(t.reshape(n, 1))
    elif t.shape == (n, V):
        t = np.ascontiguousarray(t)
    else:
        raise ValueError(f"t_ns must be ({n},) or ({n}, {V}), got {t.shape}")
    vv = _as_nv(speed, n, V, "speed")
    gg = _as_nv(params.gq_nominal if gq is None else gq, n, V, "gq")
    x = np.array(st.x, dtype=np.float64)
    S = np.array(st.S, dtype=np.float64)
    ist = np.ascontiguousarray(np.column_stack([st.started.astype(np.int64), st.t_ns, st.n_since_init, st.n_reinit]),
                               dtype=np.int64)
    fst = np.ascontiguousarray(np.column_stack([st.v_last, st.nis_ema]), dtype=np.float64)
    out = SckfOutputs(
        x=np.zeros((n, V, nx)), sigma_zr=np.zeros((n, V)), z_pred=np.zeros((n, V, NZ)), z_post=np.zeros((n, V, NZ)),
        innov=np.zeros((n, V, NZ)), nis=np.zeros((n, V)), nis_ema=np.zeros((n, V)), flags=np.zeros((n, V), np.uint8),
        zr_lag=np.zeros((n, V)), sigma_zr_lag=np.zeros((n, V)),
    )
    sckf_batched_kernel(int(max(1, block)), x, S, ist, fst, t, zz, vv, gg, *_model_arrays(params),
                        out.x, out.sigma_zr, out.z_pred, out.z_post, out.innov, out.nis, out.nis_ema, out.flags,
                        out.zr_lag, out.sigma_zr_lag)
    new = SckfBatchState(x=x, S=S, t_ns=ist[:, 1].copy(), started=ist[:, 0] != 0, v_last=fst[:, 0].copy(),
                         nis_ema=fst[:, 1].copy(), n_since_init=ist[:, 2].copy(), n_reinit=ist[:, 3].copy())
    return new, out
