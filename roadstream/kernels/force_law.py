"""The quarter car's force law: one definition for the simulator, the filters, the smoother,
identification and the fleet path.

Qian et al. 2024, Eq. 3-5, as printed (v = zs' - zu' the stroke rate, d = zs - zu the stroke,
both from the static ride height; positive = extension, i.e. rebound):

    Fs(d) = ks_l d + ks_n d^3                                 (Eq. 4, spring)
    Fd(v) = cs_l v + cs_a |v| + cs_n sqrt(|v|) sgn(v)         (Eq. 3, damper; note the plus on cs_a)
    Ft    = kt (zu - zr)                                      (tyre, always in contact)
    ms zs'' = -Fs - Fd,   mu zu'' = Fs + Fd - Ft              (Eq. 5)

With the plus sign, the damping rate is cs_l + cs_a in rebound and cs_l - cs_a in compression:
cs_a > 0 is the usual car damper (rebound stiffer than bump). Table 2's cs_a = 1000 N s/m gives
2780 N s/m in rebound and 780 in compression. A car with the opposite asymmetry has cs_a < 0
(the law roadstream used before 2026-12 is cs_a = -1000). The force must grow with |v| both ways.

Measured curves (a vehicle file's ``spring_curve`` and ``damper_curve``, see
:class:`roadstream.physics.vehicle.VehicleParams`) replace the parametric spring or damper:
force is then linear between the nodes and extrapolated with the end segments' slopes.

Everything compiled reads one packed float64 vector (:func:`pack`), so the same numbers and the
same formula serve every kernel:

    [ms, mu, ks_l, ks_n, cs_l, cs_n, cs_a, kt, n_spring, n_damper,
     spring d nodes (n_spring), spring F nodes (n_spring), damper v nodes (n_damper), damper F nodes (n_damper)]

``n_spring`` / ``n_damper`` = 0: the parametric law. The numpy functions (``*_np``) are the same
formula vectorised; tests hold the two equal.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["HEADER", "pack", "spring_force", "damper_force", "accel", "spring_force_np", "damper_force_np",
           "accelerations_np", "N_PARAM"]

MS, MU, KS_L, KS_N, CS_L, CS_N, CS_A, KT, N_SPRING, N_DAMPER = range(10)
N_PARAM = 8  # the parametric fields, in the order above
HEADER = 10

# accel, spring_force and damper_force are inlined into the callers' IR (inline="always": numba's call
# convention would otherwise cost ~3x per simulator step, measured); the curves' interpolation is a plain
# call, so the inlined law stays small (a copy is re-typed and lowered at every call site, which is what a
# cold start pays for). Only a vehicle with measured curves takes that call.
_jit = nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True, inline="always")
# one explicit signature: spring_force passes its offset as a literal (HEADER) and damper_force as a
# computed int, which would otherwise compile two specialisations
_jit_call = nb.njit("float64(float64[::1], int64, int64, float64)", cache=True, fastmath=False, error_model="numpy",
                    nogil=True)


def pack(params: tuple[float, ...] | list[float] | np.ndarray, spring: np.ndarray | None = None,
         damper: np.ndarray | None = None) -> np.ndarray:
    """The packed vector of the 8 parametric values and the optional curves ((n, 2) arrays of
    [stroke m, force N] and [stroke rate m/s, force N], nodes strictly increasing, signed)."""
    head = np.zeros(HEADER)
    head[:N_PARAM] = np.asarray(params, float)[:N_PARAM]
    parts = [head]
    for k, curve in ((N_SPRING, spring), (N_DAMPER, damper)):
        if curve is not None and len(curve):
            c = np.asarray(curve, float)
            head[k] = c.shape[0]
            parts += [c[:, 0], c[:, 1]]
    return np.ascontiguousarray(np.concatenate(parts))


@_jit_call
def _interp(p: np.ndarray, off: int, n: int, x: float) -> float:
    """Piecewise-linear interpolation of the n nodes at p[off:off+n] (x) and p[off+n:off+2n] (F),
    linear extrapolation with the end segments."""
    xs = off
    fs = off + n
    if x <= p[xs]:
        i = 0
    elif x >= p[xs + n - 1]:
        i = n - 2
    else:  # binary search: p[xs + i] <= x < p[xs + i + 1]
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if p[xs + mid] <= x:
                lo = mid
            else:
                hi = mid
        i = lo
    x0, x1 = p[xs + i], p[xs + i + 1]
    f0, f1 = p[fs + i], p[fs + i + 1]
    return f0 + (f1 - f0) * (x - x0) / (x1 - x0)


@_jit
def spring_force(p: np.ndarray, d: float) -> float:
    """Fs(d), N (Eq. 4, or the spring curve)."""
    ns = int(p[N_SPRING])
    if ns > 0:
        return _interp(p, HEADER, ns, d)
    return p[KS_L] * d + p[KS_N] * d * d * d


@_jit
def damper_force(p: np.ndarray, v: float) -> float:
    """Fd(v), N (Eq. 3, or the damper curve)."""
    nd = int(p[N_DAMPER])
    if nd > 0:
        return _interp(p, HEADER + 2 * int(p[N_SPRING]), nd, v)
    av = abs(v)
    sg = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    return p[CS_L] * v + p[CS_A] * av + p[CS_N] * math.sqrt(av) * sg


@_jit
def accel(p: np.ndarray, zs: float, vs: float, zu: float, vu: float, zr: float) -> tuple[float, float]:
    """(zs'', zu'') of Eq. 5."""
    f = spring_force(p, zs - zu) + damper_force(p, vs - vu)
    ft = p[KT] * (zu - zr)
    return -f / p[MS], (f - ft) / p[MU]


def _interp_np(p: np.ndarray, off: int, n: int, x: np.ndarray) -> np.ndarray:
    xn, fn = p[off:off + n], p[off + n:off + 2 * n]
    i = np.clip(np.searchsorted(xn, x, side="right") - 1, 0, n - 2)
    x0, x1, f0, f1 = xn[i], xn[i + 1], fn[i], fn[i + 1]
    return f0 + (f1 - f0) * (x - x0) / (x1 - x0)


def spring_force_np(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    """:func:`spring_force`, elementwise over numpy arrays."""
    d = np.asarray(d, float)
    ns = int(p[N_SPRING])
    if ns > 0:
        return _interp_np(p, HEADER, ns, d)
    return p[KS_L] * d + p[KS_N] * d * d * d


def damper_force_np(p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`damper_force`, elementwise over numpy arrays."""
    v = np.asarray(v, float)
    nd = int(p[N_DAMPER])
    if nd > 0:
        return _interp_np(p, HEADER + 2 * int(p[N_SPRING]), nd, v)
    av = np.abs(v)
    return p[CS_L] * v + p[CS_A] * av + p[CS_N] * np.sqrt(av) * np.sign(v)


def accelerations_np(p: np.ndarray, zs, vs, zu, vu, zr):  # type: ignore[no-untyped-def]
    """:func:`accel`, elementwise over numpy arrays (or scalars)."""
    f = spring_force_np(p, np.asarray(zs) - zu) + damper_force_np(p, np.asarray(vs) - vu)
    ft = p[KT] * (np.asarray(zu) - zr)
    return -f / p[MS], (f - ft) / p[MU]
