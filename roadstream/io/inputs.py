"""Decoded sensor input: one result type for every recording format, and a dispatcher (the public names).

The parts: :mod:`.fields` (the contract's field and unit tables), :mod:`.issues` (what was wrong),
:mod:`.checks` (plausibility flags), :mod:`.streams` (:class:`SensorStreams`, the row joiner, the
reader base), :mod:`.recordings` (``open_recording``: one dispatch table). The format readers
(can_io, csv_io, mcap_source) import the parts, never this module, so nothing here is circular.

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

from .checks import CheckConfig, StreamChecker
from .fields import (
    CHANNELS,
    FIELDS,
    RECORDING_EXTENSIONS,
    UNITS,
    InputError,
    seconds_to_ns,
    time_in_range,
    unit_factor,
)
from .issues import Issue, IssueKind, IssueLog, to_float
from .recordings import READERS, default_dbc_path, open_recording, read_recording
from .streams import RowJoiner, SensorReader, SensorStreams

__all__ = [
    "CHANNELS",
    "FIELDS",
    "READERS",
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
    "to_float",
    "unit_factor",
]
