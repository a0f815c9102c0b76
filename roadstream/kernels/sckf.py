"""Square-root cubature Kalman filter (SCKF) of the quarter car and its road: numpy reference.

Qian et al. 2024, Eq. 16-25 (Arasaratnam and Haykin's SCKF). This module holds the
parameters, the state and the outputs shared by every SCKF kernel, the numpy reference
(`sckf_run_numpy`) and a plain, non-square-root CKF (`ckf_run_numpy`) used to check it.
The compiled twin with the same signature is `roadstream.kernels.sckf_numba.sckf_run`.

Symbols:

    x = [zs, zs', zu, zu', zr, bs, bu, zr_{k-1}, ..., zr_{k-L}]
                                 state (m, m/s, m, m/s, m, m/s^2, m/s^2, m ...), n = 5 + 2 + L;
                                 without bias estimation (estimate_bias=False) the bias pair is
                                 absent (n = 5 + L); without lag (lag=0, default) no road history
    z = [zs'', zu''] + [bs, bu]  measured accelerations (m/s^2) with their sensor biases, m = 2
    S                            lower square-root factor of P (P = S S^T), positive diagonal
    SQ, SR                       square-root factors of Q and R
    xi_i = sqrt(n) [I, -I]_i     the 2n third-degree spherical-radial cubature points
    f                            RK4 of the nonlinear quarter car (vehicle.py) over dt, with
                                 the road mean decaying as dzr/dt = -2 pi nc v zr; biases constant;
                                 the road history shifted by one (see "Fixed lag" below)
    h                            the car's accelerations (zs'', zu'') at the state, plus bias
    Tria(A)                      lower-triangular L with L L^T = A A^T (Householder QR of A^T)

Time update (Eq. 16-19):

    X_i = S xi_i + x                                   (Eq. 16)
    X*_i = f(X_i)                                      (Eq. 17)
    x- = (1/2n) sum X*_i                               (Eq. 18)
    S- = Tria([X*c, SQ]),  X*c = (X* - x-) / sqrt(2n)  (Eq. 19)

Measurement update (Eq. 20-25), the two Tria of the paper done as one (same P+):

    X_i = S- xi_i + x-,  Z_i = h(X_i),  z- = (1/2n) sum Z_i     (Eq. 20-21)
    Xc = (X - x-)/sqrt(2n),  Zc = (Z - z-)/sqrt(2n)
    Tria([[Zc, SR], [Xc, 0]]) = [[Szz, 0], [Pxz Szz^-T, S+]]     (Eq. 22, 23, 25)
    e = Szz^-1 (z - z-),  x+ = x- + (Pxz Szz^-T) e                (Eq. 24: K = Pxz Szz^-T Szz^-1)
    NIS = e^T e  (normalised innovation squared, chi-square with m dof when consistent)

Q is the Van Loan Q of road_model.py for Gq = 1 m^3 at the nearest tabulated speed, times
the per-sample Gd(n0) input `gq` (Eq. 26-27: the PASCKF varies only this one scale), plus an
optional diagonal model-error term q_model and the bias random walk. R = diag(sigma_acc^2).

Fixed lag (lag = L > 0): a fixed-lag smoother by state augmentation. The state carries the
L previous road values r_j = zr_{k-j}, j = 1..L, after the car, road and bias states:

    x_k = [c_k, b_k, r_1, ..., r_L],  c = [zs, zs', zu, zu', zr],  b = [bs, bu] (if estimated)
    f:  c_{k+1} = RK4(c_k),  b_{k+1} = b_k,  r_1 <- zr_k,  r_j <- r_{j-1} (j = 2..L)
    Q_aug = blockdiag(Q_car+road, Q_bias, 0_L)       (the shift is deterministic: no noise)

The cubature rule runs over the whole augmented state (2 n points, n = 5 (+2) + L); h does
not involve r_j. The filtered r_L is then E[zr_{k-L} | z_1..z_k], the fixed-lag smoothed
road L steps back (outputs zr_lag, sigma_zr_lag; zr_lag = x[:, 4] when L = 0). Note: the
causal in-band gain of ~0.7 of zr is not a lag effect and short lags barely change it: the
accelerations do not see a common ramp of car and road, the filter re-hedges the absolute level
at every update (gain 0.69 even on data from its own model), and the smoother's time constant
is ~8 s (roadstream/stages/pasckf.py, "Elevation output", integrates zu' instead). The shift counts predict steps
(dt), not samples: after a propagated gap of m steps r_j is still zr at t_k - j dt; a repeated
time stamp shifts nothing. Initial and re-initialised prior: r_j ~ N(0, p0[4]^2), independent
(P0 stays positive definite). The divergence guard bounds |r_j| by pos_bound too.

Where the points go (lag_points). "augmented" (default): the 2n points x +- sqrt(n) S e_i of
the whole augmented state, n = n_core + L. Since S is lower triangular with the history last,
its last L columns are zero on the core rows: those 2L points sit at the core mean, and the
other points spread the core by sqrt(n) instead of sqrt(n_core) sigma. For a linear car that
changes nothing (the core marginal equals the L = 0 filter to rounding); for the Table 2 car
(|w| and sqrt|w| damper terms) it changes the filter: measured on P1, the in-band r of the lag
estimate falls from 0.977 (L = 0) to 0.908 (L = 10). "core": the 2 n_core points
x +- sqrt(n_core) S e_i, i < n_core, and the history-only columns S_h = S[:, n_core:] carried
exactly (f is the linear shift J on them, h ignores them):

    S- = Tria([X*c, J S_h, SQ]),  Tria([[Zc, SR, 0], [Xc, 0, S_h]]) = [[Szz, 0], [G, S+]]

so the core estimate is that of the L = 0 filter and the history is its linear fixed-lag
smoother. Cost: the triangularisations grow as n^2 to n^3; "core" keeps 2 n_core points.

Sensor bias: augmented bias states (default, estimate_bias=True). Measured: with the 5-state
model a 0.02 m/s^2 offset on both channels (20 sigma of the paper noise) is believed: the
common mode of [zs, zu, zr] is only weakly held by the Ornstein-Uhlenbeck mean reversion of
the road (0.63 1/s at 10 m/s), and the estimate drifted by 2.9 m and 3 m/s in 120 s (in-band
R^2 0.35). A high-pass on the inputs does not help either: its transient, integrated twice,
is again metres. So two random-walk bias states bs, bu (initial std bias_std, 0.05 m/s^2;
random walk bias_rw, m/s^2 per sqrt(s)) are added to the measurement model. A constant
acceleration of the whole car is impossible under the road prior, so the bias is identified
within seconds; the bias walk is slow enough to leave the 0.5-30 m band alone. Cost: 14
instead of 10 cubature points. tests/kernels/test_sckf.py checks that with 0.02 m/s^2 on
both channels the in-band estimate stays equal to the bias-free one and nothing drifts.

Hostile input (never NaN out):

    * non-finite z, or |z| >= sat_limit (saturation, default 49 m/s^2) on either channel:
      no update, predict only (flag INVALID);
    * non-finite speed: the last valid speed is used; speeds are clipped to [0, v_max];
      non-finite or non-positive gq: the nominal gq;
    * timestamps: the sample is m = round((t - t_last)/dt) steps after the last one. m = 0
      (repeated time stamp, or time going back): no predict, update only. 1 < m <= max_gap_s/dt:
      m predict steps, the m - 1 missing samples predict only (flag GAP). Longer gaps
      (default 1 s; so a 2 s gap): re-initialise at the new sample (flag REINIT), since after
      that long the car's states are uncorrelated with the last estimate;
    * divergence guard after each sample: a non-finite x or S, |position| > pos_bound,
      |velocity| > vel_bound, or an EMA of NIS above div_nis re-initialises the filter
      (flag REINIT); the divergence rule itself is documented in pasckf.py.

>>> import numpy as np
>>> p = SckfParams()
>>> st = sckf_init(p)
>>> t = np.arange(3, dtype=np.int64) * 10_000_000
>>> st2, out = sckf_run_numpy(st, t, np.zeros((3, 2)), np.full(3, 10.0), p)
>>> out.x.shape, bool(np.all(np.isfinite(out.x)))
((3, 7), True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable

import numpy as np
from scipy.stats import chi2

from roadstream.kernels.force_law import accelerations_np
from roadstream.kernels.road_model import (
    N0,
    NC,
    ROAD_CLASS_GQ,
    ProcessNoiseTable,
    process_noise_table,
    stationary_std,
)
from roadstream.physics.vehicle import VehicleParams

__all__ = [
    "NX",
    "NB",
    "NZ",
    "FLAG_UPDATED",
    "FLAG_INVALID",
    "FLAG_GAP",
    "FLAG_REINIT",
    "FLAG_CONVERGED",
    "SckfParams",
    "SckfState",
    "SckfOutputs",
    "sckf_init",
    "sckf_run_numpy",
    "ckf_run_numpy",
    "tria_numpy",
]

NX = 5  # car + road states
NB = 2  # bias states (when estimate_bias)
NZ = 2

FLAG_UPDATED = 1  # the measurement update ran
FLAG_INVALID = 2  # NaN or saturated sample: predict only
FLAG_GAP = 4  # more than one predict step before this sample
FLAG_REINIT = 8  # the filter was re-initialised while processing this sample
FLAG_CONVERGED = 16  # the convergence detector holds (see pasckf.py)

# Indices of the packed float configuration passed to compiled kernels.
C_DT, C_NSUB, C_AS, C_DV, C_MAXGAP, C_SAT, C_LAM, C_LO, C_HI, C_WARM, C_DIV = range(11)
C_POSB, C_VELB, C_SR0, C_SR1, C_USEQM, C_GQNOM, C_VMAX, C_NLAG, C_LAGCORE = range(11, 20)
N_CFG = 20


@lru_cache(maxsize=16)
def _cached_table(vehicle: VehicleParams, dt: float, v_max: float, dv: float, n0: float,
                  nc: float) -> ProcessNoiseTable:
    return process_noise_table(vehicle, dt=dt, v_max=v_max, dv=dv, n0=n0, nc=nc)


@dataclass(frozen=True)
class SckfParams:
    """Filter configuration; derived arrays (Q table, packed config) are built once.

    >>> p = SckfParams(sigma_acc=(0.03, 0.03))
    >>> p.R.tolist()
    [[0.0009, 0.0], [0.0, 0.0009]]
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    dt: float = 0.01  # nominal sample interval (s)
    sigma_acc: tuple[float, float] = (0.001, 0.001)  # sensor noise std, R = diag(sigma^2) (m/s^2)
    gq_nominal: float = ROAD_CLASS_GQ["C"]  # Gd(n0) used when no class estimate is given (m^3)
    q_model: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # model-error std per step
    n_sub: int = 1  # RK4 sub-steps per dt in f
    estimate_bias: bool = True  # augment the state with the two sensor biases
    bias_std: float = 0.05  # initial std of the biases (m/s^2)
    bias_rw: float = 1.0e-5  # random walk of the biases (m/s^2 per sqrt(s))
    p0_std: tuple[float, float, float, float, float] | None = None  # initial std; None: from gq_nominal
    v_max: float = 60.0  # speeds are clipped here (m/s)
    dv: float = 0.05  # speed grid of the Q table (m/s)
    max_gap_s: float = 1.0  # longer gaps re-initialise (s)
    sat_limit: float = 49.0  # |z| at or above this is treated as saturated (m/s^2)
    nis_window: float = 100.0  # effective window of the NIS moving average, lambda = 1/window (samples)
    conv_prob: float = 0.01  # two-sided probability of the chi-square bounds of the NIS average
    conv_hi_scale: float = 1.0  # the upper bound is multiplied by this (model mismatch allowance)
    conv_two_sided: bool = False  # also require NIS EMA >= the lower bound (see nis_bounds)
    div_nis: float = 1.0e4  # NIS average above this: divergence, re-initialise
    pos_bound: float = 5.0  # |zs|, |zu|, |zr| above this (m): divergence
    vel_bound: float = 50.0  # |zs'|, |zu'| above this (m/s): divergence
    lag: int = 0  # L: road history states, zr_lag = E[zr_{k-L} | z_1..k] (0: none, the causal filter)
    lag_points: str = "augmented"  # cubature over the whole augmented state, or "core" only (see module doc)
    n0: float = N0
    nc: float = NC

    def __post_init__(self) -> None:
        if self.dt <= 0 or not math.isfinite(self.dt):
            raise ValueError(f"SckfParams.dt must be > 0, got {self.dt!r}")
        if self.n_sub < 1:
            raise ValueError(f"SckfParams.n_sub must be >= 1, got {self.n_sub!r}")
        if len(self.sigma_acc) != NZ or min(self.sigma_acc) <= 0:
            raise ValueError(f"SckfParams.sigma_acc must be 2 positive numbers, got {self.sigma_acc!r}")
        if len(self.q_model) != NX:
            raise ValueError(f"SckfParams.q_model must have 5 entries, got {len(self.q_model)}")
        if int(self.lag) != self.lag or self.lag < 0:
            raise ValueError(f"SckfParams.lag must be an integer >= 0, got {self.lag!r}")
        object.__setattr__(self, "lag", int(self.lag))
        if self.lag_points not in ("augmented", "core"):
            raise ValueError(f"SckfParams.lag_points must be 'augmented' or 'core', got {self.lag_points!r}")
        object.__setattr__(self, "sigma_acc", tuple(float(s) for s in self.sigma_acc))
        object.__setattr__(self, "q_model", tuple(float(s) for s in self.q_model))

    # --- derived -------------------------------------------------------------------------
    @property
    def n_core(self) -> int:
        """Car, road and bias states (everything but the road history): 7 with bias states, else 5."""
        return NX + NB if self.estimate_bias else NX

    @property
    def nx(self) -> int:
        """State dimension: n_core + lag."""
        return self.n_core + self.lag

    @property
    def n_points_dim(self) -> int:
        """Dimension the cubature points span: nx ("augmented"), or n_core ("core"); 2x as many points."""
        return self.n_core if self.lag_points == "core" else self.nx

    @property
    def i_lag(self) -> int:
        """Index of zr_{k-L} in x (4, the current zr, when lag = 0)."""
        return self.nx - 1 if self.lag > 0 else 4

    @property
    def q_diag(self) -> np.ndarray:
        """Std per step of the diagonal process noise: q_model, then the bias walk (n_core entries;
        the road history has none)."""
        q = list(self.q_model)
        if self.estimate_bias:
            q += [self.bias_rw * math.sqrt(self.dt)] * NB
        return np.asarray(q, dtype=float)
    @property
    def table(self) -> ProcessNoiseTable:
        return _cached_table(self.vehicle, self.dt, self.v_max, self.dv, self.n0, self.nc)

    @property
    def R(self) -> np.ndarray:
        return np.diag(np.square(self.sigma_acc))

    @property
    def SR(self) -> np.ndarray:
        return np.diag(np.asarray(self.sigma_acc, dtype=float))

    @property
    def nis_bounds(self) -> tuple[float, float]:
        """(lo, hi) of the NIS EMA: the EMA of chi2(m) matched to c chi2(nu),
        c = lam/(2 - lam), nu = m (2 - lam)/lam, bounds at conv_prob/2 and 1 - conv_prob/2.

        One-sided by default (lo = 0): innovations *smaller* than predicted mean a conservative
        filter, not an unconverged one. Measured on the realistic and the twin protocol, the
        NIS EMA of this filter sits at ~1.05 (expected 2), below the two-sided lower bound
        (~1.6) at all times, so a two-sided detector never reported convergence and the
        arbiter's rule "NARX when the PASCKF has not converged within 10 s" then always fired.
        """
        lam = 1.0 / self.nis_window
        nu = NZ * (2.0 - lam) / lam
        lo = NZ * float(chi2.ppf(self.conv_prob / 2.0, nu)) / nu if self.conv_two_sided else 0.0
        hi = NZ * float(chi2.ppf(1.0 - self.conv_prob / 2.0, nu)) / nu
        return lo, hi * self.conv_hi_scale

    def initial_std(self) -> np.ndarray:
        if self.p0_std is not None:
            p0 = np.asarray(self.p0_std, dtype=float)
        else:
            s_r = stationary_std(self.gq_nominal, self.n0, self.nc)
            p0 = np.array([s_r, 0.1, s_r, 0.3, s_r])
        if self.estimate_bias:
            p0 = np.concatenate([p0, [self.bias_std] * NB])
        if self.lag > 0:
            p0 = np.concatenate([p0, [p0[4]] * self.lag])
        return p0

    def packed(self) -> np.ndarray:
        """Float configuration for the compiled kernels (indices C_*)."""
        lo, hi = self.nis_bounds
        c = np.zeros(N_CFG)
        c[C_DT] = self.dt
        c[C_NSUB] = self.n_sub
        c[C_AS] = 2.0 * math.pi * self.nc
        c[C_DV] = self.table.dv
        c[C_MAXGAP] = math.floor(self.max_gap_s / self.dt + 0.5)
        c[C_SAT] = self.sat_limit
        c[C_LAM] = 1.0 / self.nis_window
        c[C_LO] = lo
        c[C_HI] = hi
        c[C_WARM] = self.nis_window
        c[C_DIV] = self.div_nis
        c[C_POSB] = self.pos_bound
        c[C_VELB] = self.vel_bound
        c[C_SR0], c[C_SR1] = self.sigma_acc
        c[C_USEQM] = 1.0 if np.any(self.q_diag > 0) else 0.0
        c[C_GQNOM] = self.gq_nominal
        c[C_VMAX] = (self.table.Q_unit.shape[0] - 1) * self.table.dv
        c[C_NLAG] = self.lag
        c[C_LAGCORE] = 1.0 if self.lag_points == "core" else 0.0
        return c


@dataclass(frozen=True)
class SckfState:
    """Resume state of every SCKF kernel (immutable; chunked runs equal one pass).

    x: posterior mean [zs, zs', zu, zu', zr(, bs, bu)(, zr_{k-1} .. zr_{k-L})]; S: lower factor of P; t_ns: time
    of the last sample (valid when started); v_last: last valid speed (m/s); nis_ema: moving average of
    NIS; n_since_init: samples since the last (re)initialisation; n_reinit: re-inits so far.
    """

    x: np.ndarray
    S: np.ndarray
    t_ns: int = 0
    started: bool = False
    v_last: float = 0.0
    nis_ema: float = float(NZ)
    n_since_init: int = 0
    n_reinit: int = 0


@dataclass(frozen=True)
class SckfOutputs:
    """Per-sample outputs (N rows).

    x: posterior mean (N, nx); sigma_zr: posterior std of zr (N,); z_pred: predicted
    measurement of the cubature points of x- (one step ahead) (N, 2); z_post: h(x+), the
    accelerations calculated from the posterior mean (a_cal of Eq. 28) (N, 2); innov: z - z_pred
    (0 where no update) (N, 2); nis: e^T e (0 where no update) (N,); nis_ema: its moving
    average (N,); flags: FLAG_* bits (N,) uint8; zr_lag (N,): E[zr_{k-L} | z_1..k], the road L
    steps before sample k (x[:, 4] when lag = 0), sigma_zr_lag (N,): its posterior std.
    """

    x: np.ndarray
    sigma_zr: np.ndarray
    z_pred: np.ndarray
    z_post: np.ndarray
    innov: np.ndarray
    nis: np.ndarray
    nis_ema: np.ndarray
    flags: np.ndarray
    zr_lag: np.ndarray
    sigma_zr_lag: np.ndarray

    @staticmethod
    def allocate(n: int, nx: int) -> "SckfOutputs":
        return SckfOutputs(
            x=np.zeros((n, nx)), sigma_zr=np.zeros(n), z_pred=np.zeros((n, NZ)), z_post=np.zeros((n, NZ)),
            innov=np.zeros((n, NZ)), nis=np.zeros(n), nis_ema=np.zeros(n), flags=np.zeros(n, np.uint8),
            zr_lag=np.zeros(n), sigma_zr_lag=np.zeros(n),
        )

    @staticmethod
    def concat(parts: list["SckfOutputs"]) -> "SckfOutputs":
        return SckfOutputs(**{k: np.concatenate([getattr(p, k) for p in parts])
                              for k in SckfOutputs.__dataclass_fields__})

    @property
    def converged(self) -> np.ndarray:
        return (self.flags & FLAG_CONVERGED) != 0


def sckf_init(params: SckfParams, x0: np.ndarray | None = None) -> SckfState:
    """Initial state: mean x0 (default zeros), S = diag(initial std)."""
    x = np.zeros(params.nx) if x0 is None else np.array(x0, dtype=float).reshape(params.nx)
    return SckfState(x=x, S=np.diag(params.initial_std()))


def prepare_inputs(
    t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float, params: SckfParams, gq: np.ndarray | float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous, writable int64 / float64 arrays of the right shapes (one compiled specialisation:
    numba types a read-only array apart, and np.broadcast_to of an (n,) array is a read-only view)."""
    t = np.require(np.asarray(t_ns, dtype=np.int64).reshape(-1), requirements=("C", "W"))
    n = t.shape[0]
    zz = np.require(np.asarray(z, dtype=np.float64), requirements=("C", "W"))
    if zz.shape != (n, NZ):
        raise ValueError(f"z must have shape ({n}, {NZ}) to match t_ns, got {zz.shape}")
    v = np.require(np.broadcast_to(np.asarray(speed, dtype=np.float64), (n,)), requirements=("C", "W"))
    g = params.gq_nominal if gq is None else gq
    gg = np.require(np.broadcast_to(np.asarray(g, dtype=np.float64), (n,)), requirements=("C", "W"))
    return t, zz, v, gg


# ------------------------------------------------------------------------------------------
# numpy reference
# ------------------------------------------------------------------------------------------


def tria_numpy(A: np.ndarray) -> np.ndarray:
    """Lower-triangular L, positive diagonal, with L L^T = A A^T (QR of A^T)."""
    R: np.ndarray = np.linalg.qr(A.T, mode="r")  # type: ignore[assignment]  # mode "r" returns the array
    L = R.T.copy()
    s = np.where(np.diag(L) < 0, -1.0, 1.0)
    return L * s


def _accel(veh: VehicleParams, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return accelerations_np(veh.packed, X[0], X[1], X[2], X[3], X[4])


def _deriv(veh: VehicleParams, X: np.ndarray, a_t: float) -> np.ndarray:
    a_s, a_u = _accel(veh, X)
    return np.stack([X[1], a_s, X[3], a_u, -a_t * X[4]])


def f_numpy(veh: VehicleParams, X: np.ndarray, v: float, p: SckfParams) -> np.ndarray:
    """RK4 of the car + road mean over dt, n_sub sub-steps; X is (nx, k) (columns = points).
    The bias rows (5, 6) are constant; the road history rows shift: r_1 <- zr, r_j <- r_{j-1}."""
    a_t = 2.0 * math.pi * p.nc * v
    h = p.dt / p.n_sub
    nc = X.shape[0] - p.lag
    B = X[NX:nc]
    lagged = np.vstack([X[4:5], X[nc:nc + p.lag - 1]]) if p.lag > 0 else X[nc:]
    X = X[:NX]
    for _ in range(p.n_sub):
        k1 = _deriv(veh, X, a_t)
        k2 = _deriv(veh, X + 0.5 * h * k1, a_t)
        k3 = _deriv(veh, X + 0.5 * h * k2, a_t)
        k4 = _deriv(veh, X + h * k3, a_t)
        X = X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return np.vstack([X, B, lagged])


def h_numpy(veh: VehicleParams, X: np.ndarray, bias: bool | None = None) -> np.ndarray:
    """Accelerations of the points X (nx, k), plus the biases when bias (None: nx > 5, i.e. no
    road history)."""
    a_s, a_u = _accel(veh, X)
    if (X.shape[0] > NX) if bias is None else bias:
        return np.stack([a_s + X[NX], a_u + X[NX + 1]])
    return np.stack([a_s, a_u])


def _xi(n: int) -> np.ndarray:
    return math.sqrt(n) * np.hstack([np.eye(n), -np.eye(n)])


def _sq_total(p: SckfParams, v: float, gq: float) -> np.ndarray:
    """[sqrt(gq) SQ_unit(v), diag(q_diag)] padded to nx rows (zero on the road history)
    (nx x 5 or nx x (5 + n_core))."""
    tab = p.table
    SQ = np.zeros((p.nx, NX))
    SQ[:NX] = math.sqrt(gq) * tab.SQ_unit[tab.index(v)]
    qd = p.q_diag
    if np.any(qd > 0):
        D = np.zeros((p.nx, qd.shape[0]))
        D[: qd.shape[0]] = np.diag(qd)
        SQ = np.hstack([SQ, D])
    return SQ


def _shift_history(B: np.ndarray, n_core: int) -> np.ndarray:
    """The deterministic history shift applied to history-only columns B (nx x L', zero on the
    core rows): r_1 <- zr (0 in these columns), r_j <- r_{j-1}."""
    E = np.zeros_like(B)
    E[n_core + 1:] = B[n_core:-1]
    return E


def _sanitise(v_raw: float, v_last: float, gq_raw: float, p: SckfParams) -> tuple[float, float]:
    v = v_raw if math.isfinite(v_raw) else v_last
    v = min(abs(v), (p.table.Q_unit.shape[0] - 1) * p.table.dv)
    gq = gq_raw if (math.isfinite(gq_raw) and gq_raw > 0) else p.gq_nominal
    return v, gq


class _SqrtForm:
    """(x, S) square-root cubature steps, Eq. 16-25."""

    @staticmethod
    def to_internal(S: np.ndarray) -> np.ndarray:
        return S

    @staticmethod
    def to_sqrt(S: np.ndarray) -> np.ndarray:
        return S

    @staticmethod
    def predict(x: np.ndarray, S: np.ndarray, v: float, gq: float, p: SckfParams) -> tuple[np.ndarray, np.ndarray]:
        n, npt = x.shape[0], p.n_points_dim
        if npt == n:
            X = x[:, None] + S @ _xi(n)  # Eq. 16
        else:  # lag_points "core": points along the core columns only
            X = x[:, None] + S[:, :npt] @ _xi(npt)
        Xs = f_numpy(p.vehicle, X, v, p)  # Eq. 17
        xm = Xs.mean(axis=1)  # Eq. 18
        Xc = (Xs - xm[:, None]) / math.sqrt(2 * npt)
        if npt == n:
            return xm, tria_numpy(np.hstack([Xc, _sq_total(p, v, gq)]))  # Eq. 19
        return xm, tria_numpy(np.hstack([Xc, _shift_history(S[:, npt:], npt), _sq_total(p, v, gq)]))

    @staticmethod
    def predict_measurement(x: np.ndarray, S: np.ndarray, p: SckfParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, npt = x.shape[0], p.n_points_dim
        X = x[:, None] + (S @ _xi(n) if npt == n else S[:, :npt] @ _xi(npt))  # Eq. 20
        Z = h_numpy(p.vehicle, X, p.estimate_bias)  # Eq. 21
        zm = Z.mean(axis=1)
        return X, Z, zm

    @staticmethod
    def update(x: np.ndarray, S: np.ndarray, X: np.ndarray, Z: np.ndarray, zm: np.ndarray, z: np.ndarray,
               p: SckfParams) -> tuple[np.ndarray, np.ndarray, float]:
        n = x.shape[0]
        npt = X.shape[1] // 2
        c = 1.0 / math.sqrt(2 * npt)
        Xc = (X - x[:, None]) * c
        Zc = (Z - zm[:, None]) * c
        M = np.zeros((NZ + n, 2 * npt + NZ + (n - npt)))
        M[:NZ, : 2 * npt] = Zc
        M[:NZ, 2 * npt:2 * npt + NZ] = p.SR
        M[NZ:, : 2 * npt] = Xc
        M[NZ:, 2 * npt + NZ:] = S[:, npt:]  # lag_points "core": the history-only columns, untouched by h
        L = tria_numpy(M)  # Eq. 22, 23, 25 in one triangularisation
        Szz, G, S_post = L[:NZ, :NZ], L[NZ:, :NZ], L[NZ:, NZ:]
        e = np.linalg.solve(np.tril(Szz), z - zm)
        return x + G @ e, S_post.copy(), float(e @ e)  # Eq. 24


class _CovForm:
    """Plain (non-square-root) CKF with P, for cross-checks."""

    @staticmethod
    def to_internal(S: np.ndarray) -> np.ndarray:
        return S @ S.T

    @staticmethod
    def to_sqrt(P: np.ndarray) -> np.ndarray:
        return np.linalg.cholesky(P)

    @staticmethod
    def predict(x: np.ndarray, P: np.ndarray, v: float, gq: float, p: SckfParams) -> tuple[np.ndarray, np.ndarray]:
        n, npt = x.shape[0], p.n_points_dim
        C = np.linalg.cholesky(P)
        X = x[:, None] + (C @ _xi(n) if npt == n else C[:, :npt] @ _xi(npt))
        Xs = f_numpy(p.vehicle, X, v, p)
        xm = Xs.mean(axis=1)
        D = Xs - xm[:, None]
        SQ = _sq_total(p, v, gq)
        Pm = D @ D.T / (2 * npt) + SQ @ SQ.T  # P- = sum w (X* - x-)(X* - x-)^T + Q
        if npt < n:  # lag_points "core": + the shifted history-only part
            E = _shift_history(C[:, npt:], npt)
            Pm = Pm + E @ E.T
        return xm, Pm

    @staticmethod
    def predict_measurement(x: np.ndarray, P: np.ndarray, p: SckfParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, npt = x.shape[0], p.n_points_dim
        C = np.linalg.cholesky(P)
        X = x[:, None] + (C @ _xi(n) if npt == n else C[:, :npt] @ _xi(npt))
        Z = h_numpy(p.vehicle, X, p.estimate_bias)
        return X, Z, Z.mean(axis=1)

    @staticmethod
    def update(x: np.ndarray, P: np.ndarray, X: np.ndarray, Z: np.ndarray, zm: np.ndarray, z: np.ndarray,
               p: SckfParams) -> tuple[np.ndarray, np.ndarray, float]:
        Dx = X - x[:, None]
        Dz = Z - zm[:, None]
        Pzz = Dz @ Dz.T / X.shape[1] + p.R  # Pzz = sum w (Z - z-)(Z - z-)^T + R
        Pxz = Dx @ Dz.T / X.shape[1]
        K = np.linalg.solve(Pzz, Pxz.T).T  # K = Pxz Pzz^-1
        nu = z - zm
        P_post = P - K @ Pzz @ K.T
        return x + K @ nu, 0.5 * (P_post + P_post.T), float(nu @ np.linalg.solve(Pzz, nu))


def _finite_ok(x: np.ndarray, S: np.ndarray, p: SckfParams) -> bool:
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(S))):
        return False
    if max(abs(x[0]), abs(x[2]), abs(x[4])) > p.pos_bound or max(abs(x[1]), abs(x[3])) > p.vel_bound:
        return False
    if p.lag > 0 and np.max(np.abs(x[p.n_core:])) > p.pos_bound:
        return False
    return True


def _run_python(form: Any, state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float,
                params: SckfParams, gq: np.ndarray | float | None) -> tuple[SckfState, SckfOutputs]:
    t, zz, vv, gg = prepare_inputs(t_ns, z, speed, params, gq)
    n = t.shape[0]
    out = SckfOutputs.allocate(n, params.nx)
    lo, hi = params.nis_bounds
    lam = 1.0 / params.nis_window
    max_gap = int(math.floor(params.max_gap_s / params.dt + 0.5))
    dt_ns = params.dt * 1e9
    x = state.x.copy()
    P = form.to_internal(state.S.copy())
    S0 = np.diag(params.initial_std())
    started, t_last, v_last = state.started, state.t_ns, state.v_last
    nis_ema, n_init, n_reinit = state.nis_ema, state.n_since_init, state.n_reinit

    def reinit() -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(params.nx), form.to_internal(S0.copy())

    for k in range(n):
        flags = 0
        v, g = _sanitise(float(vv[k]), v_last, float(gg[k]), params)
        v_last = v
        if started:
            steps = int(math.floor((t[k] - t_last) / dt_ns + 0.5))
            if steps > max_gap:
                x, P = reinit()
                flags |= FLAG_REINIT
                n_reinit += 1
                n_init = 0
                nis_ema = float(NZ)
            else:
                if steps > 1:
                    flags |= FLAG_GAP
                for _ in range(max(steps, 0)):
                    x, P = form.predict(x, P, v, g, params)
        started = True
        t_last = int(t[k])
        X, Z, zm = form.predict_measurement(x, P, params)
        out.z_pred[k] = zm
        zk = zz[k]
        if np.all(np.isfinite(zk)) and abs(zk[0]) < params.sat_limit and abs(zk[1]) < params.sat_limit:
            x, P, nis = form.update(x, P, X, Z, zm, zk, params)
            flags |= FLAG_UPDATED
            out.innov[k] = zk - zm
            out.nis[k] = nis
            nis_ema = (1.0 - lam) * nis_ema + lam * nis  # EMA of NIS
        else:
            flags |= FLAG_INVALID
        n_init += 1
        S_chk = form.to_sqrt(P) if form is _SqrtForm else P
        if not _finite_ok(x, S_chk, params) or not (nis_ema <= params.div_nis):
            x, P = reinit()
            flags |= FLAG_REINIT
            n_reinit += 1
            n_init = 0
            nis_ema = float(NZ)
        if n_init >= params.nis_window and lo <= nis_ema <= hi:
            flags |= FLAG_CONVERGED
        out.x[k] = x
        out.z_post[k] = h_numpy(params.vehicle, x[:, None], params.estimate_bias)[:, 0]
        out.sigma_zr[k] = math.sqrt(max(P[4, 4], 0.0)) if form is _CovForm else math.sqrt(float(P[4] @ P[4]))
        il = params.i_lag
        out.zr_lag[k] = x[il]
        out.sigma_zr_lag[k] = math.sqrt(max(P[il, il], 0.0)) if form is _CovForm else math.sqrt(float(P[il] @ P[il]))
        out.nis_ema[k] = nis_ema
        out.flags[k] = flags
    new = SckfState(x=x.copy(), S=form.to_sqrt(P).copy(), t_ns=int(t_last), started=started, v_last=float(v_last),
                    nis_ema=float(nis_ema), n_since_init=int(n_init), n_reinit=int(n_reinit))
    return new, out


def sckf_run_numpy(state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float,
                   params: SckfParams, gq: np.ndarray | float | None = None) -> tuple[SckfState, SckfOutputs]:
    """Numpy reference SCKF over N samples: t_ns (N,) int ns, z (N, 2) m/s^2, speed (N,) m/s,
    gq (N,) Gd(n0) in m^3 (None: params.gq_nominal). Returns the new state and the outputs."""
    return _run_python(_SqrtForm, state, t_ns, z, speed, params, gq)


def ckf_run_numpy(state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float,
                  params: SckfParams, gq: np.ndarray | float | None = None) -> tuple[SckfState, SckfOutputs]:
    """Plain cubature Kalman filter (covariance form), same bookkeeping: the cross-check."""
    return _run_python(_CovForm, state, t_ns, z, speed, params, gq)


ForwardFn = Callable[..., tuple[SckfState, SckfOutputs]]
