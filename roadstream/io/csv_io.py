"""CSV source and writer: a header line, a time column, one column per contract field.

The default layout (what :func:`write_csv` writes) is one wide file::

    t_ns,acc_sprung,acc_unsprung,deflection,speed,latitude,longitude,altitude
    0,0.0123,-1.52,0.0011,10.01,48.1374,11.5755,520.0
    10000000,0.0131,-1.40,0.0012,,,,

A row holds a sample of a channel when at least one of the channel's cells is non-empty
(so channels at 100, 50 and 10 Hz share one file). Floats are written with Python's
shortest round-trip repr, so a round trip is bit-identical. Other layouts are read
through a :class:`CsvMapping`: column names, the time unit (``s``, ``ms``, ``us``, ``ns``;
times are parsed as decimals, so ``0.01`` s is exactly 10 000 000 ns), and per column a
unit (``g``, ``m/s^2``, ``km/h``, ``mm``, ...) and/or ``scale``/``offset``::

    {"time": {"column": "time", "unit": "s"},
     "acc_sprung": {"column": "az_body", "unit": "g", "offset": -1.0},
     "speed": {"column": "v", "unit": "km/h"}}

The conversion is ``(value * scale + offset) * unit factor``. Errors name the file, the
line and the value; a bad cell becomes NaN and a row whose time is unreadable is skipped.

>>> import tempfile, os
>>> path = os.path.join(tempfile.mkdtemp(), "x.csv")
>>> _ = open(path, "w").write("time,az\\n0.00,0.1\\n0.01,0.2\\n")
>>> m = CsvMapping.from_dict({"time": {"column": "time", "unit": "s"}, "acc_sprung": {"column": "az", "unit": "g"},
...                          "acc_unsprung": "az"})
>>> s = CsvSource(path, m).read()
>>> s.suspension.t_ns.tolist(), s.suspension["acc_sprung"].tolist()
([0, 10000000], [0.980665, 1.96133])
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal, DecimalException
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.batch import Batch
from .checks import CheckConfig
from .fields import CHANNELS, FIELDS, T_MAX_NS, T_MIN_NS, InputError, unit_factor
from .issues import IssueKind, to_float
from .streams import SensorReader

if TYPE_CHECKING:
    from ..scenarios import Drive

__all__ = ["MAX_LINE_CHARS", "TIME_UNITS", "CsvColumn", "CsvMapping", "CsvSource", "write_csv"]

TIME_UNITS = {"s": 10**9, "ms": 10**6, "us": 10**3, "µs": 10**3, "ns": 1}
_NULLS = {"null", "none", "na", "n/a"}
#: a longer line is skipped (counted) without being held in memory whole; the csv module's own field limit
MAX_LINE_CHARS = csv.field_size_limit()


class _Lines:
    """A text file's lines, each at most ``limit`` characters: a longer one is consumed piecewise and
    replaced by an empty line, its number kept in ``too_long`` (so memory stays bounded)."""

    def __init__(self, fh: Any, limit: int = MAX_LINE_CHARS) -> None:
        self._fh = fh
        self.limit = limit
        self.lineno = 0
        self.too_long: dict[int, int] = {}  # line number -> its length in characters

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = self._fh.readline(self.limit + 1)
        if not line:
            raise StopIteration
        self.lineno += 1
        if len(line) <= self.limit or line[-1] in "\r\n":
            return line
        n = len(line)
        while True:  # skip the rest of the line
            more = self._fh.readline(1 << 16)
            n += len(more)
            if not more or more[-1] in "\r\n":
                break
        self.too_long[self.lineno] = n
        return "\n"


@dataclass(frozen=True)
class CsvColumn:
    """One field's column: ``(value * scale + offset) * factor(unit)``; ``unit=None`` is the contract unit."""

    column: str
    unit: str | None = None
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class CsvMapping:
    """Time column and unit, and a :class:`CsvColumn` per field (default: the field names, contract units).

    Fields mapped explicitly must be in the header; default columns that are absent leave
    their field empty (counted as ``missing_topic``).
    """

    time_column: str = "t_ns"
    time_unit: str = "ns"
    columns: Mapping[str, CsvColumn] = field(default_factory=lambda: {f: CsvColumn(f) for f in FIELDS})
    explicit: frozenset[str] = frozenset()
    delimiter: str = ","

    def __post_init__(self) -> None:
        if self.time_unit not in TIME_UNITS:
            raise InputError(f"CSV mapping: time unit {self.time_unit!r}; use one of {sorted(TIME_UNITS)}")
        for name, col in self.columns.items():
            if name not in FIELDS:
                raise InputError(f"CSV mapping: unknown field {name!r}; fields: {list(FIELDS)}")
            unit_factor(col.unit, name, "CSV mapping: ")  # raises on a unit of the wrong kind

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CsvMapping:
        """``{"time": {"column", "unit"}, field: "column" or {"column", "unit", "scale", "offset"} or None}``."""
        time_col, time_unit = "t_ns", "ns"
        t = d.get("time")
        if isinstance(t, str):
            time_col = t
        elif isinstance(t, Mapping):
            time_col, time_unit = str(t.get("column", time_col)), str(t.get("unit", "s"))
        elif t is not None:
            raise InputError(f"CSV mapping: time = {t!r}; expected a column name or {{'column', 'unit'}}")
        cols: dict[str, CsvColumn] = {f: CsvColumn(f) for f in FIELDS}
        explicit = set()
        for name, spec in d.items():
            if name in ("time", "delimiter"):
                continue
            if name not in FIELDS:
                raise InputError(f"CSV mapping: unknown field {name!r}; fields: {list(FIELDS)}")
            if spec is None:
                cols.pop(name, None)
                continue
            if isinstance(spec, str):
                cols[name] = CsvColumn(spec)
            elif isinstance(spec, Mapping) and "column" in spec:
                extra = set(spec) - {"column", "unit", "scale", "offset"}
                if extra:
                    raise InputError(f"CSV mapping: {name!r}: unknown keys {sorted(extra)}")
                try:
                    cols[name] = CsvColumn(str(spec["column"]), spec.get("unit"), float(spec.get("scale", 1.0)),
                                           float(spec.get("offset", 0.0)))
                except (TypeError, ValueError) as exc:
                    raise InputError(f"CSV mapping: {name!r}: {exc}") from None
                if not (math.isfinite(cols[name].scale) and math.isfinite(cols[name].offset)):
                    raise InputError(f"CSV mapping: {name!r}: scale {cols[name].scale!r} / offset "
                                     f"{cols[name].offset!r}: both must be finite numbers")
            else:
                raise InputError(f"CSV mapping: {name!r} = {spec!r}; expected a column name or {{'column': ...}}")
            explicit.add(name)
        return cls(time_col, time_unit, cols, frozenset(explicit), str(d.get("delimiter", ",")))


def _parse_time(text: str, unit_ns: int) -> int:
    """Decimal text in ``unit_ns`` -> int ns; ValueError (saying why) when it is no number or outside
    ``T_MIN_NS..T_MAX_NS`` (checked before converting, so ``1e999999`` costs nothing)."""
    try:
        d = Decimal(text.strip()) * unit_ns
    except (DecimalException, ValueError):
        raise ValueError("is not a number") from None
    if not d.is_finite():
        raise ValueError("is not a number")
    if not T_MIN_NS <= d <= T_MAX_NS:
        raise ValueError(f"is outside {T_MIN_NS}..{T_MAX_NS} ns (int64, MCAP log_time)")
    return int(d.to_integral_value(rounding=ROUND_HALF_EVEN))


class CsvSource(SensorReader):
    """A CSV recording read in chunks of ``chunk_size`` rows (see the module docstring)."""

    def __init__(self, path: str | Path, mapping: CsvMapping | None = None, *, checks: CheckConfig | None = None,
                 chunk_size: int = 10_000) -> None:
        self.path = Path(path)
        super().__init__(str(self.path), checks=checks)
        self.mapping = mapping or CsvMapping()
        self.chunk_size = max(1, int(chunk_size))
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such file")
        with open(self.path, encoding="utf-8", errors="replace", newline="") as fh:
            lines = _Lines(fh)
            try:
                header = next(csv.reader(lines, delimiter=self.mapping.delimiter), None)
            except csv.Error as exc:
                raise InputError(f"{self.path}:1: the header line cannot be read: {exc}") from None
            if lines.too_long:
                raise InputError(f"{self.path}:1: the header line is {lines.too_long[1]} characters long, more "
                                 f"than {MAX_LINE_CHARS}: not a CSV header")
        if not header:
            raise InputError(f"{self.path}: empty file; a header line is required")
        self.header = [h.strip() for h in header]
        if all(_is_number(h) for h in self.header if h):
            raise InputError(f"{self.path}:1: no header line (the first line {','.join(header)[:80]!r} is data); "
                             f"a header naming the columns is required")
        if self.mapping.time_column not in self.header:
            raise InputError(f"{self.path}:1: time column {self.mapping.time_column!r} not in the header "
                             f"{self.header}; map it with {{'time': {{'column': ..., 'unit': 's'}}}}")
        self._cols: dict[str, tuple[int, CsvColumn, float]] = {}
        for name, col in self.mapping.columns.items():
            if col.column in self.header:
                self._cols[name] = (self.header.index(col.column), col, unit_factor(col.unit, name))
            elif name in self.mapping.explicit:
                raise InputError(f"{self.path}:1: column {col.column!r} (mapped to {name}) not in the header "
                                 f"{self.header}")

    def _chunks(self) -> Iterator[Mapping[str, Batch]]:
        for name, col in self.mapping.columns.items():
            if name not in self._cols and FIELDS[name][2]:
                self.issues.add(IssueKind.MISSING_TOPIC, f"{self.path}: no column {col.column!r}: {name} is empty",
                                channel=FIELDS[name][0])
        t_idx = self.header.index(self.mapping.time_column)
        unit_ns = TIME_UNITS[self.mapping.time_unit]
        n_cols = len(self.header)
        per_channel = {ch: [(name, *self._cols[name]) for name in cols if name in self._cols]
                       for ch, cols in CHANNELS.items()}
        rows: dict[str, tuple[list[int], list[list[float]]]] = {ch: ([], []) for ch in CHANNELS}
        with open(self.path, encoding="utf-8", errors="replace", newline="") as fh:
            lines = _Lines(fh)
            reader = csv.reader(lines, delimiter=self.mapping.delimiter)
            next(reader, None)
            n = 0
            while True:
                try:
                    cells = next(reader)
                except StopIteration:
                    break
                except csv.Error as exc:  # a field over the csv module's limit (a quoted one over lines), ...
                    line = reader.line_num
                    self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{line}: unreadable row ({exc}): "
                                    "row skipped", where=f"line {line}")
                    continue
                line = reader.line_num
                if lines.too_long:  # an overlong line (left out, as an empty line) in this row: skip the row
                    long_lines = [k for k in lines.too_long if k <= line]
                    if long_lines:
                        sizes = [lines.too_long.pop(k) for k in long_lines]
                        self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{long_lines[0]}: line of "
                                        f"{sizes[0]} characters, more than {MAX_LINE_CHARS}: row skipped",
                                        where=f"line {long_lines[0]}")
                        continue
                if not cells or (len(cells) == 1 and not cells[0].strip()):
                    continue
                if len(cells) != n_cols:
                    self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{line}: {len(cells)} fields, the header "
                                    f"has {n_cols}: row skipped", where=f"line {line}")
                    continue
                try:
                    t = _parse_time(cells[t_idx], unit_ns)
                except ValueError as exc:
                    self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{line}: time "
                                    f"{self.mapping.time_column!r} = {cells[t_idx][:40]!r} {exc}: row skipped",
                                    where=f"line {line}")
                    continue
                for ch, specs in per_channel.items():
                    if not specs or all(not cells[i].strip() for _n, i, _c, _f in specs):
                        continue
                    vals = []
                    for name, i, col, factor in specs:
                        vals.append(self._value(cells[i], name, col, factor, line, t))
                    ts, vs = rows[ch]
                    ts.append(t)
                    vs.append(vals)
                n += 1
                if n % self.chunk_size == 0:
                    yield self._take(rows, per_channel)
        yield self._take(rows, per_channel)

    def _value(self, text: str, name: str, col: CsvColumn, factor: float, line: int, t: int) -> float:
        s = text.strip()
        channel = FIELDS[name][0]
        where = f"line {line}"
        if not s or s.lower() in _NULLS:
            if s or FIELDS[name][2]:
                self.issues.add(IssueKind.MISSING_VALUE, f"{self.path}:{line}: column {col.column!r} is "
                                f"{'empty' if not s else repr(s)}", channel=channel, t_ns=t, where=where)
            return math.nan
        try:
            raw = float(s)
        except ValueError:
            self.issues.add(IssueKind.MALFORMED_RECORD,
                            f"{self.path}:{line}: column {col.column!r} value {s[:40]!r} is not a number",
                            channel=channel, t_ns=t, where=where)
            return math.nan
        x = to_float(raw, self.issues, f"{self.path}:{line}: column {col.column!r}", t_ns=t, channel=channel,
                     where=where)
        if col.scale != 1.0 or col.offset != 0.0:
            x = x * col.scale + col.offset
        if factor != 1.0:
            x = x * factor
        if not math.isfinite(x) and math.isfinite(raw):  # a finite value the conversion overflows
            self.issues.add(IssueKind.NON_FINITE, f"{self.path}:{line}: column {col.column!r} value {s[:40]!r} "
                            "converted is beyond float64", channel=channel, t_ns=t, where=where)
            return math.nan
        return x

    def _take(self, rows: dict[str, tuple[list[int], list[list[float]]]],
              per_channel: Mapping[str, list[tuple[Any, ...]]]) -> dict[str, Batch]:
        out = {}
        for ch, (ts, vs) in rows.items():
            names = [s[0] for s in per_channel[ch]]
            arr = np.asarray(vs, float).reshape(len(vs), len(names))
            data = {c: (arr[:, names.index(c)].copy() if c in names else np.full(len(ts), np.nan))
                    for c in CHANNELS[ch]}
            out[ch] = Batch(np.asarray(ts, np.int64), data)
            ts.clear()
            vs.clear()
        return out


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _cell(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


def write_csv(drive: Drive, path: str | Path) -> int:
    """Write a drive in the default wide layout (times in ns, repr floats); returns the row count."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    table: dict[int, dict[str, str]] = {}
    for i, t in enumerate(drive.t_ns.tolist()):
        row = table.setdefault(t, {})
        for c in CHANNELS["suspension"]:
            row[c] = _cell(drive.suspension[c][i])
    for i, t in enumerate(drive.speed_t_ns.tolist()):
        table.setdefault(t, {})["speed"] = _cell(drive.speed[i])
    for i, t in enumerate(drive.gps_t_ns.tolist()):
        row = table.setdefault(t, {})
        for c in CHANNELS["gps"]:
            row[c] = _cell(drive.gps[c][i])
    names = ["t_ns", *FIELDS]
    with open(p, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(names)
        for t in sorted(table):
            row = table[t]
            w.writerow([str(t), *(row.get(n, "") for n in FIELDS)])
    return len(table)
