"""Sliding windows kept as views of growing backing arrays (:func:`append_tail`).

The road-class fit and online identification keep the last W samples of a stream in their state and
append each batch to it. ``np.concatenate([window, rows])[-W:]`` copies the whole window at every call
(the live tick: every 10 ms, twice 6000 x 2 values for identification alone); :func:`append_tail` returns
the same values as a view of a larger backing array instead, and copies only when the backing is full.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

__all__ = ["append_tail"]


# the backings of the sliding windows append_tail made: id(backing) -> (weak reference, [rows written])
_BACKINGS: dict[int, tuple[Any, list[int]]] = {}


def _forget(key: int, ref: Any) -> None:
    if _BACKINGS.get(key, (None,))[0] is ref:
        del _BACKINGS[key]


def append_tail(buf: np.ndarray, rows: np.ndarray, w: int | None = None) -> np.ndarray:
    """``np.concatenate([buf, rows])[-w:]`` (w None: the whole concatenation), without copying the window
    at every call: the result is a view of a larger backing array the new rows are written into. Pure all
    the same: rows are written only past the backing's high-water mark, i.e. past the end of every view of
    it handed out so far (a state stepped twice, e.g. resumed from a snapshot, appends into a new backing),
    so no earlier state's window changes."""
    m, k = buf.shape[0], rows.shape[0]
    new_m = m + k if w is None else min(m + k, w)
    base = buf.base
    entry = _BACKINGS.get(id(base)) if type(base) is np.ndarray else None
    if entry is not None and entry[0]() is base and rows.dtype == base.dtype and rows.shape[1:] == base.shape[1:]:
        row_bytes = base.strides[0]
        start = (buf.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // row_bytes
        end = start + m
        if end == entry[1][0] and end + k <= base.shape[0]:
            base[end:end + k] = rows
            entry[1][0] = end + k
            return base[end + k - new_m:end + k]
    tail = np.concatenate([buf, rows])[-new_m:] if new_m else np.concatenate([buf, rows])[:0]
    backing = np.empty((new_m + max(new_m, 256), *tail.shape[1:]), tail.dtype)
    backing[:new_m] = tail
    key = id(backing)
    def gone(ref: Any, key: int = key) -> None:
        _forget(key, ref)

    _BACKINGS[key] = (weakref.ref(backing, gone), [new_m])
    return backing[:new_m]
