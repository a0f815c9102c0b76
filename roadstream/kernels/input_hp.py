"""The SCKF-based estimators' input high-pass (``bias: highpass``), lane-first: one function for the pasckf,
sckf and smoother stages (one lane) and fleet-ingest (one lane per vehicle).

    z_hp = HP(z),  HP the 2nd-order Butterworth high-pass at highpass_hz (100 Hz), per channel

on the two accelerations (acc_sprung, acc_unsprung). The filter starts from rest: the first
sample is signal, not offset (starting in its steady state would subtract it for seconds and
integrate into metres). NaN stays NaN (the Kalman filter skips what was not measured) and enters
the high-pass as 0. Pure: the state passed in is not modified.

>>> from scipy.signal import butter
>>> sos = butter(2, 0.02, btype="highpass", fs=100.0, output="sos")
>>> z = np.ones((3, 1, 2)); z[1, 0, 0] = np.nan
>>> zf, zi = input_highpass_step(sos, input_highpass_init(sos, 1), z, np.array([3]))
>>> bool(np.isnan(zf[1, 0, 0])), zi.shape
(True, (1, 2, 1, 2))
"""

from __future__ import annotations

import numpy as np

from .sos_batched import sos_run_lanes

__all__ = ["input_sos", "input_highpass_init", "input_highpass_step"]


def input_sos(bias: str, highpass_hz: float) -> np.ndarray | None:
    """The high-pass of ``bias: highpass`` (2nd order at highpass_hz, 100 Hz); None for the other modes."""
    from scipy.signal import butter

    return butter(2, highpass_hz, btype="highpass", fs=100.0, output="sos") if bias == "highpass" else None


def input_highpass_init(sos: np.ndarray | None, lanes: int) -> np.ndarray:
    """The filter at rest: (lanes, 2 channels, sections, 2)."""
    return np.zeros((lanes, 2, 1 if sos is None else sos.shape[0], 2))


def input_highpass_step(sos: np.ndarray | None, zi: np.ndarray, z: np.ndarray,
                   counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(high-passed z (N, A, 2), new zi (A, 2, sections, 2)); ``sos`` None: z as it is. Rows past a lane's
    count are padding (NaN out, state untouched)."""
    if sos is None:
        return z, zi
    bad = ~np.isfinite(z)
    zin = np.where(bad, 0.0, z)
    new = np.array(zi, np.float64)
    zf = np.empty(z.shape)
    for ch in range(2):
        zc = np.ascontiguousarray(new[:, ch])
        zf[:, :, ch] = sos_run_lanes(sos, zc, zin[:, :, ch], counts)
        new[:, ch] = zc
    zf[bad] = np.nan
    return zf, new
