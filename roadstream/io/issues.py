"""What a reader found wrong with its input: issue kinds, records, and the log that counts them."""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

__all__ = ["Issue", "IssueKind", "IssueLog", "to_float"]

log = logging.getLogger("roadstream.io")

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
