"""The v1 input contract's field tables: channels, fields and their SI units, unit spellings, time range.

Every reader maps its source onto these (docs/inputs.md); nothing here reads a file.
"""

from __future__ import annotations

import logging
import math

from ..core.errors import ConfigError

__all__ = ["CHANNELS", "FIELDS", "G0", "RECORDING_EXTENSIONS", "T_MAX_NS", "T_MIN_NS", "UNITS", "InputError",
           "seconds_to_ns", "time_in_range", "unit_factor"]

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
