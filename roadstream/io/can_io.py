"""CAN input and output: python-can buses and log files, decoded with cantools from a DBC.

Reading: :class:`CanLogReader` reads a log by its extension with python-can's readers
(``.asc``, ``.blf``, ``.log`` candump, ``.trc``, python-can ``.csv``); :class:`CanBusSource`
reads a live bus opened by :func:`open_can_bus` (any python-can interface). Both feed the
frames to a :class:`CanDecoder`, which maps DBC signals to the contract fields
(:class:`CanMapping`; the default fits config/vehicle.dbc), converts the DBC units
(``km/h`` -> m/s, ...) and joins frames into channel rows.

Timestamps come from the frames: python-can's float seconds become int64 ns with
:func:`~roadstream.io.inputs.seconds_to_ns` (nearest ns; the formats hold microseconds
(ASC, candump, TRC) or nanoseconds (BLF), so nothing is lost).

Bad frames never raise: unknown ids, remote frames and error frames are ignored and
counted; a frame whose length is not the DBC's, that cantools cannot decode, or with a
signal outside its DBC ``[min|max]`` is counted as ``malformed_frame`` with the id and the
reason (an out-of-range signal becomes NaN, the frame's other signals are kept). A text
log line that is not a frame is counted with its line number, and reading goes on at the
next line; a damaged BLF is read up to the damage.

Writing: :func:`write_can_log` encodes a simulated :class:`~roadstream.scenarios.Drive`
through the same DBC (format by extension), :func:`drive_frames` gives the frames for a bus.

>>> from roadstream.scenarios import simulate, get_scenario
>>> import tempfile, os
>>> drive = simulate(get_scenario("P2"), seed=1, duration_s=1.0)
>>> path = os.path.join(tempfile.mkdtemp(), "drive.asc")
>>> write_can_log(drive, path)
174
>>> s = CanLogReader(path).read()
>>> len(s.suspension), float(abs(s.suspension["acc_sprung"] - drive.suspension["acc_sprung"]).max()) <= 5e-5
(101, True)
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from .checks import CheckConfig
from .fields import FIELDS, InputError, seconds_to_ns, time_in_range, unit_factor
from .issues import IssueKind, IssueLog
from .recordings import default_dbc_path
from .streams import RowJoiner, SensorReader

if TYPE_CHECKING:
    import can
    import cantools.database

    from ..core.batch import Batch
    from ..scenarios import Drive

__all__ = [
    "CAN_LOG_EXTENSIONS",
    "DEFAULT_CAN_SIGNALS",
    "CanBusConfig",
    "CanBusSource",
    "CanDecoder",
    "CanLogReader",
    "CanMapping",
    "drive_frames",
    "load_dbc",
    "open_can_bus",
    "write_can_log",
]

CAN_LOG_EXTENSIONS = (".asc", ".blf", ".log", ".trc", ".csv")
CAN_WRITE_EXTENSIONS = (".asc", ".blf", ".log", ".trc", ".csv")

#: contract field -> (DBC message name, signal name) in config/vehicle.dbc
DEFAULT_CAN_SIGNALS: dict[str, tuple[str, str]] = {
    "acc_sprung": ("SUSPENSION", "AccSprung"),
    "acc_unsprung": ("SUSPENSION", "AccUnsprung"),
    "deflection": ("SUSPENSION", "Deflection"),
    "speed": ("WHEEL_SPEED", "VehicleSpeed"),
    "latitude": ("GPS_POSITION", "Latitude"),
    "longitude": ("GPS_POSITION", "Longitude"),
    "altitude": ("GPS_ALTITUDE", "Altitude"),
}


@dataclass(frozen=True)
class CanMapping:
    """Which DBC signal carries each contract field. Fields left out stay NaN (deflection, altitude).

    >>> CanMapping.from_dict({"acc_sprung": "BODY_IMU.AccZ", "acc_unsprung": "WHEEL_IMU.AccZ"}).signals["acc_sprung"]
    ('BODY_IMU', 'AccZ')
    """

    signals: Mapping[str, tuple[str, str]] = field(default_factory=lambda: dict(DEFAULT_CAN_SIGNALS))
    max_age_ns: int = 1_000_000_000  # a field from another frame older than this is missing

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CanMapping:
        """``{field: "MESSAGE.Signal" or [message, signal]}``, plus an optional ``max_age_ns``."""
        sig: dict[str, tuple[str, str]] = {}
        for name, v in d.items():
            if name == "max_age_ns":
                continue
            if name not in FIELDS:
                raise InputError(f"CAN mapping: unknown field {name!r}; fields: {list(FIELDS)}")
            if isinstance(v, str) and "." in v:
                msg, _, s = v.partition(".")
                sig[name] = (msg, s)
            elif isinstance(v, (list, tuple)) and len(v) == 2:
                sig[name] = (str(v[0]), str(v[1]))
            else:
                raise InputError(f"CAN mapping: field {name!r} = {v!r}; expected 'MESSAGE.Signal'")
        return cls(sig, int(d.get("max_age_ns", 1_000_000_000)))


def load_dbc(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load a DBC (default: the packaged vehicle.dbc). Errors name the file."""
    import cantools

    p = Path(path) if path is not None else default_dbc_path()
    try:
        db = cantools.database.load_file(str(p), strict=True)
    except FileNotFoundError:
        raise InputError(f"DBC {p}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - cantools raises several parser errors
        raise InputError(f"DBC {p}: cannot be parsed: {exc}") from None
    if not isinstance(db, cantools.database.can.Database):
        raise InputError(f"DBC {p}: not a CAN database")
    return db


def _as_db(dbc: Any) -> cantools.database.can.Database:
    if dbc is None or isinstance(dbc, (str, Path)):
        return load_dbc(dbc)
    return dbc


class CanDecoder:
    """Frames in, channel rows out. Stateful (joins fields of different frames); one per stream.

    >>> import can
    >>> db = load_dbc()
    >>> dec = CanDecoder(db, IssueLog("doc"))
    >>> m = db.get_message_by_name("WHEEL_SPEED")
    >>> dec.feed(can.Message(timestamp=0.5, arbitration_id=m.frame_id, data=m.encode({"VehicleSpeed": 36.0}),
    ...                      is_extended_id=False))
    >>> dec.take(final=True)["speed"]["speed"].tolist()
    [10.0]
    """

    def __init__(self, db: cantools.database.can.Database, issues: IssueLog,
                 mapping: CanMapping | None = None) -> None:
        self.db = db
        self.issues = issues
        self.mapping = mapping or CanMapping()
        # message name -> [(field, signal name, unit factor, min, max, sna raw-scaled value or None)]
        self._fields: dict[str, list[tuple[str, str, float, float | None, float | None]]] = {}
        names = {m.name for m in db.messages}
        for fld, (mname, sname) in self.mapping.signals.items():
            if mname not in names:
                raise InputError(f"CAN mapping: {fld!r} -> {mname}.{sname}: the DBC has no message {mname!r}; "
                                 f"messages: {sorted(names)}")
            msg = db.get_message_by_name(mname)
            try:
                sig = msg.get_signal_by_name(sname)
            except KeyError:
                raise InputError(f"CAN mapping: {fld!r} -> {mname}.{sname}: message {mname} has no signal "
                                 f"{sname!r}; signals: {[s.name for s in msg.signals]}") from None
            factor = unit_factor(sig.unit, fld, f"DBC signal {mname}.{sname}: ")
            self._fields.setdefault(mname, []).append((fld, sname, factor, sig.minimum, sig.maximum))
        self.joiner = RowJoiner({f: ms[0] for f, ms in self.mapping.signals.items()}, issues,
                                max_age_ns=self.mapping.max_age_ns)
        self.frames = 0
        self._unknown_ids: set[int] = set()

    def feed(self, msg: can.Message, where: str | None = None, offset_ns: int = 0) -> None:
        """Decode one frame; problems are counted in ``issues``, never raised. ``offset_ns`` is added to the
        frame's time (an ASC log's absolute start: its times are relative to it)."""
        self.frames += 1
        at = f" ({where})" if where else ""
        t_ns = seconds_to_ns(msg.timestamp) + offset_ns if math.isfinite(msg.timestamp) else None
        if t_ns is not None and not time_in_range(t_ns):
            self.issues.add(IssueKind.MALFORMED_FRAME, f"frame 0x{msg.arbitration_id:X} at t={msg.timestamp!r} s: "
                            f"time {t_ns} ns is outside 0..{(1 << 63) - 1} ns (int64, MCAP log_time): dropped{at}",
                            where=where)
            return
        if msg.is_error_frame:
            self.issues.add(IssueKind.ERROR_FRAME, f"error frame at t={msg.timestamp!r} s{at}", t_ns=t_ns, where=where)
            return
        fid = msg.arbitration_id
        if msg.is_remote_frame:
            self.issues.add(IssueKind.REMOTE_FRAME, f"remote frame 0x{fid:X} at t={msg.timestamp!r} s{at}: ignored",
                            t_ns=t_ns, where=where)
            return
        try:
            mdef = self.db.get_message_by_frame_id(fid)
        except KeyError:
            first = fid not in self._unknown_ids
            self._unknown_ids.add(fid)
            self.issues.add(IssueKind.UNKNOWN_ID, f"frame id 0x{fid:X} is not in the DBC: ignored"
                            + ("" if first else " (again)") + at, t_ns=t_ns, where=where)
            return
        fields = self._fields.get(mdef.name)
        if not fields:
            return  # a known frame that carries no mapped signal
        name = f"frame 0x{fid:X} {mdef.name}"
        if t_ns is None:
            self.issues.add(IssueKind.MALFORMED_FRAME, f"{name}: timestamp {msg.timestamp!r}{at}", where=where)
            return
        data = bytes(msg.data)
        if len(data) != mdef.length:
            dlc = f"DLC {msg.dlc}, {len(data)} data bytes" if msg.dlc != len(data) else f"DLC {len(data)}"
            self.issues.add(IssueKind.MALFORMED_FRAME, f"{name} at t={t_ns} ns: {dlc}, the DBC says {mdef.length}{at}",
                            t_ns=t_ns, where=where)
            return
        try:
            decoded = mdef.decode(data, decode_choices=True, scaling=True)
        except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
            self.issues.add(IssueKind.MALFORMED_FRAME, f"{name} at t={t_ns} ns: cannot decode: {exc}{at}",
                            t_ns=t_ns, where=where)
            return
        values: dict[str, float] = {}
        if not isinstance(decoded, dict):  # a container (multiplexed PDU) frame: not supported
            self.issues.add(IssueKind.MALFORMED_FRAME, f"{name} at t={t_ns} ns: container frames are not supported{at}",
                            t_ns=t_ns, where=where)
            return
        for fld, sname, factor, lo, hi in fields:
            v = decoded.get(sname)
            if not isinstance(v, (int, float)):  # a named value: SNA or another choice
                if FIELDS[fld][2]:
                    self.issues.add(IssueKind.MISSING_VALUE, f"{name} at t={t_ns} ns: {sname} = {v}{at}",
                                    channel=FIELDS[fld][0], t_ns=t_ns, where=where)
                values[fld] = math.nan
                continue
            x = float(v)
            if (lo is not None and x < lo - 1e-9 * abs(lo)) or (hi is not None and x > hi + 1e-9 * abs(hi)):
                self.issues.add(IssueKind.MALFORMED_FRAME, f"{name} at t={t_ns} ns: signal {sname} = {x!r} outside "
                                f"its range [{lo}, {hi}]: set to NaN{at}", channel=FIELDS[fld][0], t_ns=t_ns,
                                where=where)
                x = math.nan
            values[fld] = x * factor if factor != 1.0 else x
        self.joiner.push(t_ns, mdef.name, values)

    def take(self, *, final: bool = False) -> dict[str, Batch]:
        return self.joiner.take(final=final)


# -- log files -------------------------------------------------------------------------------

_BENIGN = re.compile(r"^\s*($|//|;|\$|date\s|base\s|(no\s+)?internal\s+events|begin\s+triggerblock|"
                     r"end\s+triggerblock|([\d.]+\s+)?start\s+of\s+measurement|timestamp,arbitration_id)",
                     re.IGNORECASE)


_ASC_DATE = re.compile(r"^\s*(?:(begin\s+triggerblock)|date)\s+\w+\s+(\w+)\s+(\d{1,2})\s+(\d{1,2}):(\d{2}):(\d{2})"
                       r"(?:\.(\d+))?(?:\s+([ap]m))?\s+(\d{4})\s*$", re.IGNORECASE)
_MONTHS = {m: i + 1 for i, m in enumerate(("jan", "feb", "mar", "apr", "may", "jun", "jul", "aug", "sep", "oct", "nov",
                                           "dec"))}
_MONTHS.update({"mär": 3, "mrz": 3, "mai": 5, "okt": 10, "dez": 12})
#: the longest text line read whole; a longer one is read piecewise and reported (memory stays bounded)
MAX_LINE_CHARS = 1 << 17


def asc_start_ns(line: str) -> tuple[bool, int] | None:
    """(is a triggerblock line, its date as int ns since the epoch, local time) of an ASC ``date`` or
    ``Begin Triggerblock`` line; None if the line is neither or its date is not understood.

    The fraction of the seconds is milliseconds: CANoe writes three digits; python-can's writer writes
    the milliseconds unpadded (``.5`` for 5 ms), so fewer than three digits are read as a number of ms.

    >>> (asc_start_ns("Begin Triggerblock Thu Jan 01 00:00:00.5 1970")[1]
    ...  - asc_start_ns("date Thu Jan 01 00:00:00 1970")[1])
    5000000
    """
    import datetime as dt

    m = _ASC_DATE.match(line)
    if m is None:
        return None
    trig, mon, day, hh, mm, ss, frac, ampm, year = m.groups()
    month = _MONTHS.get(mon[:3].lower()) or _MONTHS.get(mon.lower())
    if month is None:
        return None
    h = int(hh)
    if ampm:
        h = h % 12 + (12 if ampm.lower() == "pm" else 0)
    try:
        base = dt.datetime(int(year), month, int(day), h, int(mm), int(ss))
        sec = int(base.timestamp())  # local time, as the writers (CANoe, python-can) write it
    except (ValueError, OverflowError, OSError):
        return None
    if not frac:
        sub = 0
    elif len(frac) < 3:
        sub = int(frac) * 1_000_000
    else:
        sub = int(frac[:9].ljust(9, "0"))
    return trig is not None, sec * 1_000_000_000 + sub


class _LineTap:
    """A text file as a line iterator that remembers line numbers and the lines since the last frame.

    Lines are read at most ``MAX_LINE_CHARS`` at a time: a longer one is skipped (its number kept in
    ``too_long``) and comes out as an empty line. For ASC logs (``asc=True``) it follows the ``date`` /
    ``Begin Triggerblock`` lines: ``start_ns`` is the absolute start the frames' times are relative to."""

    def __init__(self, fh: TextIO, *, asc: bool = False) -> None:
        self._fh = fh
        self.lineno = 0
        self.since: list[tuple[int, str]] = []
        self.header: list[str] | None = None  # lines before the first frame, replayed on a restart
        self._replay: list[str] = []
        self.too_long: list[tuple[int, int]] = []
        self.asc = asc
        self.start_ns = 0
        self.bad_dates: list[tuple[int, str]] = []
        self._trigger_seen = False

    def __iter__(self) -> _LineTap:
        return self

    def __next__(self) -> str:
        if self._replay:
            return self._replay.pop(0)
        line = self._fh.readline(MAX_LINE_CHARS + 1)
        if not line:
            raise StopIteration
        self.lineno += 1
        if len(line) > MAX_LINE_CHARS and line[-1] not in "\r\n":
            n = len(line)
            while True:
                more = self._fh.readline(1 << 16)
                n += len(more)
                if not more or more[-1] in "\r\n":
                    break
            self.too_long.append((self.lineno, n))
            line = "\n"
        elif self.asc and line[:40].lstrip()[:1] in ("b", "B", "d", "D"):
            self._asc_date(line)
        self.since.append((self.lineno, line))
        return line

    def _asc_date(self, line: str) -> None:
        head = line.lstrip().lower()
        if not head.startswith(("date", "begin")):
            return
        got = asc_start_ns(line)
        if got is None:
            if head.startswith("date") or re.match(r"begin\s+triggerblock", head):
                self.bad_dates.append((self.lineno, line.strip()[:80]))
            return
        trig, t = got
        if trig or not self._trigger_seen:  # a triggerblock's date wins over the file's date header
            self.start_ns = t
            self._trigger_seen = self._trigger_seen or trig

    def replay_header(self) -> None:
        self._replay = list(self.header or [])

    def close(self) -> None:  # the readers close their file when done; the owner closes the real one
        pass

    def readline(self) -> str:  # some readers peek with readline()
        try:
            return next(self)
        except StopIteration:
            return ""


_TEXT_READERS = {".asc": "ASCReader", ".log": "CanutilsLogReader", ".trc": "TRCReader", ".csv": "CSVReader"}


class CanLogReader(SensorReader):
    """A CAN log file read with python-can's reader for its extension, decoded with a DBC.

    ``chunk_size`` frames per chunk. See the module docstring for what counts as bad input.
    """

    def __init__(self, path: str | Path, dbc: Any = None, *, mapping: CanMapping | None = None,
                 checks: CheckConfig | None = None, chunk_size: int = 10_000) -> None:
        self.path = Path(path)
        super().__init__(str(self.path), checks=checks)
        self.ext = self.path.suffix.lower()
        if self.ext not in CAN_LOG_EXTENSIONS:
            raise InputError(f"{self.path}: not a CAN log extension; supported: {', '.join(CAN_LOG_EXTENSIONS)}")
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such file")
        self.decoder = CanDecoder(_as_db(dbc), self.issues, mapping)
        self.chunk_size = max(1, int(chunk_size))

    def _chunks(self) -> Iterator[Mapping[str, Batch]]:
        frames = self._frames_blf() if self.ext == ".blf" else self._frames_text()
        self._offset_ns = 0
        for n, (msg, where) in enumerate(frames, 1):
            self.decoder.feed(msg, where, self._offset_ns)
            if n % self.chunk_size == 0:
                yield self.decoder.take()
        yield self.decoder.take(final=True)

    def _frames_text(self) -> Iterator[tuple[can.Message, str]]:
        import can

        cls = getattr(can, _TEXT_READERS[self.ext])
        with open(self.path, encoding="utf-8", errors="replace", newline=None) as fh:
            tap = _LineTap(fh, asc=self.ext == ".asc")
            last_fail = -1
            while True:
                reader = cls(tap)  # type: ignore[arg-type]
                try:
                    for msg in reader:
                        if tap.header is None:
                            tap.header = [text for _, text in tap.since[:-1] if _BENIGN.match(text)]
                            tap.since = tap.since[-1:]
                        self._skipped(tap, keep_last=True)
                        self._offset_ns = tap.start_ns
                        yield msg, f"line {tap.lineno}"
                    self._skipped(tap, keep_last=False)
                    return
                except Exception as exc:  # the reader choked on a line: report it, go on after it  # noqa: BLE001 - bad input must not stop the stream
                    if tap.lineno == last_fail:  # no progress: the reader fails without reading (give up)
                        self.issues.add(IssueKind.CORRUPT, f"{self.path}:{tap.lineno}: reader failed without "
                                        f"progress ({type(exc).__name__}: {exc}); rest of file not read",
                                        where=f"line {tap.lineno}")
                        return
                    last_fail = tap.lineno
                    bad = tap.since[-1] if tap.since else (tap.lineno, "")
                    tap.since = tap.since[:-1]
                    self._skipped(tap, keep_last=False)
                    self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{bad[0]}: not a CAN frame "
                                    f"({type(exc).__name__}: {exc}): {bad[1].strip()[:80]!r}", where=f"line {bad[0]}")
                    if tap.header is None:
                        tap.header = []
                    tap.replay_header()

    def _skipped(self, tap: _LineTap, *, keep_last: bool) -> None:
        for lineno, n in tap.too_long:
            self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{lineno}: line of {n} characters, more than "
                            f"{MAX_LINE_CHARS}: skipped", where=f"line {lineno}")
        tap.too_long = []
        for lineno, text in tap.bad_dates:
            self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{lineno}: ASC start date {text!r} not "
                            "understood: times stay relative to the previous start", where=f"line {lineno}")
        tap.bad_dates = []
        lines = tap.since[:-1] if keep_last else tap.since
        for lineno, text in lines:
            if not _BENIGN.match(text):
                self.issues.add(IssueKind.MALFORMED_RECORD, f"{self.path}:{lineno}: not a CAN frame, skipped: "
                                f"{text.strip()[:80]!r}", where=f"line {lineno}")
        tap.since = []

    def _frames_blf(self) -> Iterator[tuple[can.Message, str]]:
        import can

        with open(self.path, "rb") as fh:
            size = fh.seek(0, 2)
            fh.seek(0)
            count, last_t = 0, None
            try:
                reader = can.BLFReader(fh)
                for msg in reader:
                    count += 1
                    last_t = msg.timestamp
                    yield msg, f"object {count}"
            except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
                pos = fh.tell()
                self.issues.add(IssueKind.CORRUPT, f"{self.path}: unreadable at or before byte {pos} "
                                f"({type(exc).__name__}: {exc or 'bad data'}); read {count} frames, the last at "
                                f"t={last_t!r} s; the rest of the file is lost", where=f"byte {pos}")
                return
            # python-can stops quietly where a cut file ends: the header's file size and an object left
            # half read (the reader's tail) tell
            declared = int(getattr(reader, "file_size", 0) or 0)
            tail = len(getattr(reader, "_tail", b"") or b"")
            if (declared and size < declared) or tail:
                what = (f"ends at byte {size}, its header says {declared} bytes" if declared and size < declared
                        else f"its last {tail} bytes are an object cut short")
                self.issues.add(IssueKind.TRUNCATED, f"{self.path}: the BLF file {what}: read {count} frames, the "
                                f"last at t={last_t!r} s; the rest is lost", where=f"byte {size}")


# -- live buses ------------------------------------------------------------------------------

@dataclass(frozen=True)
class CanBusConfig:
    """A python-can bus. ``interface=None`` uses python-can's own configuration (file or environment).

    ``options`` go to ``can.Bus`` unchanged (e.g. ``{"fd": True}``, ``{"preserve_timestamps": True}``
    for ``virtual``). ``can_filters`` default to the DBC's frame ids (see :func:`open_can_bus`).
    """

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    filter_dbc_ids: bool = False


def open_can_bus(config: CanBusConfig, dbc: Any = None) -> can.BusABC:
    """Open the bus; errors say which interface and channel failed."""
    import can

    kwargs: dict[str, Any] = dict(config.options)
    if config.interface is not None:
        kwargs["interface"] = config.interface
    if config.channel is not None:
        kwargs["channel"] = config.channel
    if config.bitrate is not None:
        kwargs["bitrate"] = config.bitrate
    if config.filter_dbc_ids:
        db = _as_db(dbc)
        kwargs["can_filters"] = [{"can_id": m.frame_id, "can_mask": 0x1FFFFFFF if m.is_extended_frame else 0x7FF,
                                  "extended": m.is_extended_frame} for m in db.messages]
    try:
        return can.Bus(**kwargs)
    except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
        raise InputError(f"CAN bus interface={config.interface!r} channel={config.channel!r}: cannot open: "
                         f"{type(exc).__name__}: {exc}") from None


class CanBusSource(SensorReader):
    """Frames from a live python-can bus, decoded with a DBC, in chunks.

    A chunk is released after ``chunk_frames`` frames or ``chunk_timeout_s`` without a frame.
    The stream ends after ``idle_timeout_s`` without a frame (None: never), after
    ``max_frames``, or when :meth:`close` is called. The bus is shut down on close only if
    this source opened it (``CanBusSource.open``).

    >>> import can
    >>> bus = can.Bus(interface="virtual", channel="doc", preserve_timestamps=True)
    >>> src = CanBusSource(bus, idle_timeout_s=0.05)
    >>> len(src.read().suspension)
    0
    >>> bus.shutdown()
    """

    def __init__(self, bus: can.BusABC, dbc: Any = None, *, mapping: CanMapping | None = None,
                 checks: CheckConfig | None = None, chunk_frames: int = 1000, chunk_timeout_s: float = 0.1,
                 idle_timeout_s: float | None = None, max_frames: int | None = None, owns_bus: bool = False) -> None:
        super().__init__(f"CAN bus {bus.channel_info}", checks=checks)
        self.bus = bus
        self.decoder = CanDecoder(_as_db(dbc), self.issues, mapping)
        self.chunk_frames = max(1, int(chunk_frames))
        self.chunk_timeout_s = chunk_timeout_s
        self.idle_timeout_s = idle_timeout_s
        self.max_frames = max_frames
        self._owns_bus = owns_bus

    @classmethod
    def open(cls, config: CanBusConfig, dbc: Any = None, **options: Any) -> CanBusSource:
        db = _as_db(dbc)
        return cls(open_can_bus(config, db), db, owns_bus=True, **options)

    def _chunks(self) -> Iterator[Mapping[str, Batch]]:
        n_chunk = 0
        idle_since = time.monotonic()  # the I/O edge: only used for timeouts, never for timestamps
        while not self._closed:
            if self.max_frames is not None and self.decoder.frames >= self.max_frames:
                break
            msg = self.bus.recv(timeout=self.chunk_timeout_s)
            if msg is None:
                if n_chunk:
                    yield self.decoder.take()
                    n_chunk = 0
                if self.idle_timeout_s is not None and time.monotonic() - idle_since >= self.idle_timeout_s:
                    break
                continue
            idle_since = time.monotonic()
            self.decoder.feed(msg, f"frame {self.decoder.frames + 1}")
            n_chunk += 1
            if n_chunk >= self.chunk_frames:
                yield self.decoder.take()
                n_chunk = 0
        yield self.decoder.take(final=True)

    def close(self) -> None:
        if self._owns_bus and not self._closed:
            self.bus.shutdown()
        super().close()


# -- writing ---------------------------------------------------------------------------------

def drive_frames(drive: Drive, dbc: Any = None, *, start_time_s: float = 0.0,
                 channel: str | int | None = None) -> Iterator[can.Message]:
    """The frames of a simulated drive through the DBC, in time order (GPS_ALTITUDE before GPS_POSITION).

    NaN values are sent as SNA. Values outside a signal's DBC range raise :class:`InputError`.
    """
    import can

    db = _as_db(dbc)
    sm = {f: db.get_message_by_name(m) for f, (m, _s) in DEFAULT_CAN_SIGNALS.items()}
    events: list[tuple[int, int, int, str]] = []
    for i, t in enumerate(drive.t_ns.tolist()):
        events.append((t, 0, i, "susp"))
    for i, t in enumerate(drive.speed_t_ns.tolist()):
        events.append((t, 1, i, "speed"))
    for i, t in enumerate(drive.gps_t_ns.tolist()):
        events.append((t, 2, i, "alt"))
        events.append((t, 3, i, "pos"))
    events.sort()

    def val(x: float) -> float | str:
        return x if math.isfinite(x) else "SNA"

    counter = 0
    susp, spd, pos, alt = sm["acc_sprung"], sm["speed"], sm["latitude"], sm["altitude"]
    for t, _prio, i, kind in events:
        if kind == "susp":
            s = drive.suspension
            sig = {"AccSprung": val(float(s["acc_sprung"][i])),
                   "AccUnsprung": val(float(s["acc_unsprung"][i])),
                   "Deflection": val(float(s["deflection"][i])), "SuspCounter": counter}
            counter = (counter + 1) % 16
            mdef = susp
        elif kind == "speed":
            sig, mdef = {"VehicleSpeed": val(float(drive.speed[i]) * 3.6)}, spd
        elif kind == "alt":
            sig, mdef = {"Altitude": val(float(drive.gps["altitude"][i]))}, alt
        else:
            sig = {"Latitude": val(float(drive.gps["latitude"][i])),
                   "Longitude": val(float(drive.gps["longitude"][i]))}
            mdef = pos
        try:
            data = mdef.encode(sig, strict=True)
        except Exception as exc:  # noqa: BLE001 - bad input must not stop the stream
            raise InputError(f"drive sample {kind} {i} at t={t} ns does not fit frame {mdef.name}: {exc}") from None
        yield can.Message(timestamp=start_time_s + t / 1e9, arbitration_id=mdef.frame_id,
                          is_extended_id=mdef.is_extended_frame, data=data, channel=channel)


def write_can_log(drive: Drive, path: str | Path, dbc: Any = None, *, start_time_s: float = 0.0) -> int:
    """Write a simulated drive as a CAN log (format by extension: .asc .blf .log .trc .csv); returns the frame count."""
    import can

    p = Path(path)
    if p.suffix.lower() not in CAN_WRITE_EXTENSIONS:
        raise InputError(f"{p}: cannot write CAN logs of type {p.suffix!r}; use one of {CAN_WRITE_EXTENSIONS}")
    p.parent.mkdir(parents=True, exist_ok=True)
    # python-can's BLF writer truncates (t - start) to whole ns; half a ns more makes it round
    nudge = 0.5e-9 if p.suffix.lower() == ".blf" else 0.0
    n = 0
    with can.Logger(str(p)) as writer:  # type: ignore[attr-defined]
        for msg in drive_frames(drive, dbc, start_time_s=start_time_s):
            msg.timestamp += nudge
            writer.on_message_received(msg)
            n += 1
    return n
