"""Process-noise-adaptive SCKF (PASCKF, Qian et al. 2024, Eq. 26-27) and eta (Eq. 28).

The SCKF of sckf.py / sckf_numba.py with its process noise scaled by the road class:

    gamma_k = Gd(class_k) / Gd(nominal)                          (Eq. 26-27, Table 3 ratios)
    Q_k = gamma_k Q_nominal(v_k)                                 (one scale of the correlated Q)

The whole correlated Van Loan Q is scaled by ONE factor; adapting its diagonal entries one
by one would destroy the road-to-wheel correlations that make the filter work
(EVALUATION.md section 3). The class estimate (a letter A-H or a Gd(n0) in m^3 per sample)
comes from outside, e.g. the NARX's sliding-window class estimate.

Convergence detector. The normalised innovation squared NIS_k = e_k^T e_k (e = Szz^-1 nu)
is chi-square with m = 2 dof when the filter is consistent. Its exponential moving average
nis_ema_k = (1 - lam) nis_ema_{k-1} + lam NIS_k, lam = 1/nis_window (100 samples = 1 s), has
mean m and variance 2 m lam / (2 - lam); matching c chi2(nu) gives c = lam/(2 - lam),
nu = m (2 - lam)/lam. The filter is "converged" (FLAG_CONVERGED, `converged`) when at least
nis_window samples have passed since the last (re)initialisation and nis_ema lies inside
[m chi2.ppf(p/2, nu)/nu, conv_hi_scale m chi2.ppf(1 - p/2, nu)/nu], p = conv_prob (0.01).
conv_hi_scale > 1 widens the upper bound where a model mismatch is expected.

Divergence. After every sample the kernel re-initialises (FLAG_REINIT) when x or S is not
finite, a position exceeds pos_bound (5 m) or a velocity vel_bound (50 m/s), or nis_ema
exceeds div_nis (1e4: innovations a hundred sigma off for about a second). The
re-initialised filter restarts from the prior (x = 0, S = diag(initial std)), so no NaN ever
leaves the filter.

Fixed lag: with SckfParams(lag=L) the PASCKF is the same filter on the augmented state
(sckf.py, "Fixed lag"); out.sckf.zr_lag / sigma_zr_lag hold E[zr_{k-L} | z_1..k]. gamma scales
only the car + road block of Q (the history has no process noise); eta is computed from
z_post = h(x+) of the current sample, which the history does not enter.

eta (Eq. 28), on the two channels together:

    eta_k = ||a_cal,k - a_sen,k|| / max(||a_sen,k||, eta_floor)

a_cal = h(x+), the accelerations calculated from the posterior mean (z_post). The one-step
prediction z- is no use here: the road moves ~2 mm per step at 36 km/h, which alone changes
the wheel acceleration by kt/mu x 2 mm ~ 6 m/s^2 (measured median eta 0.6 with z-). The floor
(default 0.05 m/s^2, above the sensor noise) guards the near-zero denominator: when the car
barely moves, eta measures the prediction error against the floor instead of exploding. Samples
that were not used (NaN, saturated) get eta = +inf, so an arbiter with "eta < threshold" never picks them.

>>> import numpy as np
>>> p = PasckfParams()
>>> t = np.arange(3, dtype=np.int64) * 10_000_000
>>> st, out = pasckf_run(pasckf_init(p), t, np.zeros((3, 2)), 10.0, "B", p)
>>> float(out.gamma[0])
0.25
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from roadstream.kernels.road_model import class_gq
from roadstream.kernels.sckf import (
    FLAG_CONVERGED,
    FLAG_UPDATED,
    SckfOutputs,
    SckfParams,
    SckfState,
    sckf_init,
)
from roadstream.kernels.sckf_numba import sckf_run

__all__ = ["PasckfParams", "PasckfOutputs", "pasckf_init", "pasckf_run", "gamma_of", "eta_of"]


@dataclass(frozen=True)
class PasckfParams:
    """PASCKF configuration: the SCKF's and the eta floor.

    >>> PasckfParams().sckf.gq_nominal
    0.000256
    """

    sckf: SckfParams = field(default_factory=SckfParams)
    eta_floor: float = 0.05  # m/s^2, denominator guard of Eq. 28


@dataclass(frozen=True)
class PasckfOutputs:
    """sckf: the SCKF outputs; gamma (N,): the Q scale used; eta (N,): Eq. 28;
    converged (N,) bool: the NIS convergence detector."""

    sckf: SckfOutputs
    gamma: np.ndarray
    eta: np.ndarray
    converged: np.ndarray


def pasckf_init(params: PasckfParams) -> SckfState:
    return sckf_init(params.sckf)


def gamma_of(road_class: str | float | np.ndarray, params: PasckfParams) -> np.ndarray | float:
    """gamma = Gd(class)/Gd(nominal) for a letter, a Gd(n0) or an array of Gd(n0)."""
    if isinstance(road_class, (str, float, int)):
        return class_gq(road_class) / params.sckf.gq_nominal
    return np.asarray(road_class, dtype=float) / params.sckf.gq_nominal


def eta_of(z_pred: np.ndarray, z: np.ndarray, used: np.ndarray, eta_floor: float) -> np.ndarray:
    """Eq. 28 with the guarded denominator; +inf where the sample was not used."""
    num = np.sqrt(np.sum((z_pred - z) ** 2, axis=1))
    den = np.maximum(np.sqrt(np.sum(z * z, axis=1)), eta_floor)
    with np.errstate(invalid="ignore", over="ignore"):
        eta = num / den
    return np.where(used & np.isfinite(eta), eta, np.inf)


def pasckf_run(state: SckfState, t_ns: np.ndarray, z: np.ndarray, speed: np.ndarray | float,
               road_class: str | float | np.ndarray, params: PasckfParams) -> tuple[SckfState, PasckfOutputs]:
    """PASCKF over N samples; road_class: a letter, a Gd(n0) (m^3), or (N,) Gd(n0) per sample
    (non-finite entries fall back to the nominal class)."""
    p = params.sckf
    g = gamma_of(road_class, params)
    gamma = np.broadcast_to(np.asarray(g, dtype=float), (np.asarray(t_ns).shape[0],))
    gamma = np.where(np.isfinite(gamma) & (gamma > 0), gamma, 1.0)
    gq = gamma * p.gq_nominal  # Q_k = gamma_k Q_nominal
    new, out = sckf_run(state, t_ns, z, speed, p, gq)
    zz = np.asarray(z, dtype=float)
    eta = eta_of(out.z_post, zz, (out.flags & FLAG_UPDATED) != 0, params.eta_floor)
    return new, PasckfOutputs(sckf=out, gamma=gamma, eta=eta, converged=(out.flags & FLAG_CONVERGED) != 0)
