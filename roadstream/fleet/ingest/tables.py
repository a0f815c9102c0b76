"""``fleet-ingest``'s input tables: link frames of one tick, per vehicle, into the estimator's (rows, lanes) tables.

The frames of vehicles that share a layout (:mod:`roadstream.io.frame_fast`) are copied in one numpy
operation per column; a :class:`Plan` (cached per layout by the service) says where each input column
sits in a frame's bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from roadstream.core.batch import Batch

from .estimator import _IN_COLS, REQUIRED, FleetEstimator, IngestError

__all__ = ["Plan", "collect_tables", "concat_any", "plan"]


@dataclass(frozen=True, eq=False)
class Plan:
    """How a frame layout's port feeds the input tables (cached per layout)."""

    port: Any  # frame_fast.PortLayout
    size: int  # frame bytes
    ok: bool  # every REQUIRED column present, every input column (rows,) numbers: the bulk path applies
    t_off: int
    cols: tuple[tuple[str, int, np.dtype], ...]  # (input column, byte offset, dtype)


def _column(buf: np.ndarray, off: int, dt: np.dtype, r: int, k: int, m: int) -> np.ndarray:
    """(k, m * r): the column at byte ``off`` of k vehicles' m frames each (rows ``buf``, one frame a row)."""
    return buf[:, off:off + r * dt.itemsize].view(dt).reshape(k, m * r)


def plan(lay: Any, port: str) -> Plan | None:
    """How ``port`` of a frame layout feeds the input tables; None when the layout has no such port."""
    pl = lay.port(port)
    if pl is None:
        return None
    by = {}
    for name, dt, shape, off in pl.columns:
        by[name] = (dt, shape, off)  # a repeated name: the last wins, as in the batch's dict
    ok = all(c in by for c in REQUIRED) and all(
        by[c][1] == (pl.rows,) and by[c][0].kind in "fiub" and by[c][0].itemsize > 0
        for c in _IN_COLS if c in by)
    cols = tuple((c, by[c][2], by[c][0]) for c in _IN_COLS if c in by)
    return Plan(pl, lay.size, ok, pl.t_off, cols)


def collect_tables(est: FleetEstimator, per: dict[str, list], slow_batch: Callable[[str, list], Batch | None]
                   ) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """The tick's input tables ``(vehicles, counts, {column: (rows, lanes)})`` from ``per``: {vehicle: [(plan,
    frame data), ...]}. Lanes of vehicles whose frames share a layout are filled in bulk; the others, and
    a bulk group's vehicles whose times do not check, go through ``slow_batch(vehicle, frames)`` (the
    general decode, which reports a frame it drops and returns None)."""
    groups: dict[tuple[int, int], tuple[Plan, list[str], list[bytes]]] = {}
    blocks: list[tuple[list[str], int, dict[str, np.ndarray]]] = []  # (vehicles, rows, {col: (k, rows)})
    for vid, fr in per.items():
        if not fr:
            continue
        p0 = fr[0][0]
        if p0.ok and all(p is p0 for p, _ in fr):
            g = groups.get((id(p0), len(fr)))
            if g is None:
                g = groups[(id(p0), len(fr))] = (p0, [], [])
            g[1].append(vid)
            g[2].extend(d for _, d in fr)
        else:
            b = slow_batch(vid, fr)
            if b is not None:
                cols = {"t_ns": b.t_ns[None, :]}
                for c in _IN_COLS:
                    if c in b:
                        cols[c] = np.asarray(b[c], float)[None, :]
                blocks.append(([vid], len(b), cols))
    for (_, m), (pl, vids, datas) in groups.items():
        k, r = len(vids), pl.port.rows
        buf = np.frombuffer(b"".join(datas), np.uint8).reshape(k * m, pl.size)
        t = _column(buf, pl.t_off, np.dtype("<i8"), r, k, m).astype(np.int64)
        cols = {"t_ns": t}
        for c, off, dt in pl.cols:
            cols[c] = _column(buf, off, dt, r, k, m)
        bad = est.check_tables(vids, np.full(k, m * r, np.int64), {"t_ns": t.T})
        if bad.any():
            for i in np.flatnonzero(bad).tolist():
                slow_batch(vids[i], [(pl, d) for d in datas[i * m:(i + 1) * m]])  # reports it
            keep = np.flatnonzero(~bad)
            vids = [vids[i] for i in keep.tolist()]
            cols = {c: a[keep] for c, a in cols.items()}
        if vids:
            blocks.append((vids, m * r, cols))
    A = sum(len(v) for v, _, _ in blocks)
    N = max((r for _, r, _ in blocks), default=0)
    tab = est.empty_tables(N, A)
    vehicles: list[str] = []
    cnt = np.zeros(A, np.int64)
    a0 = 0
    for vids, r, cols in blocks:
        k = len(vids)
        for c, a in cols.items():
            tab[c][:r, a0:a0 + k] = a.T
        cnt[a0:a0 + k] = r
        vehicles.extend(vids)
        a0 += k
    return vehicles, cnt, tab


def concat_any(batches: list[Batch]) -> Batch:
    """Concatenate a vehicle's batches of one tick (columns in the first batch's order; all must match)."""
    names = batches[0].columns
    for b in batches[1:]:
        if set(b.columns) != set(names):
            raise IngestError(f"frames of one tick carry different columns: {list(names)} vs "
                              f"{list(b.columns)}")
    return Batch.concat([b.select(names) for b in batches])
