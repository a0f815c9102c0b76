"""Read a road profile: a two-column text/CSV file of distance (m) and elevation (m).

Format: one sample per line, "distance elevation", separated by whitespace, a comma or a
semicolon. '#' starts a comment (whole line or trailing); blank lines are skipped; one
header row (a first data line whose fields are not numbers, e.g. "distance_m,elevation_m")
is allowed. Distance must increase strictly; every value must be finite; at least 2 rows.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

__all__ = ["ProfileError", "parse_profile", "read_profile"]

_SPLIT = re.compile(r"[,;\s]+")


class ProfileError(ValueError):
    """A profile file is malformed; the message names the file, the line and the value."""


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def parse_profile(text: str, source: str = "<string>") -> tuple[np.ndarray, np.ndarray]:
    """Parse profile text (see the module docstring); source names it in errors.

    >>> d, y = parse_profile("# x y\\ndistance,elevation\\n0, 0.001\\n0.25, 0.002\\n")
    >>> d.tolist(), y.tolist()
    ([0.0, 0.25], [0.001, 0.002])
    """
    distance: list[float] = []
    elevation: list[float] = []
    header_allowed = True
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f for f in _SPLIT.split(line) if f]
        values = [_number(f) for f in fields]
        if header_allowed and len(fields) == 2 and all(v is None for v in values):
            header_allowed = False
            continue
        header_allowed = False
        if len(fields) != 2:
            raise ProfileError(
                f"{source}:{lineno}: expected 2 columns (distance, elevation), got {len(fields)}: {raw.strip()!r}"
            )
        for name, field, value in zip(("distance", "elevation"), fields, values, strict=True):
            if value is None:
                raise ProfileError(f"{source}:{lineno}: {name} {field!r} is not a number")
            if not math.isfinite(value):
                raise ProfileError(f"{source}:{lineno}: {name} {field!r} is not finite")
        d, y = values[0], values[1]
        assert d is not None and y is not None
        if distance and d <= distance[-1]:
            raise ProfileError(
                f"{source}:{lineno}: distance {fields[0]!r} does not increase (previous {distance[-1]!r})"
            )
        distance.append(d)
        elevation.append(y)
    if len(distance) < 2:
        raise ProfileError(f"{source}: a profile needs at least 2 rows of data, found {len(distance)}")
    return np.array(distance), np.array(elevation)


def read_profile(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read (distance, elevation) arrays in metres from a two-column profile file.

    Raises ProfileError naming the file, the line number and the bad value, or the file
    itself when it cannot be read.

    >>> d, y = read_profile("roadstream/data/real_profile_1.txt")
    >>> d[0], d[1] - d[0]
    (np.float64(478.0), np.float64(0.25))
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"{p}: cannot read profile: {exc}") from exc
    return parse_profile(text, source=str(p))
