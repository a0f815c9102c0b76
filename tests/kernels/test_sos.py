"""sosfilt_fast is scipy.signal.sosfilt, bit for bit (1-D and 2-D, any state, chunked)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import butter, sosfilt

from roadstream.kernels.sos import sosfilt_fast


@pytest.mark.parametrize("order, fc", [(2, 0.02), (2, 0.1), (4, 5.0)])
def test_bit_identical_to_scipy(order, fc):
    sos = butter(order, fc, btype="highpass", fs=100.0, output="sos")
    rng = np.random.default_rng(order)
    x2 = rng.normal(size=(257, 2)) * 30.0
    zi2 = rng.normal(size=(sos.shape[0], 2, 2))  # (sections, 2, channels)
    y, z = sosfilt_fast(sos, x2, zi2)
    ry, rz = sosfilt(sos, x2, axis=0, zi=zi2)
    assert np.array_equal(y, ry) and np.array_equal(z, rz)
    x1 = x2[:, 0]
    zi1 = zi2[:, :, 0]
    y1, z1 = sosfilt_fast(sos, x1, zi1)
    ry1, rz1 = sosfilt(sos, x1, zi=zi1)
    assert np.array_equal(y1, ry1) and np.array_equal(z1, rz1)
    assert np.array_equal(zi1, zi2[:, :, 0])  # the caller's state is not modified
    x3 = rng.normal(size=(50, 3))
    zi3 = rng.normal(size=(sos.shape[0], 2, 3))
    y3, z3 = sosfilt_fast(sos, x3, zi3)
    ry3, rz3 = sosfilt(sos, x3, axis=0, zi=zi3)
    assert np.array_equal(y3, ry3) and np.array_equal(z3, rz3)


def test_chunked_equals_one_pass_and_bad_shapes_are_named():
    sos = butter(2, 0.05, btype="highpass", fs=100.0, output="sos")
    x = np.random.default_rng(1).normal(size=300)
    whole, _ = sosfilt_fast(sos, x, np.zeros((1, 2)))
    z, parts = np.zeros((1, 2)), []
    for a, b in ((0, 1), (1, 100), (100, 300)):
        y, z = sosfilt_fast(sos, x[a:b], z)
        parts.append(y)
    assert np.array_equal(np.concatenate(parts), whole)
    with pytest.raises(ValueError, match="sosfilt_fast"):
        sosfilt_fast(sos, np.zeros((5, 2)), np.zeros((1, 2)))
