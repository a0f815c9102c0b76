"""The integrated elevation (roadstream.kernels.elevation): recovers a shrunk in-band level; chunked == one pass."""

from __future__ import annotations

import numpy as np

from roadstream.kernels.elevation import elevation_init, integrated_elevation


def _states(n: int = 6000, f_hz: float = 1.0, shrink: float = 0.7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A filter whose position states read `shrink` x the truth while its wheel velocity is right."""
    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    w = 2 * np.pi * f_hz
    tt = t_ns * 1e-9
    zr_true = 0.01 * np.sin(w * tt)
    x = np.zeros((n, 5))
    x[:, 2] = shrink * zr_true  # zu (tyre deflection 0: zu = zr)
    x[:, 3] = 0.01 * w * np.cos(w * tt)  # zu', exact
    x[:, 4] = shrink * zr_true  # zr, shrunk like the posterior
    return t_ns, x, zr_true


def test_the_wheel_velocity_restores_the_in_band_amplitude():
    t_ns, x, truth = _states()
    _, z = integrated_elevation(elevation_init(0.05), t_ns, x, np.zeros(t_ns.size, bool))
    tail = slice(3000, None)  # after the high-pass transient (~20 s at 0.05 Hz is generous; 30 s here)
    gain = float(z[tail] @ truth[tail] / (truth[tail] @ truth[tail]))
    assert abs(gain - 1.0) < 0.01
    assert abs(float(x[tail, 4] @ truth[tail] / (truth[tail] @ truth[tail])) - 0.7) < 1e-9  # the input was shrunk


def test_chunked_equals_one_pass_bit_for_bit_and_reinit_restarts():
    t_ns, x, _ = _states(2000)
    reinit = np.zeros(t_ns.size, bool)
    reinit[[0, 777, 1500]] = True
    _, whole = integrated_elevation(elevation_init(), t_ns, x, reinit)
    st, parts = elevation_init(), []
    for a, b in ((0, 1), (1, 500), (500, 778), (778, 1500), (1500, 2000)):
        st, z = integrated_elevation(st, t_ns[a:b], x[a:b], reinit[a:b])
        parts.append(z)
    assert np.array_equal(np.concatenate(parts), whole)
    # at a re-initialisation the correction restarts from 0: the output is the posterior zr there
    assert whole[777] == x[777, 4] and whole[1500] == x[1500, 4]
    st2, empty = integrated_elevation(st, t_ns[:0], x[:0], reinit[:0])
    assert empty.size == 0 and st2 is st
