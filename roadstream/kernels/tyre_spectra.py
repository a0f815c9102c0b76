"""The tyre fit's spectra and optimisers (point 3 of roadstream/kernels/vehicle_id.py's docstring), and the
error type of the identification modules.

The road acceleration zr'' = a_u (1 - w^2/W^2) - r (w^2/W^2) a_s is a quadratic form in the measured auto-
and cross-spectra; :class:`_TyreSpectra` holds them per time block and scores (r, W^2) by the spread of the
log-spectrum around an ISO 8608 slope; :func:`_fit_w2` fits W^2 = kt/mu with r = ms/mu held, :func:`_fit_r_w2`
both; :func:`_loo_quadratic` and :func:`_loo_free` give the jackknife's leave-one-out optima of the free fit.
The public entry points are ``roadstream.kernels.vehicle_id.tyre_fit`` and ``identify``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize, minimize_scalar

__all__ = ["LOO_STEP", "VehicleIdError"]


class VehicleIdError(ValueError):
    """The inputs cannot be used for identification (too short, not finite, mismatched lengths...)."""



def _block_spectra(a_s: np.ndarray, a_u: np.ndarray, fs: float, nperseg: int,
                   block_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per block: Welch S_ss, S_uu and Re S_us (one-sided), shape (blocks, 3, freqs)."""
    from scipy.signal import csd, welch

    n_blocks = max(1, int(a_s.size // (block_s * fs)))
    length = a_s.size // n_blocks
    # all blocks in one call per estimator (each row bit for bit as a call of its own)
    s_b, u_b = a_s[:n_blocks * length].reshape(n_blocks, length), a_u[:n_blocks * length].reshape(n_blocks, length)
    f, p = welch(np.concatenate([s_b, u_b]), fs, nperseg=min(nperseg, length), axis=-1)
    _, sus = csd(u_b, s_b, fs, nperseg=min(nperseg, length), axis=-1)
    return f, np.stack([p[:n_blocks], p[n_blocks:], sus.real], axis=1)


@dataclass(frozen=True)
class _TyreSpectra:
    f: np.ndarray
    sss: np.ndarray  # (blocks, freqs), noise removed
    suu: np.ndarray
    sus: np.ndarray
    slope: float
    om2: np.ndarray = field(init=False, repr=False)  # (2 pi f)^2
    lf: np.ndarray = field(init=False, repr=False)  # slope log f

    def __post_init__(self) -> None:
        object.__setattr__(self, "om2", (2 * np.pi * self.f) ** 2)
        object.__setattr__(self, "lf", self.slope * np.log(self.f))

    def subset(self, rows: np.ndarray) -> _TyreSpectra:
        """These blocks only (a jackknife fit's): ``cost`` on it equals ``cost(..., rows)``, bit for bit."""
        return _TyreSpectra(self.f, self.sss[rows], self.suu[rows], self.sus[rows], self.slope)

    def cost(self, r: float, w2: float, rows: np.ndarray | None = None) -> float:
        """Mean squared log-spectrum residual of zr'' around level_b * f^slope."""
        if rows is not None:
            return self.subset(rows).cost(r, w2)
        g = self.om2 / w2
        h = 1 - g
        s = h**2 * self.suu + (r * g) ** 2 * self.sss - 2 * r * g * h * self.sus
        if not np.minimum.reduce(s, axis=None) > 0:  # NaN propagates: also 1e3
            return 1e3
        ls = np.log(s) - self.lf
        ls = ls - np.add.reduce(ls, axis=1, keepdims=True) / ls.shape[1]  # = mean, bit for bit (sum / count)
        return float(np.add.reduce(ls**2, axis=None) / ls.size)

    def costs(self, r: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """``cost`` at many points (r[k], w2[k]) in one pass, each bit for bit the scalar one."""
        rr = np.asarray(r, float)[:, None, None]
        g = self.om2 / np.asarray(w2, float)[:, None, None]
        s = (1 - g) ** 2 * self.suu + (rr * g) ** 2 * self.sss - 2 * rr * g * (1 - g) * self.sus
        pos = s > 0
        ls = np.log(np.where(pos, s, 1.0)) - self.lf
        ls = ls - np.add.reduce(ls, axis=2, keepdims=True) / ls.shape[2]
        sq = ls**2
        # the mean over each point's (blocks, freqs) in one reduction of that 2-D slice, as ``cost`` does: a
        # 2-D reduction does not add up in the order of the flat one, so a single (k, blocks * freqs) reduction
        # would differ in the last bits
        c = np.array([np.add.reduce(q, axis=None) for q in sq]) / sq[0].size
        return np.where(pos.reshape(pos.shape[0], -1).all(axis=1), c, 1e3)


def _tyre_spectra(a_s: np.ndarray, a_u: np.ndarray, fs: float, *, band: tuple[float, float], noise_sigma: float,
                  waviness: float, block_s: float, nperseg: int, antialias_hz: float | None,
                  antialias_order: int) -> _TyreSpectra:
    f, spec = _block_spectra(a_s, a_u, fs, nperseg, block_s)
    noise = 2.0 * noise_sigma**2 / fs  # one-sided PSD of white noise
    m = (f >= band[0]) & (f <= min(band[1], 0.45 * fs))
    if m.sum() < 5:
        raise VehicleIdError(f"vehicle id: tyre band {band} Hz holds {m.sum()} spectral lines at nperseg {nperseg}")
    gain: float | np.ndarray = 1.0
    if antialias_hz is not None:  # the common anti-alias filter multiplies the road's spectrum by |H|^2
        gain = 1.0 / (1.0 + (f[m] / antialias_hz) ** (2 * antialias_order))
    # noise removed, but never below a tenth of the raw spectrum (a quiet sprung channel at high f
    # would otherwise turn negative and make the cost landscape discontinuous)
    sss = np.maximum(spec[:, 0, m] - noise, 0.1 * spec[:, 0, m])
    suu = np.maximum(spec[:, 1, m] - noise, 0.1 * spec[:, 1, m])
    return _TyreSpectra(f[m], sss / gain, suu / gain, spec[:, 2, m] / gain, 4.0 - waviness)


def _fit_w2(ts: _TyreSpectra, r: float, w2_0: float, rows: np.ndarray | None = None) -> tuple[float, float]:
    """1-D fit of W^2 = kt/mu with r = ms/mu fixed: (W^2, cost). Coarse grid, then bounded refine."""
    if rows is not None:
        ts = ts.subset(rows)
    grid = np.log(w2_0) + np.linspace(np.log(0.3), np.log(3.0), 41)
    costs = ts.costs(np.full(grid.size, r), np.array([math.exp(g) for g in grid]))
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    o = minimize_scalar(lambda lg: ts.cost(r, math.exp(lg)), bounds=(lo, hi), method="bounded",
                        options={"xatol": 1e-6})
    return math.exp(o.x), float(o.fun)


def _fit_r_w2(ts: _TyreSpectra, r0: float, w2_0: float, rows: np.ndarray | None = None,
              start: tuple[float, float] | None = None) -> tuple[float, float, float]:
    """Free 2-D fit of (r, W^2): coarse log grid, then Nelder-Mead. Returns (r, W^2, cost)."""
    if rows is not None:
        ts = ts.subset(rows)
    if start is None:
        gr = np.log(r0) + np.linspace(np.log(0.4), np.log(2.5), 15)
        gw = np.log(w2_0) + np.linspace(np.log(0.4), np.log(2.5), 15)
        er, ew = np.array([math.exp(a) for a in gr]), np.array([math.exp(b) for b in gw])
        c = ts.costs(np.repeat(er, ew.size), np.tile(ew, er.size)).reshape(er.size, ew.size)
        i, j = np.unravel_index(int(np.argmin(c)), c.shape)
        x0 = np.array([gr[i], gw[j]])
    else:
        x0 = np.log(np.asarray(start, float))
    o = minimize(lambda lx: ts.cost(math.exp(lx[0]), math.exp(lx[1])), x0, method="Nelder-Mead",
                 options={"xatol": 1e-6, "fatol": 1e-12, "maxiter": 2000})
    return math.exp(o.x[0]), math.exp(o.x[1]), float(o.fun)


#: the local quadratic's stencil half-width in log r and log W^2 (see :func:`_loo_quadratic`)
LOO_STEP = 0.03


def _loo_quadratic(ts: _TyreSpectra, r: float, w2: float, h: float = LOO_STEP) -> tuple[float, float] | None:
    """A leave-one-out optimum of the free tyre fit by one quadratic step from the full fit's (r, W^2).

    The cost is fitted by a quadratic in (log r, log W^2) on a 3 x 3 stencil of half-width ``h`` around
    the full fit's optimum, in one vectorised ``costs`` call, and its stationary point is the estimate.
    A jackknife's leave-one-out optima sit within a few standard errors of the full optimum, where the
    log-spectrum misfit is close to quadratic, so this stands in for a Nelder-Mead run per subset (70 %
    of an identification's time) at a tenth of the cost. None where the quadratic is not convex or its
    step leaves the stencil's 3 h (the caller then runs Nelder-Mead from the full optimum).
    """
    k = np.array([-1.0, 0.0, 1.0]) * h
    du, dw = np.repeat(k, 3), np.tile(k, 3)
    lr, lw = math.log(r), math.log(w2)
    c = ts.costs(np.exp(lr + du), np.exp(lw + dw))
    if not np.all(c < 1e3):
        return None
    X = np.stack([np.ones(9), du, dw, du * du, du * dw, dw * dw], axis=1)
    q = np.linalg.lstsq(X, c, rcond=None)[0]
    H = np.array([[2 * q[3], q[4]], [q[4], 2 * q[5]]])
    if not (H[0, 0] > 0 and np.linalg.det(H) > 0):
        return None
    step = -np.linalg.solve(H, q[1:3])
    if not np.all(np.abs(step) <= 3 * h):
        return None
    return math.exp(lr + step[0]), math.exp(lw + step[1])


def _loo_free(sub: _TyreSpectra, r0: float, w2_0: float, r: float, w2: float, method: str) -> tuple[float, float]:
    """One leave-one-out optimum of the free tyre fit: ``method`` "quadratic" (:func:`_loo_quadratic`, falling
    back to Nelder-Mead where it declines) or "nelder-mead" (a full run from the full fit's optimum)."""
    if method == "quadratic":
        est = _loo_quadratic(sub, r, w2)
        if est is not None:
            return est
    return _fit_r_w2(sub, r0, w2_0, start=(r, w2))[:2]


