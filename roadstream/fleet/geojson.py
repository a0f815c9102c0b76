"""GeoJSON export: one LineString Feature per road segment, coloured by IRI.

Every Feature has the properties ``iri`` (m/km), ``road_class`` (ISO 8608 letter),
``confidence`` (0-1), ``passes`` and ``time`` (ISO 8601 UTC of the last update), plus
``key``, ``iri_sigma``, ``spread``, ``gq_n0``, ``vehicles``, ``last_update_ns`` for map
segments, and ``style`` ({color, weight, opacity}: Leaflet path options, which
Foxglove's Map panel and most web maps apply to a Feature). Coordinates are
``[longitude, latitude]`` (RFC 7946). ``null`` marks a value that is not a number.

>>> fc = feature_collection([segment_feature({"start": {"latitude": 48.0, "longitude": 11.0},
...     "end": {"latitude": 48.001, "longitude": 11.0}, "iri": 3.1, "road_class": "B", "confidence": 0.9}, 0)])
>>> fc["features"][0]["geometry"]["coordinates"], fc["features"][0]["properties"]["passes"]
([[11.0, 48.0], [11.0, 48.001]], 1)
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "IRI_COLORS",
    "cell_feature",
    "feature_collection",
    "iri_color",
    "iso_time",
    "segment_feature",
    "write_geojson",
]

IRI_COLORS: tuple[tuple[float, str], ...] = (
    (2.0, "#1a9850"),   # < 2 m/km: very good
    (4.0, "#91cf60"),   # 2-4: good
    (6.0, "#fee08b"),   # 4-6: fair
    (10.0, "#fc8d59"),  # 6-10: poor
    (math.inf, "#d73027"),  # >= 10: very poor
)
"""Upper IRI bound (m/km) -> colour; the bands are the usual paved-road condition bands."""

NO_DATA_COLOR = "#999999"


def iri_color(iri: float | None) -> str:
    """The colour of an IRI value (grey when unknown).

    >>> iri_color(1.0), iri_color(12.0), iri_color(None)
    ('#1a9850', '#d73027', '#999999')
    """
    if iri is None or not math.isfinite(iri):
        return NO_DATA_COLOR
    for upper, color in IRI_COLORS:
        if iri < upper:
            return color
    return IRI_COLORS[-1][1]


def iso_time(t_ns: int) -> str:
    """Integer nanoseconds since the Unix epoch -> ISO 8601 UTC with milliseconds."""
    t = _dt.datetime.fromtimestamp(t_ns // 1_000_000_000, tz=_dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S") + f".{(t_ns % 1_000_000_000) // 1_000_000:03d}Z"


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def _line(start: Mapping[str, Any], end: Mapping[str, Any]) -> dict[str, Any]:
    return {"type": "LineString", "coordinates": [[start["longitude"], start["latitude"]],
                                                  [end["longitude"], end["latitude"]]]}


def _style(iri: float | None) -> dict[str, Any]:
    return {"color": iri_color(iri), "weight": 6, "opacity": 0.9}


def segment_feature(msg: Mapping[str, Any], t_ns: int, vehicle: str | None = None) -> dict[str, Any]:
    """A Feature for one vehicle's ``roadstream.Segment`` message (passes = 1)."""
    iri = _num(msg.get("iri"))
    props: dict[str, Any] = {
        "iri": iri, "road_class": msg.get("road_class", "?"), "confidence": _num(msg.get("confidence")),
        "passes": 1, "time": iso_time(int(t_ns)), "iri_sigma": _num(msg.get("iri_sigma")),
        "gq_n0": _num(msg.get("gq_n0")), "start_distance": msg.get("start_distance"),
        "end_distance": msg.get("end_distance"), "valid": msg.get("valid", True), "flags": list(msg.get("flags", [])),
        "style": _style(iri),
    }
    if vehicle is not None:
        props["vehicle"] = vehicle
    return {"type": "Feature", "geometry": _line(msg["start"], msg["end"]), "properties": props}


def cell_feature(cell: Mapping[str, Any]) -> dict[str, Any]:
    """A Feature for one fused map segment (a ``roadstream.MapCell`` message)."""
    iri = _num(cell.get("iri"))
    props = {
        "key": cell["key"], "iri": iri, "road_class": cell.get("road_class", "?"),
        "confidence": _num(cell.get("confidence")), "passes": int(cell.get("passes", 0)),
        "time": iso_time(int(cell.get("last_update_ns", 0))), "iri_sigma": _num(cell.get("iri_sigma")),
        "spread": _num(cell.get("spread")), "gq_n0": _num(cell.get("gq_n0")), "vehicles": cell.get("vehicles", 0),
        "last_update_ns": int(cell.get("last_update_ns", 0)), "style": _style(iri),
    }
    return {"type": "Feature", "id": cell["key"], "geometry": _line(cell["start"], cell["end"]), "properties": props}


def feature_collection(features: Iterable[Mapping[str, Any]], **foreign: Any) -> dict[str, Any]:
    """A FeatureCollection (with a ``bbox`` when it has features); ``foreign`` adds top-level members."""
    feats = list(features)
    fc: dict[str, Any] = {"type": "FeatureCollection", "features": feats}
    lons = [c[0] for f in feats for c in f["geometry"]["coordinates"]]
    lats = [c[1] for f in feats for c in f["geometry"]["coordinates"]]
    if feats:
        fc["bbox"] = [min(lons), min(lats), max(lons), max(lats)]
    fc.update(foreign)
    return fc


def write_geojson(path: str | Path, fc: Mapping[str, Any]) -> Path:
    """Write atomically (a temporary file renamed over ``path``), so a reader never sees half a map."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(fc, allow_nan=False, separators=(",", ":")), encoding="utf-8")
    os.replace(tmp, path)
    return path


FOXGLOVE_TOPIC = "/map/segments"
"""The MCAP topic of the ``foxglove.GeoJSON`` channel (Foxglove's Map panel lists it)."""


def foxglove_geojson(fc: Mapping[str, Any]) -> bytes:
    """A ``foxglove.GeoJSON`` JSON message: ``{"geojson": "<the FeatureCollection as a string>"}``."""
    return json.dumps({"geojson": json.dumps(fc, allow_nan=False, separators=(",", ":"))},
                      separators=(",", ":")).encode()


def write_foxglove_geojson(writer: Any, t_ns: int, features: Iterable[Mapping[str, Any]],
                           topic: str = FOXGLOVE_TOPIC) -> None:
    """Add one ``foxglove.GeoJSON`` message to an open :class:`~roadstream.io.mcap_io.McapJsonWriter`.

    Call it from any sink that holds a writer (e.g. roadstream/stages/mcap_sink.py after writing a
    ``/segments`` row) with the features the Map panel should show at ``t_ns``: Foxglove
    draws the latest message of a topic, so pass the whole drive (or a window), not one segment.
    """
    writer.write_encoded(topic, "foxglove.GeoJSON", int(t_ns), foxglove_geojson(feature_collection(features)))
