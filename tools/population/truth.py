"""The truth: the paper's nonlinear quarter car integrated with scipy.integrate.solve_ivp (DOP853).

Symbols (SI units), Qian et al. 2024, Eq. 3-5 as printed:

    zs, zu      sprung / unsprung mass displacement (m);  zs', zu' their velocities (m/s)
    zr          road elevation under the tyre (m), the road's cubic spline at the car's distance x(t)
    d = zs - zu, v = zs' - zu'

    Fs = ks_l d + ks_n d^3                                  (Eq. 4, spring)
    Fc = cs_l v + cs_a |v| + cs_n sqrt(|v|) sgn(v)          (Eq. 3, damper: note the PLUS on cs_a)
    ms zs'' = -Fs - Fc                                      (Eq. 5)
    mu zu'' =  Fs + Fc - kt (zu - zr)

(Eq. 6 of the paper, the two lines combined, carries sign typos; Eq. 5 with 3 and 4 is used.) No
gravity: displacements are measured from the static equilibrium. The tyre never leaves the road.

Speed profile (``SpeedProfile``): a smooth change from v_a to v_b around t_c (a tanh of time
constant tau) plus a sinusoidal wobble, with its distance x(t) integrated in closed form, x(0) = 0.

Integration: DOP853 (8th order, adaptive), rtol 1e-9, atol 1e-10 m and 1e-8 m/s, max_step 2 ms,
from t = -lead_s (state at rest on the road: zs = zu = zr) to the end; the lead-in lets the start
transient die out (the body mode decays as exp(-cs_l t / (2 ms)): time constant 0.2-1.1 s over the
population, so 10 s leave < 2e-4 of it) and is cut from every record. The
state is read at 1 kHz from the solver's dense output; the accelerations there are Eq. 5
evaluated on the state (the same right-hand side the solver integrates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.integrate import solve_ivp

from .roads import Road

__all__ = ["SpeedProfile", "Truth", "damper_force", "simulate", "spring_force"]

PARAM_ORDER = ("ms", "mu", "ks_l", "ks_n", "cs_l", "cs_a", "cs_n", "kt")


@dataclass(frozen=True)
class SpeedProfile:
    """v(t) = v_a + (v_b - v_a) (1 + tanh((t - t_c)/tau)) / 2 + wobble sin(2 pi t / period + phase) (m/s).

    >>> sp = SpeedProfile(10.0, 20.0, 50.0, 5.0)
    >>> float(sp.distance(0.0)), round(float(sp.speed(200.0)), 6)
    (0.0, 20.0)
    """

    v_a: float
    v_b: float
    t_c: float
    tau: float
    wobble: float = 0.0
    period: float = 20.0
    phase: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.v_a, self.v_b, self.t_c, self.tau, self.wobble, self.period, self.phase,
                         _distance(0.0, np.array([self.v_a, self.v_b, self.t_c, self.tau, self.wobble,
                                                  self.period, self.phase, 0.0]))])

    def speed(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return (self.v_a + (self.v_b - self.v_a) * 0.5 * (1 + np.tanh((t - self.t_c) / self.tau))
                + self.wobble * np.sin(2 * np.pi * t / self.period + self.phase))

    def distance(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return _distances(np.atleast_1d(t).ravel(), self.as_array()).reshape(t.shape)


@njit(cache=True)
def _logcosh(u: float) -> float:
    a = abs(u)
    return a + math.log1p(math.exp(-2.0 * a)) - math.log(2.0)


@njit(cache=True)
def _distance(t: float, sp: np.ndarray) -> float:
    """x(t) = integral of v from 0 (sp[7] is x's constant, so that x(0) = 0)."""
    v_a, v_b, t_c, tau, wob, per, ph = sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], sp[6]
    x = v_a * t + (v_b - v_a) * 0.5 * (t + tau * _logcosh((t - t_c) / tau))
    x -= wob * per / (2.0 * math.pi) * math.cos(2.0 * math.pi * t / per + ph)
    return x - sp[7]


@njit(cache=True)
def _distances(t: np.ndarray, sp: np.ndarray) -> np.ndarray:
    out = np.empty(t.size)
    for i in range(t.size):
        out[i] = _distance(t[i], sp)
    return out


@njit(cache=True)
def _spline(x: float, c: np.ndarray, x0: float, dx: float) -> float:
    """Cubic spline on the uniform grid x0 + k dx; c[k] = the 4 coefficients of interval k (highest first)."""
    k = int((x - x0) / dx)
    if k < 0:
        k = 0
    elif k > c.shape[0] - 1:
        k = c.shape[0] - 1
    s = x - (x0 + k * dx)
    return ((c[k, 0] * s + c[k, 1]) * s + c[k, 2]) * s + c[k, 3]


@njit(cache=True)
def _forces(d: float, v: float, p: np.ndarray) -> tuple[float, float]:
    fs = p[2] * d + p[3] * d * d * d  # Eq. 4
    av = abs(v)
    sg = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
    fc = p[4] * v + p[5] * av + p[6] * math.sqrt(av) * sg  # Eq. 3, +cs_a
    return fs, fc


@njit(cache=True)
def _rhs(t: float, y: np.ndarray, p: np.ndarray, sp: np.ndarray, c: np.ndarray, x0: float,
         dx: float) -> np.ndarray:
    zr = _spline(_distance(t, sp), c, x0, dx)
    fs, fc = _forces(y[0] - y[2], y[1] - y[3], p)
    out = np.empty(4)
    out[0] = y[1]
    out[1] = (-fs - fc) / p[0]  # Eq. 5
    out[2] = y[3]
    out[3] = (fs + fc - p[7] * (y[2] - zr)) / p[1]
    return out


@njit(cache=True)
def _outputs(t: np.ndarray, y: np.ndarray, p: np.ndarray, sp: np.ndarray, c: np.ndarray, x0: float,
             dx: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = t.size
    xs, zr, a_s, a_u = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        xs[i] = _distance(t[i], sp)
        zr[i] = _spline(xs[i], c, x0, dx)
        f = _rhs(t[i], y[:, i], p, sp, c, x0, dx)
        a_s[i], a_u[i] = f[1], f[3]
    return xs, zr, a_s, a_u


def spring_force(d: np.ndarray, car: dict[str, float]) -> np.ndarray:
    """Eq. 4 (N), for checks and plots."""
    d = np.asarray(d, dtype=float)
    return car["ks_l"] * d + car["ks_n"] * d ** 3


def damper_force(v: np.ndarray, car: dict[str, float]) -> np.ndarray:
    """Eq. 3 (N), with +cs_a |v|."""
    v = np.asarray(v, dtype=float)
    return car["cs_l"] * v + car["cs_a"] * np.abs(v) + car["cs_n"] * np.sqrt(np.abs(v)) * np.sign(v)


@dataclass(frozen=True)
class Truth:
    """The integrated drive at ``rate_hz`` from -lead_s: time (s), distance, road, states, accelerations."""

    t: np.ndarray
    x: np.ndarray
    zr: np.ndarray
    zs: np.ndarray
    vs: np.ndarray
    zu: np.ndarray
    vu: np.ndarray
    acc_sprung: np.ndarray
    acc_unsprung: np.ndarray
    rate_hz: float
    lead_s: float
    nfev: int
    speed: SpeedProfile
    road: Road

    def elevation_at(self, t: np.ndarray) -> np.ndarray:
        """The true road under the tyre at times t (s): the road spline at x(t), exact, not resampled."""
        return self.road.elevation(self.speed.distance(np.asarray(t, dtype=float)))


def simulate(car: dict[str, float], road: Road, speed: SpeedProfile, duration_s: float, lead_s: float = 10.0,
             rate_hz: float = 1000.0, rtol: float = 1e-9, max_step: float = 2e-3, method: str = "DOP853") -> Truth:
    """Integrate the quarter car ``car`` (a vehicle.yaml dict) over ``road`` at ``speed`` from -lead_s to duration_s."""
    p = np.array([float(car[k]) for k in PARAM_ORDER])
    sp = speed.as_array()
    c = np.ascontiguousarray(road.spline.c.T)
    x0, dx = road.x0, road.dx
    x_start, x_end = _distance(-lead_s, sp), _distance(duration_s, sp)
    if x_start < road.x0 or x_end > road.x_end:
        raise ValueError(f"the drive covers x = {x_start:.1f}..{x_end:.1f} m, the road only "
                         f"{road.x0:.1f}..{road.x_end:.1f} m")
    zr0 = float(road.elevation(x_start))
    n = round((duration_s + lead_s) * rate_hz) + 1
    t_eval = -lead_s + np.arange(n) / rate_hz
    sol = solve_ivp(_rhs, (-lead_s, float(t_eval[-1])), np.array([zr0, 0.0, zr0, 0.0]), method=method,
                    t_eval=t_eval, rtol=rtol, atol=np.array([1e-10, 1e-8, 1e-10, 1e-8]), max_step=max_step,
                    args=(p, sp, c, x0, dx))
    if not sol.success:
        raise RuntimeError(f"solve_ivp ({method}) failed: {sol.message}")
    y = sol.y
    xs, zr, a_s, a_u = _outputs(sol.t, np.ascontiguousarray(y), p, sp, c, x0, dx)
    return Truth(t=sol.t, x=xs, zr=zr, zs=y[0], vs=y[1], zu=y[2], vu=y[3], acc_sprung=a_s, acc_unsprung=a_u,
                 rate_hz=rate_hz, lead_s=lead_s, nfev=int(sol.nfev), speed=speed, road=road)
