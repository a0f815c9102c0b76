"""Compiled SCKF (numba, whole loop compiled, hand-written Householder triangularisation).

The same filter, equations (Eq. 16-25) and bookkeeping as the numpy reference in sckf.py
(see its docstring for the symbol table, the hostile-input rules and the bias argument);
the two agree to 1e-9 (tests/kernels/test_sckf.py). One compiled specialisation: every
array is passed C-contiguous float64 (times int64), the trace arrays have length 0 when no
trace is wanted.

Fixed lag (SckfParams.lag = L, sckf.py docstring): the state is [car + road (5), biases (0 or
2), zr_{k-1} .. zr_{k-L}]; n_core = nx - L (cfg[C_NLAG] = L). In f the history of each point
shifts, r_1 <- zr (the point's zr before the step), r_j <- r_{j-1}; Q and the q_model columns
are zero on those rows; h reads the biases at rows 5, 6 only when n_core > 5. The outputs
zr_lag, sigma_zr_lag are row nx - 1 of x and S (row 4 when L = 0). With L = 0 every loop over
the history is empty: the arithmetic is that of the filter without lag, bit for bit.
lag_points "core" (cfg[C_LAGCORE] = 1): the points span the first npt = n_core columns of S
only, and the history-only columns enter the two triangularisations directly (shifted by J in
the time update), as in sckf.py.

Tria(A), A of n x m (n <= m): Householder reflections applied from the right zero row i to
the right of the diagonal (an LQ decomposition A = L Q); columns of L with a negative
diagonal are flipped, so L is the unique Cholesky factor of A A^T when that is positive
definite.

>>> import numpy as np
>>> from roadstream.kernels.sckf import SckfParams, sckf_init
>>> p = SckfParams()
>>> t = np.arange(4, dtype=np.int64) * 10_000_000
>>> st, out = sckf_run(sckf_init(p), t, np.zeros((4, 2)), 10.0, p)
>>> out.x.shape
(4, 7)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from roadstream.kernels.force_law import accel as _accel  # the one force law (Eq. 3-5)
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
    prepare_inputs,
)

__all__ = ["sckf_run", "sckf_run_traced", "SckfTrace", "tria_nb"]


_jit = nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True)


@_jit
def tria_nb(W: np.ndarray, n: int, m: int, L: np.ndarray) -> None:
    """L (n x n) lower, positive diagonal, L L^T = W W^T; W (n x m, rows used) is overwritten."""
    for i in range(n):
        nrm2 = 0.0
        for j in range(i, m):
            nrm2 += W[i, j] * W[i, j]
        nrm = math.sqrt(nrm2)
        if nrm > 0.0:
            x0 = W[i, i]
            alpha = -nrm if x0 > 0.0 else nrm  # reflect row i onto alpha e_i
            v0 = x0 - alpha
            vnorm2 = nrm2 - x0 * x0 + v0 * v0
            if vnorm2 > 0.0:
                beta = 2.0 / vnorm2
                for r in range(i + 1, n):
                    dot = W[r, i] * v0
                    for j in range(i + 1, m):
                        dot += W[r, j] * W[i, j]
                    dot *= beta
                    W[r, i] -= dot * v0
                    for j in range(i + 1, m):
                        W[r, j] -= dot * W[i, j]
            W[i, i] = alpha
            for j in range(i + 1, m):
                W[i, j] = 0.0
    for i in range(n):
        sgn = -1.0 if W[i, i] < 0.0 else 1.0
        for r in range(n):
            L[r, i] = W[r, i] * sgn if r >= i else 0.0


@nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True, inline="always")
def _rk4_car(veh: np.ndarray, s0: float, s1: float, s2: float, s3: float, s4: float, a_t: float, h: float,
             n_sub: int) -> tuple[float, float, float, float, float]:
    """n_sub RK4 steps of the car + road mean [zs, zs', zu, zu', zr] (also sckf_batched's f).

    The four stages share one call of the force law: numba inlines the law at every call site, and one
    site compiles in a fraction of the time of four (the cold start, issue 14). The sums run in the order
    of s + h/6 (k1 + 2 k2 + 2 k3 + k4), so the result is that of the stages written out, bit for bit
    (tests/kernels/test_numba_compile.py)."""
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n_sub):
        t0, t1, t2, t3, t4 = s0, s1, s2, s3, s4
        q0 = q1 = q2 = q3 = q4 = 0.0
        for j in range(4):
            a_s, a_u = _accel(veh, t0, t1, t2, t3, t4)
            k0, k1, k2, k3, k4 = t1, a_s, t3, a_u, -a_t * t4
            if j == 0:
                q0, q1, q2, q3, q4 = k0, k1, k2, k3, k4
            elif j == 3:
                q0, q1, q2, q3, q4 = q0 + k0, q1 + k1, q2 + k2, q3 + k3, q4 + k4
            else:
                q0, q1, q2, q3, q4 = q0 + 2.0 * k0, q1 + 2.0 * k1, q2 + 2.0 * k2, q3 + 2.0 * k3, q4 + 2.0 * k4
            c = h if j == 2 else hh
            t0, t1, t2, t3, t4 = s0 + c * k0, s1 + c * k1, s2 + c * k2, s3 + c * k3, s4 + c * k4
        s0 = s0 + h6 * q0
        s1 = s1 + h6 * q1
        s2 = s2 + h6 * q2
        s3 = s3 + h6 * q3
        s4 = s4 + h6 * q4
    return s0, s1, s2, s3, s4


@_jit
def _f_point(veh: np.ndarray, X: np.ndarray, col: int, a_t: float, h: float, n_sub: int, Y: np.ndarray,
             n_core: int) -> None:
    """RK4 of the car + road mean for one point (column col of X) into column col of Y; biases
    (rows 5 .. n_core - 1) constant, road history (rows n_core ..) shifted by one."""
    s0, s1, s2, s3, s4 = _rk4_car(veh, X[0, col], X[1, col], X[2, col], X[3, col], X[4, col], a_t, h, n_sub)
    Y[0, col] = s0
    Y[1, col] = s1
    Y[2, col] = s2
    Y[3, col] = s3
    Y[4, col] = s4
    for r in range(NX, n_core):  # biases: constant
        Y[r, col] = X[r, col]
    n = X.shape[0]
    if n > n_core:  # road history: r_1 <- zr, r_j <- r_{j-1}
        Y[n_core, col] = X[4, col]
        for r in range(n_core + 1, n):
            Y[r, col] = X[r - 1, col]


@_jit
def _points(x: np.ndarray, S: np.ndarray, X: np.ndarray, npt: int) -> None:
    n = x.shape[0]
    sq_n = math.sqrt(npt)
    for i in range(npt):  # X_i = x + S xi_i, xi = sqrt(npt) [I, -I], npt = n or n_core  (Eq. 16, 20)
        for r in range(n):
            d = sq_n * S[r, i]
            X[r, i] = x[r] + d
            X[r, i + npt] = x[r] - d


@_jit
def _npt(n: int, cfg: np.ndarray) -> int:
    return n - int(cfg[C_NLAG]) if cfg[C_LAGCORE] > 0.0 else n


@_jit
def predict_nb(x: np.ndarray, S: np.ndarray, v: float, gq: float, veh: np.ndarray, cfg: np.ndarray,
               sq_tab: np.ndarray, qm: np.ndarray, X: np.ndarray, Y: np.ndarray, W: np.ndarray) -> None:
    """Time update in place on x, S (Eq. 16-19)."""
    n = x.shape[0]
    npt = _npt(n, cfg)
    n_pts = 2 * npt
    n_h = n - npt  # history-only columns carried exactly ("core")
    cc = 1.0 / math.sqrt(n_pts)
    _points(x, S, X, npt)
    n_sub = int(cfg[C_NSUB])
    h = cfg[C_DT] / n_sub
    a_t = cfg[C_AS] * v
    n_core = n - int(cfg[C_NLAG])
    for c in range(n_pts):
        _f_point(veh, X, c, a_t, h, n_sub, Y, n_core)  # Eq. 17
    for r in range(n):
        s = 0.0
        for c in range(n_pts):
            s += Y[r, c]
        x[r] = s / n_pts  # Eq. 18
    iv = int(v / cfg[C_DV] + 0.5)
    g = math.sqrt(gq)
    use_qm = cfg[C_USEQM] > 0.0
    nq = qm.shape[0]  # n_core: no model noise on the road history
    m = n_pts + n_h + NX + (nq if use_qm else 0)
    for r in range(n):
        for c in range(n_pts):
            W[r, c] = (Y[r, c] - x[r]) * cc
        for c in range(n_h):  # J S_h: r_1 <- zr (0 here), r_j <- r_{j-1}
            W[r, n_pts + c] = S[r - 1, npt + c] if r > n_core else 0.0
        for c in range(NX):
            W[r, n_pts + n_h + c] = g * sq_tab[iv, r, c] if r < NX else 0.0
        if use_qm:
            for c in range(nq):
                W[r, n_pts + n_h + NX + c] = qm[r] if r == c else 0.0
    tria_nb(W, n, m, S)  # Eq. 19


@_jit
def _measure(x: np.ndarray, S: np.ndarray, veh: np.ndarray, X: np.ndarray, Z: np.ndarray, zm: np.ndarray,
             bias: bool, npt: int) -> None:
    n_pts = 2 * npt
    _points(x, S, X, npt)  # Eq. 20
    zm[0] = 0.0
    zm[1] = 0.0
    for c in range(n_pts):
        a_s, a_u = _accel(veh, X[0, c], X[1, c], X[2, c], X[3, c], X[4, c])  # Eq. 21
        if bias:
            a_s += X[NX, c]
            a_u += X[NX + 1, c]
        Z[0, c] = a_s
        Z[1, c] = a_u
        zm[0] += a_s
        zm[1] += a_u
    zm[0] /= n_pts
    zm[1] /= n_pts


@_jit
def _update(x: np.ndarray, S: np.ndarray, X: np.ndarray, Z: np.ndarray, zm: np.ndarray, z0: float, z1: float,
            cfg: np.ndarray, W: np.ndarray, L: np.ndarray) -> float:
    """Measurement update in place on x, S (Eq. 22-25); returns NIS."""
    n = x.shape[0]
    npt = _npt(n, cfg)
    n_pts = 2 * npt
    cc = 1.0 / math.sqrt(n_pts)
    m = n_pts + NZ + (n - npt)
    for r in range(NZ + n):
        for c in range(m):
            W[r, c] = 0.0
    for c in range(n_pts):
        W[0, c] = (Z[0, c] - zm[0]) * cc
        W[1, c] = (Z[1, c] - zm[1]) * cc
        for r in range(n):
            W[NZ + r, c] = (X[r, c] - x[r]) * cc
    W[0, n_pts] = cfg[C_SR0]
    W[1, n_pts + 1] = cfg[C_SR1]
    for c in range(n - npt):  # "core": history-only columns, h ignores them
        for r in range(n):
            W[NZ + r, n_pts + NZ + c] = S[r, npt + c]
    tria_nb(W, NZ + n, m, L)  # [[Szz, 0], [Pxz Szz^-T, S+]]
    e0 = (z0 - zm[0]) / L[0, 0]  # e = Szz^-1 (z - z-)
    e1 = (z1 - zm[1] - L[1, 0] * e0) / L[1, 1]
    for r in range(n):
        x[r] += L[NZ + r, 0] * e0 + L[NZ + r, 1] * e1  # Eq. 24
        for c in range(n):
            S[r, c] = L[NZ + r, NZ + c]  # Eq. 25
    return e0 * e0 + e1 * e1


@_jit
def _state_ok(x: np.ndarray, S: np.ndarray, cfg: np.ndarray) -> bool:
    n = x.shape[0]
    n_core = n - int(cfg[C_NLAG])
    for r in range(n):
        if not math.isfinite(x[r]):
            return False
        for c in range(n):
            if not math.isfinite(S[r, c]):
                return False
    pb = cfg[C_POSB]
    vb = cfg[C_VELB]
    if abs(x[0]) > pb or abs(x[2]) > pb or abs(x[4]) > pb or abs(x[1]) > vb or abs(x[3]) > vb:
        return False
    for r in range(n_core, n):
        if abs(x[r]) > pb:
            return False
    return True


@_jit
def _reinit(x: np.ndarray, S: np.ndarray, S0: np.ndarray) -> None:
    n = x.shape[0]
    for r in range(n):
        x[r] = 0.0
        for c in range(n):
            S[r, c] = S0[r, c]


@_jit
def _write_outputs(k: int, x: np.ndarray, S: np.ndarray, veh: np.ndarray, bias: bool, i_lag: int, nis_ema: float,
                   fl: int, o_x: np.ndarray, o_szr: np.ndarray, o_zl: np.ndarray, o_szl: np.ndarray, o_zq: np.ndarray,
                   o_ema: np.ndarray, o_fl: np.ndarray) -> None:
    """Sample k's outputs: the posterior, sigma of zr and of the lagged road, a_cal = h(x+), NIS EMA, flags."""
    nx = x.shape[0]
    p44 = 0.0
    pll = 0.0
    for c in range(nx):
        o_x[k, c] = x[c]
        p44 += S[4, c] * S[4, c]
        pll += S[i_lag, c] * S[i_lag, c]
    o_szr[k] = math.sqrt(p44)
    o_zl[k] = x[i_lag]
    o_szl[k] = math.sqrt(pll)
    a_s, a_u = _accel(veh, x[0], x[1], x[2], x[3], x[4])  # a_cal = h(x+)
    if bias:
        a_s += x[NX]
        a_u += x[NX + 1]
    o_zq[k, 0] = a_s
    o_zq[k, 1] = a_u
    o_ema[k] = nis_ema
    o_fl[k] = fl


@_jit
def _write_trace(k: int, x: np.ndarray, S: np.ndarray, link: int, v: float, g: float, tr_x: np.ndarray,
                 tr_S: np.ndarray, tr_link: np.ndarray, tr_v: np.ndarray, tr_gq: np.ndarray) -> None:
    """What the smoother needs of sample k (SckfTrace)."""
    nx = x.shape[0]
    for r in range(nx):
        tr_x[k, r] = x[r]
        for c in range(nx):
            tr_S[k, r, c] = S[r, c]
    tr_link[k] = link
    tr_v[k] = v
    tr_gq[k] = g


@_jit
def sckf_kernel(x: np.ndarray, S: np.ndarray, ist: np.ndarray, fst: np.ndarray,
                t: np.ndarray, z: np.ndarray, speed: np.ndarray, gq: np.ndarray,
                veh: np.ndarray, cfg: np.ndarray, sq_tab: np.ndarray, qm: np.ndarray, S0: np.ndarray,
                o_x: np.ndarray, o_szr: np.ndarray, o_zp: np.ndarray, o_zq: np.ndarray, o_in: np.ndarray,
                o_nis: np.ndarray,
                o_ema: np.ndarray, o_fl: np.ndarray, o_zl: np.ndarray, o_szl: np.ndarray,
                tr_x: np.ndarray, tr_S: np.ndarray, tr_link: np.ndarray, tr_v: np.ndarray, tr_gq: np.ndarray) -> None:
    """The filter loop. State in place: x, S, ist = [started, t_last, n_since_init, n_reinit],
    fst = [v_last, nis_ema]. Outputs o_*; trace tr_* when len(tr_link) == len(t)."""
    n = t.shape[0]
    trace = tr_link.shape[0] == n
    nx = x.shape[0]
    n_lag = int(cfg[C_NLAG])
    bias = nx - n_lag > NX
    i_lag = nx - 1 if n_lag > 0 else 4
    npt = _npt(nx, cfg)
    X = np.empty((nx, 2 * nx))
    Y = np.empty((nx, 2 * nx))
    Z = np.empty((NZ, 2 * nx))
    zm = np.empty(NZ)
    W = np.empty((NZ + nx, 3 * nx + NX))
    L = np.empty((NZ + nx, NZ + nx))
    dt_ns = cfg[C_DT] * 1e9
    max_gap = int(cfg[C_MAXGAP])
    sat = cfg[C_SAT]
    lam = cfg[C_LAM]
    started = ist[0]
    t_last = ist[1]
    n_init = ist[2]
    n_reinit = ist[3]
    v_last = fst[0]
    nis_ema = fst[1]
    for k in range(n):
        fl = 0
        link = 0
        v = speed[k]
        if not math.isfinite(v):
            v = v_last
        v = min(abs(v), cfg[C_VMAX])
        v_last = v
        g = gq[k]
        if not (math.isfinite(g) and g > 0.0):
            g = cfg[C_GQNOM]
        if started != 0:
            steps = int(math.floor((t[k] - t_last) / dt_ns + 0.5))
            if steps > max_gap:
                _reinit(x, S, S0)
                fl |= FLAG_REINIT
                n_reinit += 1
                n_init = 0
                nis_ema = float(NZ)
                link = -1
            else:
                if steps > 1:
                    fl |= FLAG_GAP
                if steps > 0:
                    link = steps
                for _ in range(steps):
                    predict_nb(x, S, v, g, veh, cfg, sq_tab, qm, X, Y, W)
        else:
            link = -1
        started = 1
        t_last = t[k]
        _measure(x, S, veh, X, Z, zm, bias, npt)
        o_zp[k, 0] = zm[0]
        o_zp[k, 1] = zm[1]
        z0 = z[k, 0]
        z1 = z[k, 1]
        if math.isfinite(z0) and math.isfinite(z1) and abs(z0) < sat and abs(z1) < sat:
            nis = _update(x, S, X, Z, zm, z0, z1, cfg, W, L)
            fl |= FLAG_UPDATED
            o_in[k, 0] = z0 - zm[0]
            o_in[k, 1] = z1 - zm[1]
            o_nis[k] = nis
            nis_ema = (1.0 - lam) * nis_ema + lam * nis  # EMA of NIS
        else:
            fl |= FLAG_INVALID
            o_in[k, 0] = 0.0
            o_in[k, 1] = 0.0
            o_nis[k] = 0.0
        n_init += 1
        if not _state_ok(x, S, cfg) or not (nis_ema <= cfg[C_DIV]):
            _reinit(x, S, S0)
            fl |= FLAG_REINIT
            n_reinit += 1
            n_init = 0
            nis_ema = float(NZ)
            link = -1
        if n_init >= cfg[C_WARM] and cfg[C_LO] <= nis_ema <= cfg[C_HI]:
            fl |= FLAG_CONVERGED
        _write_outputs(k, x, S, veh, bias, i_lag, nis_ema, fl, o_x, o_szr, o_zl, o_szl, o_zq, o_ema, o_fl)
        if trace:
            _write_trace(k, x, S, link, v, g, tr_x, tr_S, tr_link, tr_v, tr_gq)
    ist[0] = started
    ist[1] = t_last
    ist[2] = n_init
    ist[3] = n_reinit
    fst[0] = v_last
    fst[1] = nis_ema


@dataclass(frozen=True)
class SckfTrace:
    """What the smoother needs from the forward pass, per sample k: the posterior x (N, nx)
    and S (N, nx, nx); link[k] = number of predict steps from posterior k-1 to sample k
    (0: none, -1: chain broken by a (re)initialisation); v, gq used by those predicts."""

    x: np.ndarray
    S: np.ndarray
    link: np.ndarray
    v: np.ndarray
    gq: np.ndarray

    @staticmethod
    def concat(parts: list["SckfTrace"]) -> "SckfTrace":
        return SckfTrace(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in SckfTrace.__dataclass_fields__})


@functools.lru_cache(maxsize=64)
def _model_arrays(params: SckfParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # cached per (frozen, hashable) params: packing costs ~0.3 ms (chi-square quantiles), which a
    # live graph calling the kernel every 10 ms must not pay per call. The kernel only reads them.
    veh = np.ascontiguousarray(params.vehicle.as_array())
    cfg = params.packed()
    sq = np.ascontiguousarray(params.table.SQ_unit)
    qm = np.ascontiguousarray(params.q_diag)
    S0 = np.ascontiguousarray(np.diag(params.initial_std()))
    return veh, cfg, sq, qm, S0


def _run(state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float, params: SckfParams,
         gq: np.ndarray | float | None, traced: bool) -> tuple[SckfState, SckfOutputs, SckfTrace]:
    t, zz, vv, gg = prepare_inputs(t_ns, z, speed, params, gq)
    n = t.shape[0]
    x = np.array(state.x, dtype=np.float64)
    S = np.array(state.S, dtype=np.float64)
    ist = np.array([int(state.started), state.t_ns, state.n_since_init, state.n_reinit], dtype=np.int64)
    fst = np.array([state.v_last, state.nis_ema], dtype=np.float64)
    out = SckfOutputs.allocate(n, params.nx)
    nt = n if traced else 0
    nx = params.nx
    tr = SckfTrace(x=np.zeros((nt, nx)), S=np.zeros((nt, nx, nx)), link=np.zeros(nt, np.int64),
                   v=np.zeros(nt), gq=np.zeros(nt))
    sckf_kernel(x, S, ist, fst, t, zz, vv, gg, *_model_arrays(params),
                out.x, out.sigma_zr, out.z_pred, out.z_post, out.innov, out.nis, out.nis_ema, out.flags,
                out.zr_lag, out.sigma_zr_lag, tr.x, tr.S, tr.link, tr.v, tr.gq)
    new = SckfState(x=x, S=S, t_ns=int(ist[1]), started=bool(ist[0]), v_last=float(fst[0]),
                    nis_ema=float(fst[1]), n_since_init=int(ist[2]), n_reinit=int(ist[3]))
    return new, out, tr


def sckf_run(state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float, params: SckfParams,
             gq: np.ndarray | float | None = None) -> tuple[SckfState, SckfOutputs]:
    """Compiled SCKF over N samples (same contract as sckf.sckf_run_numpy)."""
    new, out, _ = _run(state, t_ns, z, speed, params, gq, traced=False)
    return new, out


def sckf_run_traced(state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float,
                    params: SckfParams, gq: np.ndarray | float | None = None
                    ) -> tuple[SckfState, SckfOutputs, SckfTrace]:
    """sckf_run that also returns the per-sample posterior factors for the smoother."""
    return _run(state, t_ns, z, speed, params, gq, traced=True)
