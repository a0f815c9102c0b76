"""The map stores' row codec: map segments, vehicle sums, passes and calibrations as table rows and back.

One codec for both stores (:mod:`roadstream.fleet.store`, SQLite; :mod:`roadstream.fleet.store_pg`,
PostgreSQL): the columns of each table in the order the rows carry them, a segment's lists and sets as
JSON text, a missing number as NULL. What differs between the stores (placeholders, the PostgreSQL lock
unit columns, generations) stays in them.

>>> from roadstream.fleet.aggregator import MapCell
>>> c = MapCell("k", 48.0, 11.0, 48.001, 11.0, 0.0, 100.0, passes=2, votes=[0.0, 1.0], vehicles={"b", "a"})
>>> row = cell_values(c)
>>> row[CELL_COLS.index("vehicles")], len(row) == len(CELL_COLS) + 2
('["a", "b"]', True)
>>> back = cell_from_row(row[:len(CELL_COLS)])
>>> (back.key, back.votes, back.vehicles) == ("k", [0.0, 1.0], {"a", "b"})
True
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

from .aggregator import MapCell
from .calibration import VehicleCalibration

__all__ = ["CALIBRATION_COLS", "CELL_COLS", "CONTRIB_COLS", "PASS_COLS", "SQL_CALIBRATION", "calibration_from_row",
           "calibration_row", "cell_from_row", "cell_values", "nan_of", "null_of"]

CELL_COLS = ("key", "start_lat", "start_lon", "end_lat", "end_lon", "heading", "length_m", "passes", "sw",
             "swx", "swxx", "votes", "sc", "sclg", "first_ns", "last_ns", "vehicles", "trimmed")
"""A map segment's stored columns (both stores add mid_lat, mid_lon and gen; PostgreSQL its lock unit)."""

PASS_COLS = ("vehicle", "digest", "t_ns", "start_distance", "key", "iri", "iri_sigma", "road_class",
             "confidence", "gq_n0", "weight", "factor")
"""The order of RawPass's fields, then weight and factor (IngestResult.pass_row)."""

CONTRIB_COLS = ("win", "n", "m", "passes", "cur", "hist", "first_ns", "last_ns")
"""A vehicle's sums on a segment after (key, vehicle): VehicleContrib.to_row()."""

CALIBRATION_COLS = ("vehicle", "factor", "sigma", "passes", "method", "spread")
"""A vehicle's calibration as read back (the tables also hold updated_ns)."""

SQL_CALIBRATION = f"SELECT {', '.join(CALIBRATION_COLS)} FROM calibration ORDER BY vehicle"
"""Every stored calibration, as :func:`calibration_from_row` reads them (the same SQL in both stores)."""


def nan_of(v: Any) -> float:
    """A stored number: NULL -> NaN."""
    return float("nan") if v is None else float(v)


def null_of(v: float) -> float | None:
    """A number to store: NaN -> NULL."""
    return None if math.isnan(v) else v


def cell_values(c: MapCell) -> tuple[Any, ...]:
    """The segment's values in :data:`CELL_COLS` order, then mid_lat and mid_lon."""
    return (c.key, c.start_lat, c.start_lon, c.end_lat, c.end_lon, c.heading, c.length_m, c.passes, c.sw,
            c.swx, c.swxx, json.dumps(c.votes), c.sc, c.sclg, c.first_ns, c.last_ns,
            json.dumps(sorted(c.vehicles)), c.trimmed, c.mid_lat, c.mid_lon)


def cell_from_row(row: Sequence[Any]) -> MapCell:
    """The segment of a row read as :data:`CELL_COLS` (its vehicle sums are not in it)."""
    d = dict(zip(CELL_COLS, row, strict=True))
    d["votes"] = [float(v) for v in json.loads(d["votes"])]
    d["vehicles"] = set(json.loads(d["vehicles"]))
    d["trimmed"] = int(d["trimmed"] or 0)
    return MapCell(**d)


def calibration_from_row(r: Sequence[Any]) -> VehicleCalibration:
    """A calibration read as :data:`CALIBRATION_COLS`."""
    return VehicleCalibration(r[0], r[1], nan_of(r[2]), r[3], r[4], nan_of(r[5]))


def calibration_row(c: VehicleCalibration, updated_ns: int) -> tuple[Any, ...]:
    """The row of a calibration table: :data:`CALIBRATION_COLS`, then updated_ns."""
    return (c.vehicle, c.factor, null_of(c.sigma), c.passes, c.method, null_of(c.spread), int(updated_ns))
