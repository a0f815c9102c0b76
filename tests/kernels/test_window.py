"""roadstream/kernels/window.py: append_tail equals concatenate-and-cut, and no earlier window ever changes."""

from __future__ import annotations

import numpy as np

from roadstream.kernels.window import append_tail


def test_append_tail_equals_concatenate_and_keeps_every_earlier_window() -> None:
    rng = np.random.default_rng(4)
    w = 50
    buf = np.empty((0, 2))
    ref = np.empty((0, 2))
    history: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(400):
        rows = rng.normal(size=(int(rng.integers(0, 9)), 2))
        buf, ref = append_tail(buf, rows, w), np.concatenate([ref, rows])[-w:]
        assert np.array_equal(buf, ref)
        history.append((buf, ref.copy()))
    old, old_ref = history[100]  # a state stepped again (a resume): appends into a new backing
    again = append_tail(old, np.ones((3, 2)), w)
    assert np.array_equal(again, np.concatenate([old_ref, np.ones((3, 2))])[-w:])
    assert all(np.array_equal(b, r) for b, r in history)  # nothing handed out before has changed
    whole = append_tail(np.arange(3.0), np.arange(3.0, 5.0))  # w None: the whole concatenation
    assert whole.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
