"""The reader base: the decoded result (:class:`SensorStreams`), the row joiner and :class:`SensorReader`."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

import numpy as np

from ..core.batch import Batch
from .checks import CheckConfig, StreamChecker
from .fields import CHANNELS
from .issues import Issue, IssueKind, IssueLog

__all__ = ["RowJoiner", "SensorReader", "SensorStreams"]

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
