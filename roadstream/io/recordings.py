"""Open a recording by its format: one dispatch table, extensible through the ``roadstream.readers`` entry points."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from .checks import CheckConfig
from .fields import RECORDING_EXTENSIONS, InputError
from .streams import SensorReader, SensorStreams

if TYPE_CHECKING:
    from .csv_io import CsvMapping
    from .mcap_source import McapMapping

__all__ = ["READERS", "READER_ENTRY_POINT_GROUP", "default_dbc_path", "open_recording", "read_recording"]

log = logging.getLogger("roadstream.io")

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


def _open_mcap(p: Path, dbc: Any, mapping: Any, checks: CheckConfig | None, chunk_size: int,
               side_topics: tuple[str, ...]) -> SensorReader:
    from .mcap_source import McapMapping, McapSource

    if mapping is not None and not isinstance(mapping, (McapMapping, Mapping)):
        raise InputError(f"{p}: an MCAP file takes a McapMapping or a dict, got {type(mapping).__name__}")
    mm = McapMapping.from_dict(mapping) if isinstance(mapping, Mapping) else mapping
    return McapSource(p, mm, checks=checks, chunk_size=chunk_size, side_topics=side_topics)


def _open_can(p: Path, dbc: Any, mapping: Any, checks: CheckConfig | None, chunk_size: int,
              side_topics: tuple[str, ...]) -> SensorReader:
    from .can_io import CanLogReader, CanMapping

    if mapping is not None and not isinstance(mapping, (CanMapping, Mapping)):
        raise InputError(f"{p}: a CAN log takes a CanMapping or a dict, got {type(mapping).__name__}")
    can_map = CanMapping.from_dict(mapping) if isinstance(mapping, Mapping) else mapping
    return CanLogReader(p, dbc if dbc is not None else default_dbc_path(), mapping=can_map, checks=checks,
                        chunk_size=chunk_size)


def _open_csv(p: Path, dbc: Any, mapping: Any, checks: CheckConfig | None, chunk_size: int,
              side_topics: tuple[str, ...]) -> SensorReader:
    from .csv_io import CsvMapping, CsvSource

    if mapping is not None and not isinstance(mapping, (CsvMapping, Mapping)):
        raise InputError(f"{p}: a CSV file takes a CsvMapping or a dict, got {type(mapping).__name__}")
    cm = CsvMapping.from_dict(mapping) if isinstance(mapping, Mapping) else mapping
    return CsvSource(p, cm, checks=checks, chunk_size=chunk_size)


Opener = Callable[[Path, Any, Any, "CheckConfig | None", int, tuple[str, ...]], SensorReader]

#: format -> (does this path hold it?, open it); tried in order, the first match opens the file
READERS: dict[str, tuple[Callable[[Path], bool], Opener]] = {
    "mcap": (lambda p: p.suffix.lower() == ".mcap", _open_mcap),
    "can": (lambda p: p.suffix.lower() in (".asc", ".blf", ".log", ".trc")
            or (p.suffix.lower() == ".csv" and _is_can_csv(p)), _open_can),
    "csv": (lambda p: p.suffix.lower() == ".csv", _open_csv),
}

READER_ENTRY_POINT_GROUP = "roadstream.readers"
"""Third-party formats: an entry point whose object has ``matches(path) -> bool`` and
``open(path, dbc, mapping, checks, chunk_size, side_topics) -> SensorReader``; tried after the built-ins."""


def _plugin_readers() -> list[tuple[str, Callable[[Path], bool], Opener]]:
    from importlib.metadata import entry_points

    found = []
    for ep in entry_points(group=READER_ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
            found.append((ep.name, obj.matches, obj.open))
        except Exception as exc:  # noqa: BLE001 - a broken third-party reader must not stop the built-ins
            log.warning("reader entry point %r (%s) failed to load: %s: %s", ep.name, ep.value,
                        type(exc).__name__, exc)
    return found


def open_recording(path: str | Path, *, dbc: str | Path | None = None,
                   mapping: McapMapping | CsvMapping | Mapping[str, Any] | None = None,
                   checks: CheckConfig | None = None, chunk_size: int = 10_000,
                   side_topics: tuple[str, ...] = ()) -> SensorReader:
    """A reader for ``path``, chosen by :data:`READERS` (then the ``roadstream.readers`` entry points).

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
    for _name, matches, opener in [(n, m, o) for n, (m, o) in READERS.items()] + _plugin_readers():
        if matches(p):
            return opener(p, dbc, mapping, checks, chunk_size, side_topics)
    raise InputError(f"{p}: unknown recording format {p.suffix.lower()!r}; supported: "
                     f"{', '.join(RECORDING_EXTENSIONS)}")


def read_recording(path: str | Path, *, dbc: str | Path | None = None,
                   mapping: McapMapping | CsvMapping | Mapping[str, Any] | None = None,
                   checks: CheckConfig | None = None, chunk_size: int = 10_000) -> SensorStreams:
    """``open_recording(...).read()``: the whole recording at once."""
    return open_recording(path, dbc=dbc, mapping=mapping, checks=checks, chunk_size=chunk_size).read()
