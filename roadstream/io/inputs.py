"""Decoded sensor input: one result type for every recording format, and a dispatcher.

Every reader (CAN bus or log, MCAP, CSV) produces :class:`SensorStreams`: three columnar
:class:`~roadstream.core.batch.Batch` channels in SI units of the v1 input contract, plus
the issues found on the way.

| channel      | columns                                   | units          |
|--------------|-------------------------------------------|----------------|
| ``suspension`` | acc_sprung, acc_unsprung, deflection    | m/s^2, m       |
| ``speed``      | speed                                   | m/s            |
| ``gps``        | latitude, longitude, altitude           | deg, deg, m    |

A missing value is NaN (``deflection`` and ``altitude`` are all NaN when the source has
none). Readers stream: ``reader.chunks()`` yields one :class:`SensorStreams` per chunk of
input, ``reader.read()`` concatenates them. Bad input never raises once a file is open:
it is counted and described in :class:`Issue` records (see docs/inputs.md), logged on the
``roadstream.io`` logger, and the reading goes on where it can. Only configuration
mistakes (no such file, a mapping that names no column, an unknown unit) raise
:class:`InputError`.

What the readers clean, and what they only flag:

- samples whose time is not after the previous sample of their channel (out of order,
  duplicate, frozen clock) are dropped and counted, so each channel's ``t_ns`` is strictly
  increasing;
- null / empty / SNA values and NaN or infinite values become NaN, counted;
- a stuck sensor and an implausible magnitude (accelerations that look like g where
  m/s^2 is declared, gravity not removed, speeds above 100 m/s) are flagged only: the
  values are passed on unchanged.

>>> from roadstream.scenarios import simulate, get_scenario
>>> import tempfile, os
>>> drive = simulate(get_scenario("P2"), seed=1, duration_s=1.0)
>>> path = os.path.join(tempfile.mkdtemp(), "drive.csv")
>>> from roadstream.io.csv_io import write_csv
>>> _ = write_csv(drive, path)
>>> streams = read_recording(path)
>>> len(streams.suspension), len(streams.speed), streams.counts
(101, 51, {})
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import Enum
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from ..core.batch import Batch
from ..core.errors import ConfigError

if TYPE_CHECKING:
    from .csv_io import CsvMapping
    from .mcap_source import McapMapping

__all__ = [
    "CHANNELS",
    "FIELDS",
    "RECORDING_EXTENSIONS",
    "UNITS",
    "CheckConfig",
    "InputError",
    "Issue",
    "IssueKind",
    "IssueLog",
    "RowJoiner",
    "SensorReader",
    "SensorStreams",
    "StreamChecker",
    "default_dbc_path",
    "open_recording",
    "read_recording",
    "seconds_to_ns",
    "time_in_range",
    "unit_factor",
]

log = logging.getLogger("roadstream.io")

#: channel -> its columns, in order; the first column is the one whose sample makes a row
CHANNELS: dict[str, tuple[str, ...]] = {
    "suspension": ("acc_sprung", "acc_unsprung", "deflection"),
    "speed": ("speed",),
    "gps": ("latitude", "longitude", "altitude"),
}
#: field -> (channel, SI unit of the contract, required)
FIELDS: dict[str, tuple[str, str, bool]] = {
    "acc_sprung": ("suspension", "m/s^2", True),
    "acc_unsprung": ("suspension", "m/s^2", True),
    "deflection": ("suspension", "m", False),
    "speed": ("speed", "m/s", True),
    "latitude": ("gps", "deg", True),
    "longitude": ("gps", "deg", True),
    "altitude": ("gps", "m", False),
}

G0 = 9.80665  # standard gravity, m/s^2
#: unit spelling -> (quantity, factor to the SI unit of the contract)
UNITS: dict[str, tuple[str, float]] = {
    "m/s^2": ("acceleration", 1.0), "m/s2": ("acceleration", 1.0), "m/s²": ("acceleration", 1.0),
    "mm/s^2": ("acceleration", 1e-3), "g": ("acceleration", G0),
    "m/s": ("speed", 1.0), "km/h": ("speed", 1 / 3.6), "kph": ("speed", 1 / 3.6), "kmh": ("speed", 1 / 3.6),
    "mph": ("speed", 0.44704),
    "m": ("length", 1.0), "cm": ("length", 1e-2), "mm": ("length", 1e-3),
    "deg": ("angle", 1.0), "°": ("angle", 1.0), "rad": ("angle", 180.0 / math.pi),
}
_QUANTITY = {"m/s^2": "acceleration", "m/s": "speed", "m": "length", "deg": "angle"}

RECORDING_EXTENSIONS = (".mcap", ".asc", ".blf", ".log", ".trc", ".csv")


class InputError(ConfigError):
    """A recording cannot be opened as asked: no such file, unknown format, bad mapping or unit."""


def unit_factor(unit: str | None, field_name: str, where: str = "") -> float:
    """Factor that converts ``unit`` to the contract unit of ``field_name``; ``None`` means the contract unit.

    >>> unit_factor("km/h", "speed") == 1 / 3.6, unit_factor("g", "acc_sprung")
    (True, 9.80665)
    """
    si = FIELDS[field_name][1]
    if unit is None or unit == "" or unit == si:
        return 1.0
    key = unit.strip()
    entry = UNITS.get(key) or UNITS.get(key.lower())
    if entry is None or entry[0] != _QUANTITY[si]:
        ok = sorted(u for u, (q, _) in UNITS.items() if q == _QUANTITY[si])
        raise InputError(f"{where}{field_name}: unit {unit!r} is not a unit of {_QUANTITY[si]}; use one of {ok}")
    return entry[1]


#: the time range every reader accepts, int ns: MCAP's log_time is u64, the batches hold int64
T_MIN_NS, T_MAX_NS = 0, (1 << 63) - 1


def time_in_range(t_ns: int) -> bool:
    """``T_MIN_NS <= t_ns <= T_MAX_NS``: a sample time a Batch (int64) and an MCAP file (u64) both hold."""
    return T_MIN_NS <= t_ns <= T_MAX_NS


def seconds_to_ns(ts: float) -> int:
    """Float seconds -> int64 ns, rounded to the nearest nanosecond (half to even).

    The whole seconds are split off first so that epoch times (~1.7e9 s) keep every digit
    the float holds: ``(ts - floor(ts))`` is exact in binary floating point. (An epoch time
    as a float64 resolves ~0.24 us: ``1700000000.000001`` is stored as ``...0.000000954``.)

    >>> seconds_to_ns(0.01), seconds_to_ns(1700000000.000001)
    (10000000, 1700000000000000954)
    """
    sec = math.floor(ts)
    return int(sec) * 1_000_000_000 + round((ts - sec) * 1e9)


class IssueKind(Enum):
    """What was wrong with the input. Values are the names used in counters and docs."""

    UNKNOWN_ID = "unknown_id"  # CAN frame id not in the DBC: ignored
    MALFORMED_FRAME = "malformed_frame"  # wrong DLC, undecodable, a signal outside its DBC range
    ERROR_FRAME = "error_frame"  # a CAN error frame
    REMOTE_FRAME = "remote_frame"  # a CAN remote frame (carries no data): ignored
    MALFORMED_RECORD = "malformed_record"  # an unparsable line, row or message: skipped
    MISSING_VALUE = "missing_value"  # null, empty cell, SNA, absent field, stale join: NaN
    NON_FINITE = "non_finite"  # NaN or +-inf in the data: NaN
    OUT_OF_ORDER = "out_of_order"  # time before the previous sample of the channel: dropped
    DUPLICATE_TIME = "duplicate_time"  # time equal to the previous sample's: dropped
    FROZEN_TIME = "frozen_time"  # a run of equal times (the clock stopped): once per run
    STUCK_SENSOR = "stuck_sensor"  # a value repeated exactly for many samples: flagged
    IMPLAUSIBLE = "implausible_magnitude"  # wrong units suspected (g for m/s^2, gravity left in): flagged
    UNKNOWN_SCHEMA = "unknown_schema"  # an MCAP channel whose encoding no decoder reads
    MISSING_TOPIC = "missing_topic"  # a mapped MCAP topic that the file does not have
    TRUNCATED = "truncated"  # the file ends inside a record: read up to there
    CORRUPT = "corrupt_data"  # garbage bytes, bad CRC, undecompressible chunk


@dataclass(frozen=True)
class Issue:
    """One thing wrong with the input. ``where``: ``"line 12"``, ``"byte 4096"``, ``"frame 0x120"``..."""

    kind: IssueKind
    message: str
    channel: str | None = None
    t_ns: int | None = None
    where: str | None = None

    def __str__(self) -> str:
        return f"[{self.kind.value}] {self.message}"


class IssueLog:
    """Counts every issue exactly; keeps and logs the first ``keep_per_kind`` of each kind in detail.

    ``drain()`` hands out what was added since the last drain, so each chunk carries its own.
    """

    def __init__(self, source: str, *, keep_per_kind: int = 100, log_per_kind: int = 20,
                 logger: logging.Logger | None = None) -> None:
        self.source = source
        self.keep_per_kind = keep_per_kind
        self.log_per_kind = log_per_kind
        self.total: Counter[IssueKind] = Counter()
        self._new: list[Issue] = []
        self._new_counts: Counter[IssueKind] = Counter()
        self._log = logger or log

    def add(self, kind: IssueKind, message: str, *, channel: str | None = None, t_ns: int | None = None,
            where: str | None = None, count: int = 1) -> None:
        n_before = self.total[kind]
        self.total[kind] += count
        self._new_counts[kind] += count
        if n_before < self.keep_per_kind:
            self._new.append(Issue(kind, message, channel, t_ns, where))
        if n_before < self.log_per_kind:
            self._log.warning("%s: [%s] %s", self.source, kind.value, message)
            if n_before + count >= self.log_per_kind:
                self._log.warning("%s: [%s] further issues of this kind are counted, not logged",
                                  self.source, kind.value)

    def drain(self) -> tuple[tuple[Issue, ...], dict[IssueKind, int]]:
        issues, counts = tuple(self._new), dict(self._new_counts)
        self._new, self._new_counts = [], Counter()
        return issues, counts


def _empty(channel: str) -> Batch:
    return Batch.empty(CHANNELS[channel])


@dataclass(frozen=True)
class SensorStreams:
    """Decoded input of one chunk or one whole recording (see the module docstring).

    ``issues`` holds the first issues of each kind in detail; ``counts`` counts them all.

    >>> s = SensorStreams.empty("x")
    >>> len(s.suspension), s.suspension.columns
    (0, ('acc_sprung', 'acc_unsprung', 'deflection'))
    """

    suspension: Batch
    speed: Batch
    gps: Batch
    issues: tuple[Issue, ...] = ()
    counts: Mapping[IssueKind, int] = field(default_factory=dict)
    source: str = ""

    @classmethod
    def empty(cls, source: str = "") -> SensorStreams:
        return cls(_empty("suspension"), _empty("speed"), _empty("gps"), source=source)

    def channel(self, name: str) -> Batch:
        if name not in CHANNELS:
            raise KeyError(f"no channel {name!r}; channels: {list(CHANNELS)}")
        return getattr(self, name)  # type: ignore[no-any-return]

    def count(self, kind: IssueKind) -> int:
        return int(self.counts.get(kind, 0))

    def __len__(self) -> int:
        return len(self.suspension) + len(self.speed) + len(self.gps)

    def summary(self) -> str:
        """One line: sample counts per channel and the issue counters."""
        parts = [f"{c}={len(self.channel(c))}" for c in CHANNELS]
        issues = ", ".join(f"{k.value}={n}" for k, n in sorted(self.counts.items(), key=lambda kv: kv[0].value))
        return f"{self.source}: " + " ".join(parts) + (f"; issues: {issues}" if issues else "; no issues")

    @staticmethod
    def concat(chunks: Iterable[SensorStreams], source: str = "") -> SensorStreams:
        items = list(chunks)
        if not items:
            return SensorStreams.empty(source)
        counts: Counter[IssueKind] = Counter()
        issues: list[Issue] = []
        for c in items:
            counts.update(c.counts)
            issues.extend(c.issues)
        return SensorStreams(
            Batch.concat(c.suspension for c in items), Batch.concat(c.speed for c in items),
            Batch.concat(c.gps for c in items), tuple(issues), dict(counts), source or items[0].source)


@dataclass(frozen=True)
class CheckConfig:
    """Thresholds of the plausibility checks (:class:`StreamChecker`)."""

    frozen_samples: int = 3  # equal timestamps in a row that make a frozen clock
    stuck_samples: int = 50  # exact repeats of an accelerometer / deflection value that make a stuck sensor
    window_samples: int = 1000  # suspension samples per unit check (10 s at 100 Hz)
    acc_limit: float = 50 * G0  # |acceleration| above this, m/s^2, is implausible
    speed_limit: float = 100.0  # m/s
    coherence_band_hz: tuple[float, float] = (0.5, 4.0)


class StreamChecker:
    """Timestamp, stuck-sensor and magnitude checks over a stream of channel batches.

    State is carried from chunk to chunk, so checking in chunks finds what checking the
    whole would. Returns the batch with out-of-order, duplicate and frozen-time samples
    dropped (each channel strictly increasing in time); values are never changed.

    Unit check (suspension, per window of ``window_samples``): the suspension kinematics
    say ``acc_sprung - acc_unsprung = d^2(deflection)/dt^2``. The least-squares ratio
    ``k`` of the two sides in the ``coherence_band_hz`` band (FFT) is 1 for consistent
    units, 1/9.81 when the accelerations are in g. Without deflection only a mean near
    +-9.81 (gravity not removed) or +-1 (g with gravity) can be flagged.
    """

    _STUCK_COLUMNS = ("acc_sprung", "acc_unsprung", "deflection")

    def __init__(self, issues: IssueLog, config: CheckConfig | None = None) -> None:
        self.issues = issues
        self.config = config or CheckConfig()
        self._last_t: dict[str, int] = {}
        self._eq_run: dict[str, int] = {}
        self._stuck: dict[tuple[str, str], tuple[float, int, int]] = {}  # (value, run length, run start t)
        self._window: list[Batch] = []
        self._window_n = 0

    def check(self, channel: str, batch: Batch) -> Batch:
        if len(batch) == 0:
            return batch
        batch = self._check_times(channel, batch)
        if len(batch) == 0:  # every sample was late: nothing left to check
            return batch
        for col in self._STUCK_COLUMNS:
            if col in batch.data:
                self._check_stuck(channel, col, batch)
        self._check_magnitude(channel, batch)
        return batch

    def finish(self) -> None:
        """Run the unit check on the last, partial window (if it holds at least 2 s at 100 Hz)."""
        if self._window_n >= 200:
            self._unit_check(Batch.concat(self._window))
        self._window, self._window_n = [], 0

    # -- timestamps -------------------------------------------------------------------------
    def _check_times(self, channel: str, batch: Batch) -> Batch:
        t = batch.t_ns
        last = self._last_t.get(channel)
        ahead = np.maximum.accumulate(t)
        prev = np.empty_like(t)
        prev[1:] = ahead[:-1]
        prev[0] = t[0] - 1 if last is None else last
        if last is not None:
            prev = np.maximum(prev, last)
        keep = t > prev
        if keep.all():
            self._last_t[channel] = int(t[-1])
            self._eq_run[channel] = 1
            return batch
        run = self._eq_run.get(channel, 1)
        for i in range(t.size):
            if keep[i]:
                run = 1
                continue
            ti, pi = int(t[i]), int(prev[i])
            if ti < pi:
                self.issues.add(IssueKind.OUT_OF_ORDER, f"{channel}: sample at t={ti} ns is {(pi - ti) / 1e6:.3f} ms "
                                f"before the previous one (t={pi} ns): dropped", channel=channel, t_ns=ti)
            else:
                run += 1
                self.issues.add(IssueKind.DUPLICATE_TIME, f"{channel}: duplicate timestamp t={ti} ns: later "
                                "sample dropped", channel=channel, t_ns=ti)
                if run == self.config.frozen_samples:
                    self.issues.add(IssueKind.FROZEN_TIME, f"{channel}: clock frozen at t={ti} ns "
                                    f"({run} samples with the same time)", channel=channel, t_ns=ti)
        self._eq_run[channel] = run
        self._last_t[channel] = max(int(ahead[-1]), last if last is not None else int(ahead[-1]))
        idx = np.flatnonzero(keep)
        return Batch(t[idx], {k: v[idx] for k, v in batch.data.items()}, batch.meta)

    # -- stuck sensor -----------------------------------------------------------------------
    def _check_stuck(self, channel: str, col: str, batch: Batch) -> None:
        v = batch.data[col]
        n = v.size
        value, run, start_t = self._stuck.get((channel, col), (math.nan, 0, 0))
        prev = np.empty_like(v)
        prev[0] = value
        prev[1:] = v[:-1]
        same = v == prev  # NaN breaks a run
        idx = np.arange(n)
        last_break = np.maximum.accumulate(np.where(same, -1, idx))
        runs = np.where(last_break < 0, run + idx + 1, idx - last_break + 1)
        starts = np.where(last_break < 0, -1, last_break)
        limit = self.config.stuck_samples
        for i in np.flatnonzero(runs == limit):
            t0 = start_t if starts[i] < 0 else int(batch.t_ns[starts[i]])
            self.issues.add(IssueKind.STUCK_SENSOR, f"{channel}.{col}: value {float(v[i])!r} repeated exactly "
                            f"{limit} times from t={t0} ns: sensor stuck?", channel=channel, t_ns=t0)
        last_start = start_t if starts[-1] < 0 else int(batch.t_ns[starts[-1]])
        self._stuck[(channel, col)] = (float(v[-1]), int(runs[-1]), last_start)

    # -- magnitudes and units ---------------------------------------------------------------
    def _check_magnitude(self, channel: str, batch: Batch) -> None:
        cfg = self.config
        if channel == "suspension":
            for col in ("acc_sprung", "acc_unsprung"):
                big = np.abs(batch.data[col]) > cfg.acc_limit
                if big.any():
                    i = int(np.argmax(big))
                    self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension.{col}: {int(big.sum())} samples above "
                                    f"{cfg.acc_limit:.0f} m/s^2 (first {float(batch.data[col][i])!r} at "
                                    f"t={int(batch.t_ns[i])} ns): wrong unit (mm/s^2, raw counts)?",
                                    channel=channel, t_ns=int(batch.t_ns[i]))
            self._window.append(batch)
            self._window_n += len(batch)
            if self._window_n >= cfg.window_samples:
                whole = Batch.concat(self._window)
                w = cfg.window_samples
                self._unit_check(whole.slice(0, w))
                rest = whole.slice(w, len(whole))
                self._window, self._window_n = ([rest], len(rest)) if len(rest) else ([], 0)
        elif channel == "speed":
            s = batch.data["speed"]
            bad = (s > cfg.speed_limit) | (s < 0)
            if bad.any():
                i = int(np.argmax(bad))
                self.issues.add(IssueKind.IMPLAUSIBLE, f"speed: {int(bad.sum())} samples outside 0..{cfg.speed_limit:g}"
                                f" m/s (first {float(s[i])!r} at t={int(batch.t_ns[i])} ns): km/h declared as m/s?",
                                channel=channel, t_ns=int(batch.t_ns[i]))
        elif channel == "gps":
            lat, lon = batch.data["latitude"], batch.data["longitude"]
            bad = (np.abs(lat) > 90) | (np.abs(lon) > 180)
            if bad.any():
                i = int(np.argmax(bad))
                self.issues.add(IssueKind.IMPLAUSIBLE, f"gps: {int(bad.sum())} fixes outside +-90/+-180 deg "
                                f"(first {float(lat[i])!r}, {float(lon[i])!r}): radians or 1e-7 deg raw?",
                                channel=channel, t_ns=int(batch.t_ns[i]))

    def _unit_check(self, w: Batch) -> None:
        t0 = int(w.t_ns[0])
        span = f"{t0}..{int(w.t_ns[-1])} ns"
        a_s, a_u = w.data["acc_sprung"], w.data["acc_unsprung"]
        for name, a in (("acc_sprung", a_s), ("acc_unsprung", a_u)):
            fin = a[np.isfinite(a)]
            if fin.size < 10:
                continue
            mean, std = float(fin.mean()), float(fin.std())
            if 7.8 < abs(mean) < 11.8:
                self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension.{name}: mean {mean:.2f} m/s^2 over {span}: "
                                "gravity not removed? (the contract wants it removed: offset -9.80665)",
                                channel="suspension", t_ns=t0)
            elif 0.8 < abs(mean) < 1.2 and std < 0.5:
                self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension.{name}: mean {mean:.3f}, std {std:.3f} over "
                                f"{span}: looks like g with gravity included, m/s^2 declared",
                                channel="suspension", t_ns=t0)
        k = _kinematic_ratio(w, self.config.coherence_band_hz)
        if k is not None and not (0.5 < k < 2.0):
            hint = (" accelerations look like g where m/s^2 is declared (scale 9.80665)" if 0.05 < k < 0.2 else
                    " deflection in mm where m is declared?" if 5e-4 < k < 2e-3 else " units inconsistent")
            self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension: acc_sprung - acc_unsprung = {k:.3f} x "
                            f"d^2(deflection)/dt^2 over {span} (1.0 expected):{hint}", channel="suspension", t_ns=t0)


def _kinematic_ratio(w: Batch, band: tuple[float, float]) -> float | None:
    """Least-squares k in ``A(f) = k * (-(2 pi f)^2 D(f))`` over ``band``; None if not measurable."""
    a = w.data["acc_sprung"] - w.data["acc_unsprung"]
    d = w.data["deflection"]
    ok = np.isfinite(a) & np.isfinite(d)
    if ok.sum() < 0.9 * a.size or a.size < 200:
        return None
    dt = np.median(np.diff(w.t_ns)) / 1e9
    if not dt > 0:
        return None
    a = np.where(ok, a, 0.0) - a[ok].mean()
    d = np.where(ok, d, 0.0) - d[ok].mean()
    f = np.fft.rfftfreq(a.size, dt)
    m = (f > band[0]) & (f < band[1])
    if m.sum() < 5:
        return None
    A, P = np.fft.rfft(a)[m], -((2 * np.pi * f[m]) ** 2) * np.fft.rfft(d)[m]
    den = float(np.sum(np.abs(P) ** 2))
    if den <= 1e-12 * a.size:
        return None
    return float(np.sum((A * np.conj(P)).real) / den)


class RowJoiner:
    """Assembles channel rows from messages that each carry some fields.

    A message from a channel's *row source* (the source of the channel's first column) makes
    a row at its time; the channel's other fields come from the same message or, if they
    come from other sources, from the latest value at or before the row time not older than
    ``max_age_ns`` (else NaN, counted as missing). Rows are released when the input time
    moves past them, so messages of several sources with the same time join in any order.
    """

    def __init__(self, sources: Mapping[str, str], issues: IssueLog, *, max_age_ns: int = 1_000_000_000) -> None:
        # sources: field -> source key (topic, frame name); fields without a source stay NaN
        self.sources = dict(sources)
        self.issues = issues
        self.max_age_ns = max_age_ns
        self.row_source = {ch: self.sources.get(cols[0]) for ch, cols in CHANNELS.items()}
        self._held: dict[str, tuple[int, float]] = {}
        self._pending: list[tuple[str, int, dict[str, float]]] = []
        self._cur_t: int | None = None
        self._rows: dict[str, tuple[list[int], list[list[float]]]] = {ch: ([], []) for ch in CHANNELS}

    def push(self, t_ns: int, source: str, values: Mapping[str, float]) -> None:
        if self._cur_t is not None and t_ns != self._cur_t:
            self._release()
        self._cur_t = t_ns
        for name, v in values.items():
            self._held[name] = (t_ns, v)
        for ch, src in self.row_source.items():
            if src == source and CHANNELS[ch][0] in values:
                self._pending.append((ch, t_ns, dict(values)))

    def _release(self) -> None:
        for ch, t, own in self._pending:
            row = []
            for name in CHANNELS[ch]:
                if name in own:
                    row.append(own[name])
                    continue
                src = self.sources.get(name)
                held = self._held.get(name)
                if src is None:
                    row.append(math.nan)
                elif held is not None and 0 <= t - held[0] <= self.max_age_ns:
                    row.append(held[1])
                else:
                    row.append(math.nan)
                    self.issues.add(IssueKind.MISSING_VALUE, f"{ch}.{name}: no value from {src!r} within "
                                    f"{self.max_age_ns / 1e6:g} ms before t={t} ns", channel=ch, t_ns=t)
            ts, rows = self._rows[ch]
            ts.append(t)
            rows.append(row)
        self._pending = []

    def take(self, *, final: bool = False) -> dict[str, Batch]:
        """The rows released so far, per channel (``final`` releases the pending ones too)."""
        if final:
            self._release()
        out = {}
        for ch, (ts, rows) in self._rows.items():
            arr = np.asarray(rows, float).reshape(len(rows), len(CHANNELS[ch]))
            out[ch] = Batch(np.asarray(ts, np.int64), {c: arr[:, i].copy() for i, c in enumerate(CHANNELS[ch])})
        self._rows = {ch: ([], []) for ch in CHANNELS}
        return out


def to_float(value: Any, issues: IssueLog, what: str, *, t_ns: int | None = None, channel: str | None = None,
             where: str | None = None) -> float:
    """A decoded value as float; null/bool/non-numbers -> NaN (missing), NaN/inf -> NaN (non-finite), both counted."""
    if value is None:
        issues.add(IssueKind.MISSING_VALUE, f"{what}: null", t_ns=t_ns, channel=channel, where=where)
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        issues.add(IssueKind.MALFORMED_RECORD, f"{what}: {value!r} is not a number", t_ns=t_ns, channel=channel,
                   where=where)
        return math.nan
    try:
        x = float(value)
    except OverflowError:  # an integer beyond float64 (e.g. 400 digits): a value, not a reason to stop
        text = str(value)
        issues.add(IssueKind.NON_FINITE, f"{what}: integer {text[:24]}... ({len(text)} digits) is beyond float64",
                   t_ns=t_ns, channel=channel, where=where)
        return math.nan
    if not math.isfinite(x):
        issues.add(IssueKind.NON_FINITE, f"{what}: {x!r}", t_ns=t_ns, channel=channel, where=where)
        return math.nan
    return x


class SensorReader(ABC):
    """Base of the recording readers: ``chunks()`` streams, ``read()`` loads all; close what you open.

    Subclasses implement ``_chunks()``, yielding raw channel batches; the base runs the
    :class:`StreamChecker` over them and attaches the issues to each chunk.
    """

    def __init__(self, source: str, *, checks: CheckConfig | None = None) -> None:
        self.source = source
        self.issues = IssueLog(source)
        self.checker = StreamChecker(self.issues, checks)
        self._closed = False

    @abstractmethod
    def _chunks(self) -> Iterator[Mapping[str, Batch]]:
        """Yield ``{channel: Batch}`` per chunk of input, in input order."""

    def chunks(self) -> Iterator[SensorStreams]:
        for raw in self._chunks():
            yield self._make(raw)
        self.checker.finish()
        issues, counts = self.issues.drain()
        if issues or counts:
            yield SensorStreams(_empty("suspension"), _empty("speed"), _empty("gps"), issues, counts, self.source)

    def _make(self, raw: Mapping[str, Batch]) -> SensorStreams:
        checked = {ch: self.checker.check(ch, raw.get(ch) or _empty(ch)) for ch in CHANNELS}
        issues, counts = self.issues.drain()
        return SensorStreams(checked["suspension"], checked["speed"], checked["gps"], issues, counts, self.source)

    def read(self) -> SensorStreams:
        """All chunks concatenated (loads the whole recording)."""
        try:
            return SensorStreams.concat(self.chunks(), self.source)
        finally:
            self.close()

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def default_dbc_path() -> Path:
    """The packaged DBC (roadstream/config/vehicle.dbc; config/ at the repository root links to it)."""
    res = resources.files("roadstream") / "config" / "vehicle.dbc"
    return Path(str(res))


def _is_can_csv(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            head = fh.readline().strip().lower()
    except OSError as exc:
        raise InputError(f"{path}: cannot open: {exc}") from None
    return head.startswith("timestamp,arbitration_id")


def open_recording(path: str | Path, *, dbc: str | Path | None = None,
                   mapping: McapMapping | CsvMapping | Mapping[str, Any] | None = None,
                   checks: CheckConfig | None = None, chunk_size: int = 10_000,
                   side_topics: tuple[str, ...] = ()) -> SensorReader:
    """A reader for ``path``, chosen by its extension.

    ``.mcap`` -> :class:`~roadstream.io.mcap_source.McapSource` (``mapping``: topics/fields);
    ``.asc .blf .log .trc`` and python-can ``.csv`` logs -> :class:`~roadstream.io.can_io.CanLogReader`
    (``dbc`` defaults to the packaged vehicle.dbc; ``mapping``: DBC signals); other ``.csv`` ->
    :class:`~roadstream.io.csv_io.CsvSource` (``mapping``: columns/units).
    ``chunk_size`` is in records (frames, messages, rows) per chunk. ``side_topics`` (MCAP only):
    JSON topics decoded in the same pass and kept for ``take_side`` (the replay's /truth/road).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    ext = p.suffix.lower()
    if ext == ".mcap":
        from .mcap_source import McapMapping, McapSource

        if mapping is not None and not isinstance(mapping, (McapMapping, Mapping)):
            raise InputError(f"{p}: an MCAP file takes a McapMapping or a dict, got {type(mapping).__name__}")
        mm = McapMapping.from_dict(mapping) if isinstance(mapping, Mapping) else mapping
        return McapSource(p, mm, checks=checks, chunk_size=chunk_size, side_topics=side_topics)
    if ext in (".asc", ".blf", ".log", ".trc") or (ext == ".csv" and _is_can_csv(p)):
        from .can_io import CanLogReader, CanMapping

        if mapping is not None and not isinstance(mapping, (CanMapping, Mapping)):
            raise InputError(f"{p}: a CAN log takes a CanMapping or a dict, got {type(mapping).__name__}")
        can_map = CanMapping.from_dict(mapping) if isinstance(mapping, Mapping) else mapping
        return CanLogReader(p, dbc if dbc is not None else default_dbc_path(), mapping=can_map, checks=checks,
                            chunk_size=chunk_size)
    if ext == ".csv":
        from .csv_io import CsvMapping, CsvSource

        if mapping is not None and not isinstance(mapping, (CsvMapping, Mapping)):
            raise InputError(f"{p}: a CSV file takes a CsvMapping or a dict, got {type(mapping).__name__}")
        cm = CsvMapping.from_dict(mapping) if isinstance(mapping, Mapping) else mapping
        return CsvSource(p, cm, checks=checks, chunk_size=chunk_size)
    raise InputError(f"{p}: unknown recording format {ext!r}; supported: {', '.join(RECORDING_EXTENSIONS)}")


def read_recording(path: str | Path, *, dbc: str | Path | None = None,
                   mapping: McapMapping | CsvMapping | Mapping[str, Any] | None = None,
                   checks: CheckConfig | None = None, chunk_size: int = 10_000) -> SensorStreams:
    """``open_recording(...).read()``: the whole recording at once."""
    return open_recording(path, dbc=dbc, mapping=mapping, checks=checks, chunk_size=chunk_size).read()
