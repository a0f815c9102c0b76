"""Road process and the exactly discretised, correlated process noise of the filter model.

Road (Qian et al. 2024, Eq. 1), an Ornstein-Uhlenbeck process in distance s:

    dzr/ds = -2 pi nc zr + 2 pi n0 sqrt(Gq / 2) w(s)             (Eq. 1, w unit white noise)

The factor sqrt(Gq/2) (not sqrt(Gq)) makes the ONE-sided displacement PSD equal the ISO 8608
form Gd(n) = Gq (n/n0)^-2 for n >> nc (EVALUATION.md section 3: Eq. 1 taken literally gives
2 x Gq, half a class rougher than its label).

Symbols (SI units):

    s        distance along the road                               (m)
    v        vehicle speed, s = v t                                (m/s)
    n, n0    spatial frequency, reference n0 = 0.1                 (cycles/m)
    nc       cut-off spatial frequency, 0.01                       (cycles/m)
    Gq       Gd(n0), road roughness coefficient (class geometric mean, Table 1)  (m^3)
    a_s      = 2 pi nc, mean reversion per metre                   (1/m)
    b_s      = 2 pi n0 sqrt(Gq/2), noise gain per sqrt(metre)      (m^0.5)
    a_t      = a_s v, mean reversion per second                    (1/s)
    q_t      = b_s^2 v, white-noise intensity in time              (m^2/s)
    x        filter state [zs, zs', zu, zu', zr]
    A        Jacobian of the linearised car + road, 5 x 5
    G        noise input, e_5 (the road noise enters zr)
    Q        discrete process noise over one step dt (5 x 5, correlated)

In time at speed v (dW(v t) = sqrt(v) dW(t)):

    dzr = -a_s v zr dt + b_s sqrt(v) dW(t)

Van Loan (1978): with M = [[-A, G q_t G^T], [0, A^T]] dt and E = expm(M),

    F = E22^T,  Q = F E12                                        (exact for the linear model)

The road noise injected during the step already pushes the wheel (and the body) before the
step ends, so Q has the off-diagonal terms that a diagonal Q lacks (diagonal: r = 0.59,
Van Loan: r = 0.989, EVALUATION.md section 3). The car is linearised with its linear
coefficients (ks_l, cs_l); the square-root damper term has no finite slope at zero stroke rate.
Q is linear in Gq, so tables hold Q for Gq = 1 m^3 and a class-scale multiplies it (Eq. 26-27).

>>> import numpy as np
>>> from roadstream.physics.vehicle import VehicleParams
>>> tab = process_noise_table(VehicleParams(), dt=0.01, v_max=40.0, dv=0.5)
>>> tab.Q_unit.shape, bool(np.all(np.linalg.eigvalsh(tab.Q_unit[20]) > -1e-18))
((81, 5, 5), True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from roadstream.physics.vehicle import VehicleParams

__all__ = [
    "N0",
    "NC",
    "ROAD_CLASS_GQ",
    "class_gq",
    "ou_coefficients",
    "stationary_std",
    "continuous_jacobian",
    "van_loan",
    "ProcessNoiseTable",
    "process_noise_table",
    "simulate_ou_road",
]

N0 = 0.1  # reference spatial frequency (cycles/m)
NC = 0.01  # cut-off spatial frequency (cycles/m)

# ISO 8608 / Table 1 geometric means of Gd(n0) (m^3), and the class -> Gd(n0) lookup: one
# definition, shared with the truth simulation's road generator.
from roadstream.physics.road import ISO_CLASSES as ROAD_CLASS_GQ  # noqa: E402
from roadstream.physics.road import class_gd_n0 as class_gq  # noqa: E402


def ou_coefficients(gq: float, n0: float = N0, nc: float = NC) -> tuple[float, float]:
    """(a_s, b_s) of Eq. 1 in distance: dzr/ds = -a_s zr + b_s w(s)."""
    return 2.0 * math.pi * nc, 2.0 * math.pi * n0 * math.sqrt(gq / 2.0)


def stationary_std(gq: float, n0: float = N0, nc: float = NC) -> float:
    """Stationary standard deviation of zr: sqrt(b_s^2 / (2 a_s)) (m)."""
    a_s, b_s = ou_coefficients(gq, n0, nc)
    return math.sqrt(b_s * b_s / (2.0 * a_s))


def continuous_jacobian(vehicle: VehicleParams, v: float, nc: float = NC) -> np.ndarray:
    """A of the linearised car + road at speed v (linear spring and damper coefficients)."""
    ms, mu, ks, cs, kt = vehicle.ms, vehicle.mu, vehicle.ks_l, vehicle.cs_l, vehicle.kt
    return np.array(
        [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [-ks / ms, -cs / ms, ks / ms, cs / ms, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu, kt / mu],
            [0.0, 0.0, 0.0, 0.0, -2.0 * math.pi * nc * v],
        ]
    )


def van_loan(A: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of dx = A x dt + dW, E[dW dW^T] = Qc dt, over dt, by Van Loan's matrix exponential."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A  # M = [[-A, Qc], [0, A^T]] dt
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    E = expm(M * dt)
    F = E[n:, n:].T  # F = E22^T
    Q = F @ E[:n, n:]  # Q = F E12
    return F, 0.5 * (Q + Q.T)


@dataclass(frozen=True)
class ProcessNoiseTable:
    """Q per speed for Gq = 1 m^3 (scale by Gq), on the grid v_i = i dv, i = 0 .. len-1.

    Q_unit[i] is the Van Loan Q at speed i dv; SQ_unit[i] a square-root factor of it
    (SQ SQ^T = Q, from the eigen-decomposition, so a rank-deficient Q is fine). The filter
    uses the nearest grid speed (dv = 0.05 m/s by default: < 0.3 % error in Q at 10 m/s).
    """

    dt: float
    dv: float
    Q_unit: np.ndarray  # (n_speed, 5, 5)
    SQ_unit: np.ndarray  # (n_speed, 5, 5)

    def index(self, v: float) -> int:
        i = int(round(abs(v) / self.dv))
        return min(i, self.Q_unit.shape[0] - 1)


def _psd_sqrt(Q: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh(0.5 * (Q + Q.T))
    return np.ascontiguousarray(V * np.sqrt(np.clip(lam, 0.0, None)))


def process_noise_table(
    vehicle: VehicleParams,
    dt: float = 0.01,
    v_max: float = 60.0,
    dv: float = 0.05,
    n0: float = N0,
    nc: float = NC,
) -> ProcessNoiseTable:
    """Van Loan Q (and a square-root factor) for Gq = 1 m^3 at speeds 0, dv, ..., v_max."""
    n_speed = int(math.floor(v_max / dv + 0.5)) + 1
    _, b_s = ou_coefficients(1.0, n0, nc)
    # all speeds in one stacked matrix exponential (the same Van Loan blocks as van_loan(), vectorised:
    # the table is built when a filter starts, so its cost is start-up latency)
    v = np.arange(n_speed) * dv
    A = np.broadcast_to(continuous_jacobian(vehicle, 0.0, nc), (n_speed, 5, 5)).copy()
    A[:, 4, 4] = -2.0 * math.pi * nc * v
    M = np.zeros((n_speed, 10, 10))
    M[:, :5, :5] = -A
    M[:, 4, 9] = b_s * b_s * v  # Qc[4, 4] = b_s^2 v, in the upper-right block
    M[:, 5:, 5:] = np.transpose(A, (0, 2, 1))
    E = expm(M * dt)
    F = np.transpose(E[:, 5:, 5:], (0, 2, 1))
    Q = F @ E[:, :5, 5:]
    Q_unit = 0.5 * (Q + np.transpose(Q, (0, 2, 1)))
    lam, V = np.linalg.eigh(Q_unit)
    SQ_unit = np.ascontiguousarray(V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :])
    return ProcessNoiseTable(dt=dt, dv=dv, Q_unit=Q_unit, SQ_unit=SQ_unit)


def simulate_ou_road(
    n: int, ds: float, gq: float, rng: np.random.Generator, z0: float | None = None,
    n0: float = N0, nc: float = NC,
) -> np.ndarray:
    """Exactly discretised Eq. 1 road at spacing ds (m): zr_{k+1} = phi zr_k + sigma_w w_k.

    Starts from the stationary distribution unless z0 is given.
    """
    a_s, _ = ou_coefficients(gq, n0, nc)
    s_inf = stationary_std(gq, n0, nc)
    phi = math.exp(-a_s * ds)  # phi = exp(-a_s ds)
    sig = s_inf * math.sqrt(1.0 - phi * phi)  # sigma_w^2 = s_inf^2 (1 - phi^2)
    w = rng.standard_normal(n)
    out = np.empty(n)
    z = s_inf * w[0] if z0 is None else z0
    out[0] = z
    for k in range(1, n):
        z = phi * z + sig * w[k]
        out[k] = z
    return out
