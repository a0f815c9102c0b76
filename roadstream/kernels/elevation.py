"""The causal road elevation from the filter's state: zr plus the high-passed integral of the wheel velocity.

Why (the investigation is in docs/RESULTS.md, "The causal filter's amplitude gain"): the
posterior zr of the SCKF is the causal MMSE estimate of the *absolute* elevation. A common
ramp of car and road (zs = zu = zr = c + u t) is invisible to the accelerations and held
only by the road's Ornstein-Uhlenbeck prior, so every update re-hedges the level: in band
(0.5-30 m) the posterior zr is the true road times ~0.69, flat over the band, even on data
drawn from the filter's own model (NIS 2.00; the steady-state Kalman filter predicts 0.69 for
a C road at 10 m/s). The filter's wheel velocity zu' has no such shrinkage (in-band gain 1.00)
and its tyre deflection zr - zu is exact. So::

    D_k     = sum_{j<=k} [ (t_j - t_{j-1}) (zu'_j + zu'_{j-1}) / 2 - (zu_j - zu_{j-1}) ]   (D restarts at 0
              at a filter re-initialisation)
    zr_out  = zr_k + HP(D)_k            (2nd-order Butterworth high-pass, corner hp_hz, at 100 Hz)

i.e. the integral of zu' plus the tyre deflection in band, and the posterior zr below the
corner (bounded: D's drift is removed by the high-pass).

Pure: :func:`integrated_elevation` takes and returns its :class:`ElevationState`; chunked
calls equal one pass bit for bit (sequential sums; tests/kernels/test_elevation.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import butter

from roadstream.kernels.sos import sosfilt_fast

__all__ = ["ElevationState", "elevation_init", "integrated_elevation"]


@dataclass(frozen=True)
class ElevationState:
    """(t_ns, zu', zu, D) of the last sample (None before the first) and the high-pass state."""

    last: tuple[int, float, float, float] | None
    zi: np.ndarray


@lru_cache(maxsize=16)
def _sos(hp_hz: float, fs: float) -> np.ndarray:
    sos = butter(2, hp_hz, btype="highpass", fs=fs, output="sos")
    return sos


def elevation_init(hp_hz: float = 0.05, fs: float = 100.0) -> ElevationState:
    return ElevationState(None, np.zeros((_sos(hp_hz, fs).shape[0], 2)))


def integrated_elevation(state: ElevationState, t_ns: np.ndarray, x: np.ndarray, reinit: np.ndarray,
                         hp_hz: float = 0.05, fs: float = 100.0) -> tuple[ElevationState, np.ndarray]:
    """zr + HP(int zu' dt - zu) for the filter states ``x`` (N, >= 5: zs, zs', zu, zu', zr, ...).

    ``reinit``: (N,) bool, the filter re-initialised at that sample (D restarts there).

    >>> t = np.arange(4, dtype=np.int64) * 10_000_000
    >>> x = np.zeros((4, 5)); x[:, 4] = 0.01
    >>> st, z = integrated_elevation(elevation_init(), t, x, np.zeros(4, bool))
    >>> z.tolist(), st.last
    ([0.01, 0.01, 0.01, 0.01], (30000000, 0.0, 0.0, 0.0))
    """
    t = np.asarray(t_ns, dtype=np.int64)
    x = np.asarray(x, dtype=float)
    reinit = np.asarray(reinit, dtype=bool)
    if t.size == 0:
        return state, np.empty(0)
    sos = _sos(hp_hz, fs)
    vu, zu = x[:, 3], x[:, 2]
    if state.last is None:
        t0, v0, zu0, d0 = int(t[0]), float(vu[0]), float(zu[0]), 0.0
    else:
        t0, v0, zu0, d0 = state.last
    dt = np.maximum(np.diff(np.concatenate([[t0], t])), 0) * 1e-9
    step = 0.5 * dt * (vu + np.concatenate([[v0], vu[:-1]])) - np.diff(np.concatenate([[zu0], zu]))
    step[reinit] = 0.0
    zi = state.zi
    cs = np.empty_like(step)
    hp = np.empty_like(step)
    starts = [0] + [int(i) for i in np.flatnonzero(reinit) if i > 0] + [step.size]
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        if reinit[a]:
            d0 = 0.0
            zi = np.zeros_like(zi)
        cs[a:b] = np.cumsum(np.concatenate([[d0], step[a:b]]))[1:]
        d0 = float(cs[b - 1])
        hp[a:b], zi = sosfilt_fast(sos, cs[a:b], zi)
    return ElevationState((int(t[-1]), float(vu[-1]), float(zu[-1]), float(cs[-1])), zi), x[:, 4] + hp
