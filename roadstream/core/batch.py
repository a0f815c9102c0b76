"""The data unit of the stream graph: a columnar batch.

A batch holds ``n`` samples: ``t_ns`` (int64 nanoseconds, non-decreasing) and named
float64 columns of the same length. Batches are immutable by convention: stages must
return new arrays rather than write into the ones they received (the conformance
suite checks this), so one batch can fan out to several consumers without copies.

>>> import numpy as np
>>> b = Batch(np.array([0, 10_000_000]), {"acc_sprung": np.array([0.1, 0.2])})
>>> len(b), b.columns
(2, ('acc_sprung',))
>>> Batch.concat([b, b.slice(1, 2)]).t_ns.tolist()
[0, 10000000, 10000000]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np

__all__ = ["Batch", "BatchError"]


class BatchError(ValueError):
    """A batch is malformed (columns of different lengths, wrong dtypes)."""


def _checked(data: Mapping[str, object], n: int) -> dict[str, np.ndarray]:
    """The columns as arrays, each numeric with n rows (else BatchError naming the column)."""
    cols: dict[str, np.ndarray] = {}
    for name, col in data.items():
        a = col if type(col) is np.ndarray else np.asarray(col)  # (the per-batch cost of a live tick)
        if a.dtype.kind not in "fiub":
            raise BatchError(f"batch: column {name!r} must be numeric, got dtype {a.dtype}")
        if a.ndim == 0 or a.shape[0] != n:
            raise BatchError(f"batch: column {name!r} has {a.shape[:1]} rows, t_ns has {n}")
        cols[name] = a
    return cols


@dataclass(frozen=True)
class Batch:
    t_ns: np.ndarray
    data: Mapping[str, np.ndarray] = field(default_factory=dict)
    meta: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = self.t_ns if type(self.t_ns) is np.ndarray else np.asarray(self.t_ns)
        if t.ndim != 1:
            raise BatchError(f"batch: t_ns must be 1-D, got shape {t.shape}")
        if t.dtype != np.int64:
            if t.size and not np.issubdtype(t.dtype, np.integer):
                raise BatchError(f"batch: t_ns must be integer nanoseconds, got dtype {t.dtype}")
            t = t.astype(np.int64)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "data", _checked(self.data, t.shape[0]))

    @classmethod
    def _trusted(cls, t_ns: np.ndarray, data: dict[str, np.ndarray], meta: Mapping[str, object]) -> "Batch":
        """A batch from parts already checked (int64 t_ns, numeric columns of its length): no checks again."""
        b = object.__new__(cls)
        object.__setattr__(b, "t_ns", t_ns)
        object.__setattr__(b, "data", data)
        object.__setattr__(b, "meta", meta)
        return b

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.data[name]
        except KeyError:
            raise KeyError(f"batch has no column {name!r}; columns: {sorted(self.data)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.data

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(self.data)

    @classmethod
    def empty(cls, columns: Iterable[str] = ()) -> "Batch":
        return cls(np.zeros(0, np.int64), {c: np.zeros(0) for c in columns})

    def slice(self, start: int, stop: int) -> "Batch":
        return Batch._trusted(self.t_ns[start:stop], {k: v[start:stop] for k, v in self.data.items()}, self.meta)

    def with_columns(self, **cols: np.ndarray) -> "Batch":
        merged = dict(self.data)
        merged.update(_checked(cols, self.t_ns.shape[0]))
        return Batch._trusted(self.t_ns, merged, self.meta)

    def select(self, names: Iterable[str]) -> "Batch":
        return Batch._trusted(self.t_ns, {n: self[n] for n in names}, self.meta)

    @staticmethod
    def concat(batches: Iterable["Batch"]) -> "Batch":
        items = [b for b in batches]
        if not items:
            return Batch.empty()
        names = items[0].columns
        for b in items[1:]:
            if b.columns != names:
                raise BatchError(f"batch concat: columns differ: {names} vs {b.columns}")
        return Batch._trusted(
            np.concatenate([b.t_ns for b in items]),
            {n: np.concatenate([b.data[n] for b in items]) for n in names},
            items[-1].meta,
        )

    def equals(self, other: "Batch") -> bool:
        """Bit-identical equality of times and columns (NaN equals NaN)."""
        if self.columns != other.columns or not np.array_equal(self.t_ns, other.t_ns):
            return False
        return all(np.array_equal(self.data[k], other.data[k], equal_nan=True) for k in self.columns)
