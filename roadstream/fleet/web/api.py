"""What the web map's JSON endpoints answer, as plain functions of a map store (no HTTP here).

The HTTP plumbing is :mod:`roadstream.fleet.web.server`; these functions build the bodies, so
they are tested on their own and shared by the server and the SSE push:

* :func:`segment_details`: ``/segment/<key>``: one map segment's fused values (IRI and its
  uncertainty, class and confidence, passes, vehicles) and its history (the fused passes:
  time, vehicle, IRI as reported and as fused), from the store's public API only
  (``cell``, ``passes_of``), so another backend of :class:`~roadstream.fleet.store.MapStore`
  serves the same;
* :func:`changed_features`: the GeoJSON features of the segments a batch changed (``/events``);
* :func:`iri_bands` / :func:`page_config`: the legend and the page's settings (``/config.json``).
  The bands are :data:`roadstream.fleet.geojson.IRI_COLORS`, the one definition the GeoJSON
  ``style`` colours and the PNG map (:mod:`roadstream.fleet.mapplot`) use too;
* :func:`check_tiles`: a ``--tiles`` URL template, validated (the page works without one).

>>> [b["label"] for b in iri_bands()][:2]
['< 2 m/km', '2-4 m/km']
>>> check_tiles("https://tile.example.org/{z}/{x}/{y}.png")
'https://tile.example.org/{z}/{x}/{y}.png'
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from typing import Any, Protocol
from urllib.parse import urlsplit

from ..geojson import IRI_COLORS, NO_DATA_COLOR, cell_feature, iso_time

__all__ = [
    "KEY_RE",
    "MAX_HISTORY",
    "MapReader",
    "changed_features",
    "check_tiles",
    "iri_bands",
    "page_config",
    "segment_details",
    "tile_origin",
]

KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:\-]{0,127}$")
"""What a map segment key may look like in a URL (today ``<geohash-9>-<heading>``; loose for other keys)."""

MAX_HISTORY = 1000
"""At most this many passes (the newest) in a ``/segment/<key>`` history (``history_total`` counts all)."""

MAX_TILES_URL = 512


class MapReader(Protocol):
    """The part of a map store the web map reads (MapStore's public API)."""

    def cells(self) -> list[Any]: ...
    def cell(self, key: str) -> Any: ...
    def in_bbox(self, min_lon: float, min_lat: float, max_lon: float, max_lat: float) -> list[Any]: ...
    def passes_of(self, key: str) -> list[dict[str, Any]]: ...
    def stats(self) -> dict[str, Any]: ...


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def iri_bands() -> list[dict[str, Any]]:
    """The IRI colour bands (m/km) for a legend: ``[{lo, hi (None: open), color, label}, ...]``, + no data."""
    out: list[dict[str, Any]] = []
    lo = 0.0
    for upper, color in IRI_COLORS:
        if math.isfinite(upper):
            label = f"< {upper:g} m/km" if lo == 0 else f"{lo:g}-{upper:g} m/km"
        else:
            label = f">= {lo:g} m/km"
        out.append({"lo": lo, "hi": upper if math.isfinite(upper) else None, "color": color, "label": label})
        lo = upper
    out.append({"lo": None, "hi": None, "color": NO_DATA_COLOR, "label": "no IRI"})
    return out


def check_tiles(template: str | None) -> str | None:
    """A base-tile URL template (``http(s)://host/.../{z}/{x}/{y}.png``, ``{s}`` allowed) or None.

    Raises ValueError naming what is wrong: the page puts it into Leaflet and the CSP header.
    """
    if template is None or template == "":
        return None
    t = str(template)
    if len(t) > MAX_TILES_URL:
        raise ValueError(f"--tiles: URL template of {len(t)} characters (at most {MAX_TILES_URL})")
    parts = urlsplit(t.replace("{s}", "a"))
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ValueError(f"--tiles {t!r}: expected an http:// or https:// URL template")
    missing = [p for p in ("{z}", "{x}", "{y}") if p not in t]
    if missing:
        raise ValueError(
            f"--tiles {t!r}: the template lacks {', '.join(missing)} "
            "(e.g. https://tiles.example.org/{z}/{x}/{y}.png)"
        )
    if any(c in t for c in "\"'<>\\ \t\r\n`") or any(ord(c) < 32 or ord(c) == 127 for c in t):
        raise ValueError(f"--tiles {t!r}: quotes, spaces, backslashes and control characters are not allowed")
    return t


def tile_origin(template: str | None) -> str | None:
    """The origin the page loads tiles from, for the CSP ``img-src`` (``{s}``: a ``*`` subdomain wildcard)."""
    if not template:
        return None
    parts = urlsplit(template.replace("{s}", "a"))
    host = parts.netloc
    if "{s}" in template.split("//", 1)[1].split("/", 1)[0]:
        host = "*." + host.split(".", 1)[1] if "." in host else host
    return f"{parts.scheme}://{host}"


def page_config(
    *, tiles: str | None = None, attribution: str = "", title: str = "roadstream fleet map"
) -> dict[str, Any]:
    """``/config.json``: the legend's bands, the optional base tiles and the page title."""
    return {
        "title": title,
        "bands": iri_bands(),
        "tiles": tiles,
        "attribution": attribution[:300],
        "units": {"iri": "m/km", "length": "m"},
    }


def segment_details(store: MapReader, key: str, max_history: int = MAX_HISTORY) -> dict[str, Any] | None:
    """``/segment/<key>``: the fused values and the pass history of one map segment (None: no such segment).

    History rows, oldest first: ``t_ns``, ``time`` (ISO 8601 UTC), ``vehicle``, ``iri`` (as the vehicle
    reported it), ``factor`` (its calibration factor then), ``iri_fused`` (``factor * iri``, what the
    fusion used), ``iri_sigma``, ``road_class``, ``confidence``. Only the newest ``max_history``
    are listed (``history_total`` counts all); ``vehicle_ids`` are the vehicles of all passes.
    """
    cell = store.cell(key)
    if cell is None:
        return None
    msg = cell.to_message()
    passes = store.passes_of(key)
    history = []
    for p in passes[-max_history:] if max_history > 0 else []:
        iri, factor = _num(p.get("iri")), _num(p.get("factor"))
        t_ns = int(p.get("t_ns") or 0)
        history.append(
            {
                "t_ns": t_ns,
                "time": iso_time(t_ns) if t_ns >= 0 else None,
                "vehicle": str(p.get("vehicle")),
                "iri": iri,
                "factor": factor if factor is not None else 1.0,
                "iri_fused": iri * (factor if factor is not None else 1.0) if iri is not None else None,
                "iri_sigma": _num(p.get("iri_sigma")),
                "road_class": p.get("road_class"),
                "confidence": _num(p.get("confidence")),
            }
        )
    first, last = int(msg.get("first_update_ns") or 0), int(msg.get("last_update_ns") or 0)
    return {
        **msg,
        "first_pass": iso_time(first) if first > 0 else None,
        "last_pass": iso_time(last) if last > 0 else None,
        "vehicle_ids": sorted({str(p.get("vehicle")) for p in passes}),
        "history": history,
        "history_total": len(passes),
        "history_truncated": len(passes) > len(history),
        "feature": cell_feature(msg),
    }


def changed_features(store: MapReader, keys: Iterable[str]) -> list[dict[str, Any]]:
    """The GeoJSON features (as on ``/map.geojson``) of these map segments (keys not in the map: skipped)."""
    out = []
    for k in keys:
        c = store.cell(k)
        if c is not None:
            out.append(cell_feature(c.to_message()))
    return out
