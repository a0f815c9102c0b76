"""Fleet fusion: many vehicles' segment reports -> one map of stable road segments.

Spatial keys ("anchored segments")
----------------------------------

A map segment is created by the first valid pass that matches no existing one; its
geometry (start -> end, WGS84) and its key never change afterwards. A later pass joins
the map segment whose midpoint lies within ``match_radius_m`` (default 25 m, a quarter of
a 100 m segment) of the pass's midpoint and whose heading differs by at most
``max_heading_deg`` (default 45 deg, so the two directions of a road are separate
segments, as their wheel paths are). Candidates are found in O(1) through a spatial hash
of ``match_radius_m`` cells.

The key is ``<geohash-9 of the anchor midpoint>-<heading, 3 digits>``, e.g.
``u281z7j5k-060``: geohash precision 9 is a 4.8 m x 4.8 m cell, and two anchors that
close with the same heading would have matched, so keys are unique. A key is stable
across restarts (it is persisted with its geometry) and readable in any GIS.

Why not H3 cells: a hexagon of about the segment's size (H3 resolution 10, 66 m edge,
~130 m across) can hold the midpoints of two consecutive 100 m segments, and a finer one
splits one segment's passes over two cells at every boundary. Anchored segments are one
map cell per road segment and per direction.

Fusion per map segment (symbols)
--------------------------------

    f_v, r_v   the calibration factor of pass i's vehicle v (roadstream.fleet.calibration; 1 if none)
               and its spread, the relative error of v's passes over the reference segments
    x_i        f_v * the IRI of pass i (m/km);  s_i = hypot(f_v * its iri_sigma, r_v x_i),
               iri_sigma null -> default_rel_sigma * x_i
    s'_i       = max(s_i, sigma_floor, sigma_floor_rel * x_i)     (floor: unmodelled error)
    w_i        = 1 / s'_i^2                                       (inverse variance)
    iri        = sum w_i x_i / sum w_i                            (uncertainty-weighted mean)
    iri_sigma  = 1 / sqrt(sum w_i)                                (its standard error)
    spread     = sqrt(sum w_i x_i^2 / sum w_i - iri^2)            (weighted std of the passes)
    c_i        confidence of pass i's class k_i, clipped to [0.2, 0.99] (null -> 0.5)
    L_k        = sum_i [k_i = k] log(c_i (K-1) / (1 - c_i))      (confidence-weighted vote, K = 8)
    road_class = argmax_k L_k;  confidence = softmax(L)_class     (naive-Bayes combination)
    gq_n0      = exp(sum c_i log Gd_i / sum c_i)                 (confidence-weighted geometric mean)
    Gd_i, k_i  = f_v^2 * the pass's Gd(n0), and when f_v != 1 its class re-read from it (IRI and the
                 profile's amplitude scale together, so Gd(n0) scales with the square)

The passes are kept raw (as the vehicle reported them, :class:`RawPass`): a new calibration
re-fuses them all (:meth:`Aggregator.rebuild`), so calibrating never loses a pass.

Passes flagged ``low_speed``, ``gap`` or ``short`` (``valid: false``) or without IRI or
position are counted as rejected, never fused. A pass is identified by the vehicle and a
digest of its message (:func:`pass_digest`): a pass seen twice (a redelivery, a replayed
recording of a drive that was already ingested live) is fused once; ``t_ns`` (the
segment's log time, or the arrival time on Zenoh, whose messages carry none) only dates it.

>>> agg = Aggregator()
>>> seg = {"start": {"latitude": 48.0, "longitude": 11.0}, "end": {"latitude": 48.0009, "longitude": 11.0},
...        "iri": 2.0, "iri_sigma": 0.1, "road_class": "B", "confidence": 0.8, "gq_n0": 5e-5,
...        "start_distance": 0.0, "end_distance": 100.0, "valid": True, "flags": []}
>>> r1 = agg.ingest("car1", 1, seg)
>>> r2 = agg.ingest("car2", 2, {**seg, "iri": 3.0, "iri_sigma": 0.2})
>>> cell = agg.cells[r1.key]
>>> r1.key == r2.key, cell.passes, round(cell.iri, 3), cell.road_class
(True, 2, 2.2, 'B')
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from .calibration import VehicleCalibration

__all__ = [
    "CLASS_LETTERS",
    "Aggregator",
    "FusionParams",
    "IngestResult",
    "MapCell",
    "RawPass",
    "geohash",
    "haversine_m",
    "heading_deg",
    "parse_segment_key",
    "pass_digest",
]

CLASS_LETTERS = "ABCDEFGH"
EARTH_RADIUS_M = 6_371_008.8
_GH32 = "0123456789bcdefghjkmnpqrstuvwxyz"


def geohash(lat: float, lon: float, precision: int = 9) -> str:
    """The geohash of a point (precision 9: a 4.8 m x 4.8 m cell).

    >>> geohash(57.64911, 10.40744, 11)
    'u4pruydqqvj'
    """
    lat_lo, lat_hi, lon_lo, lon_hi = -90.0, 90.0, -180.0, 180.0
    out: list[str] = []
    bits, ch, even = 0, 0, True
    while len(out) < precision:
        if even:
            mid = (lon_lo + lon_hi) / 2
            if lon >= mid:
                ch, lon_lo = ch * 2 + 1, mid
            else:
                ch, lon_hi = ch * 2, mid
        else:
            mid = (lat_lo + lat_hi) / 2
            if lat >= mid:
                ch, lat_lo = ch * 2 + 1, mid
            else:
                ch, lat_hi = ch * 2, mid
        even = not even
        bits += 1
        if bits == 5:
            out.append(_GH32[ch])
            bits, ch = 0, 0
    return "".join(out)


def haversine_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance in metres."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a)))


def heading_deg(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Initial bearing from point 1 to point 2, degrees clockwise from north in [0, 360)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dl = math.radians(lon2 - lon1)
    y = math.sin(dl) * math.cos(p2)
    x = math.cos(p1) * math.sin(p2) - math.sin(p1) * math.cos(p2) * math.cos(dl)
    return math.degrees(math.atan2(y, x)) % 360.0


def pass_digest(msg: Mapping[str, Any]) -> str:
    """A stable digest of a segment message (canonical JSON, SHA-1, 16 hex digits)."""
    text = json.dumps(msg, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _angle_diff(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def parse_segment_key(key: str) -> tuple[str, int]:
    """``'u281z7j5k-060'`` -> (geohash, heading); raises ValueError on another shape."""
    gh, sep, hd = key.rpartition("-")
    if not sep or not gh or not hd.isdigit() or any(c not in _GH32 for c in gh):
        raise ValueError(f"map key {key!r}: expected '<geohash>-<heading 000-359>'")
    return gh, int(hd)


@dataclass(frozen=True)
class FusionParams:
    """How passes are matched and fused (see the module docstring for the symbols)."""

    match_radius_m: float = 25.0
    max_heading_deg: float = 45.0
    sigma_floor: float = 0.02  # m/km
    sigma_floor_rel: float = 0.01  # of the pass's IRI
    default_rel_sigma: float = 0.15  # a pass without iri_sigma
    min_confidence: float = 0.2
    max_confidence: float = 0.99
    default_confidence: float = 0.5
    geohash_precision: int = 9

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class MapCell:
    """One map segment and its running fusion sums (everything the fused values derive from)."""

    key: str
    start_lat: float
    start_lon: float
    end_lat: float
    end_lon: float
    heading: float
    length_m: float
    passes: int = 0
    sw: float = 0.0  # sum w_i
    swx: float = 0.0  # sum w_i x_i
    swxx: float = 0.0  # sum w_i x_i^2
    votes: list[float] = field(default_factory=lambda: [0.0] * len(CLASS_LETTERS))
    sc: float = 0.0  # sum c_i (for gq_n0)
    sclg: float = 0.0  # sum c_i log Gd_i
    first_ns: int = 0
    last_ns: int = 0
    vehicles: set[str] = field(default_factory=set)

    @property
    def mid_lat(self) -> float:
        return 0.5 * (self.start_lat + self.end_lat)

    @property
    def mid_lon(self) -> float:
        return 0.5 * (self.start_lon + self.end_lon)

    @property
    def iri(self) -> float:
        return self.swx / self.sw if self.sw > 0 else math.nan

    @property
    def iri_sigma(self) -> float:
        return 1.0 / math.sqrt(self.sw) if self.sw > 0 else math.nan

    @property
    def spread(self) -> float:
        if self.sw <= 0:
            return math.nan
        m = self.swx / self.sw
        return math.sqrt(max(0.0, self.swxx / self.sw - m * m))

    def class_posterior(self) -> list[float]:
        top = max(self.votes)
        ex = [math.exp(v - top) for v in self.votes]
        s = sum(ex)
        return [e / s for e in ex]

    @property
    def class_index(self) -> int:
        if not any(self.votes):
            return -1
        return max(range(len(self.votes)), key=lambda k: self.votes[k])

    @property
    def road_class(self) -> str:
        k = self.class_index
        return CLASS_LETTERS[k] if k >= 0 else "?"

    @property
    def confidence(self) -> float:
        k = self.class_index
        return self.class_posterior()[k] if k >= 0 else math.nan

    @property
    def gq_n0(self) -> float:
        return math.exp(self.sclg / self.sc) if self.sc > 0 else math.nan

    def to_message(self) -> dict[str, Any]:
        """The ``roadstream.MapCell`` JSON message (NaN -> null)."""
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "key": self.key, "iri": num(self.iri), "iri_sigma": num(self.iri_sigma), "spread": num(self.spread),
            "road_class": self.road_class, "confidence": num(self.confidence), "gq_n0": num(self.gq_n0),
            "passes": self.passes, "vehicles": len(self.vehicles),
            "first_update_ns": self.first_ns, "last_update_ns": self.last_ns,
            "start": {"latitude": self.start_lat, "longitude": self.start_lon},
            "end": {"latitude": self.end_lat, "longitude": self.end_lon},
            "heading_deg": round(self.heading, 1), "length_m": round(self.length_m, 2),
        }


@dataclass(frozen=True)
class IngestResult:
    """What one segment message did: ``status`` is fused, duplicate or rejected (``reason`` says why)."""

    status: str
    key: str | None = None
    created: bool = False
    reason: str = ""
    pass_row: tuple[Any, ...] | None = None  # (*RawPass, weight, factor): a row of the store's passes table


class RawPass(NamedTuple):
    """One fused pass as the vehicle reported it (before calibration): what a rebuild starts from."""

    vehicle: str
    digest: str
    t_ns: int
    start_distance: float
    key: str
    iri: float
    iri_sigma: float | None
    road_class: str  # letter or "?"
    confidence: float | None
    gq_n0: float | None


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num_or_none(v: Any) -> float | None:
    return float(v) if _finite(v) else None


def _classify(gd_n0: float) -> str:
    from roadstream.analysis.iso8608 import classify

    return classify(gd_n0)


class Aggregator:
    """In-memory fused map: ``ingest(vehicle, log_time_ns, segment_message)``; ``cells`` by key.

    Pure and deterministic (no clock, no I/O): :class:`roadstream.fleet.store.MapStore`
    persists it, :mod:`roadstream.fleet.service` feeds it from Zenoh.
    """

    def __init__(self, params: FusionParams | None = None) -> None:
        self.params = params or FusionParams()
        self.cells: dict[str, MapCell] = {}
        self._grid: dict[tuple[int, int], list[str]] = {}
        self._seen: set[tuple[str, str]] = set()
        self.counts = {"fused": 0, "duplicate": 0, "rejected": 0, "created": 0}
        self.calibration: dict[str, VehicleCalibration] = {}  # vehicle -> its IRI factor and spread
        self._dlat = self.params.match_radius_m / (EARTH_RADIUS_M * math.pi / 180.0)

    # ---- spatial hash -------------------------------------------------------------------
    def _row_col(self, lat: float, lon: float, row: int | None = None) -> tuple[int, int]:
        r = math.floor(lat / self._dlat) if row is None else row
        row_lat = (r + 0.5) * self._dlat
        dlon = self._dlat / max(0.01, math.cos(math.radians(row_lat)))
        return r, math.floor(lon / dlon)

    def _index(self, cell: MapCell) -> None:
        self._grid.setdefault(self._row_col(cell.mid_lat, cell.mid_lon), []).append(cell.key)

    def match(self, mid_lat: float, mid_lon: float, heading: float) -> MapCell | None:
        """The nearest map segment within the match radius and heading tolerance, else None."""
        p = self.params
        r0, _ = self._row_col(mid_lat, mid_lon)
        best, best_d = None, math.inf
        for r in (r0 - 1, r0, r0 + 1):
            _, c0 = self._row_col(mid_lat, mid_lon, r)
            for c in (c0 - 1, c0, c0 + 1):
                for key in self._grid.get((r, c), ()):
                    cell = self.cells[key]
                    if _angle_diff(cell.heading, heading) > p.max_heading_deg:
                        continue
                    d = haversine_m(mid_lat, mid_lon, cell.mid_lat, cell.mid_lon)
                    if d <= p.match_radius_m and d < best_d:
                        best, best_d = cell, d
        return best

    def add_cell(self, cell: MapCell) -> None:
        """Insert a (restored) map segment."""
        self.cells[cell.key] = cell
        self._index(cell)

    def mark_seen(self, vehicle: str, digest: str) -> None:
        self._seen.add((vehicle, digest))

    # ---- fusion -------------------------------------------------------------------------
    def weight(self, iri: float, iri_sigma: Any) -> float:
        p = self.params
        s = float(iri_sigma) if _finite(iri_sigma) and iri_sigma > 0 else p.default_rel_sigma * iri
        s = max(s, p.sigma_floor, p.sigma_floor_rel * iri)
        return 1.0 / (s * s)

    def vote(self, confidence: Any) -> float:
        p = self.params
        c = float(confidence) if _finite(confidence) else p.default_confidence
        c = min(max(c, p.min_confidence), p.max_confidence)
        return math.log(c * (len(CLASS_LETTERS) - 1) / (1.0 - c))

    def ingest(self, vehicle: str, t_ns: int, msg: Mapping[str, Any]) -> IngestResult:
        """Fuse one ``roadstream.Segment`` message of ``vehicle`` published at ``t_ns``."""
        start: Mapping[str, Any] = msg.get("start") or {}
        end: Mapping[str, Any] = msg.get("end") or {}
        lat0: Any = start.get("latitude")
        lon0: Any = start.get("longitude")
        lat1: Any = end.get("latitude")
        lon1: Any = end.get("longitude")
        iri: Any = msg.get("iri")
        reason = ""
        if msg.get("valid") is False or msg.get("flags"):
            reason = "flagged " + ",".join(msg.get("flags") or ["invalid"])
        elif not _finite(iri) or iri < 0:
            reason = "no iri"
        elif not all(_finite(v) for v in (lat0, lon0, lat1, lon1)):
            reason = "no position"
        if reason:
            self.counts["rejected"] += 1
            return IngestResult("rejected", reason=reason)
        sd = float(msg.get("start_distance") or 0.0)
        pid = (vehicle, pass_digest(msg))
        if pid in self._seen:
            self.counts["duplicate"] += 1
            return IngestResult("duplicate")
        heading = heading_deg(lat0, lon0, lat1, lon1)
        mid_lat, mid_lon = 0.5 * (lat0 + lat1), 0.5 * (lon0 + lon1)
        cell = self.match(mid_lat, mid_lon, heading)
        created = cell is None
        if cell is None:
            key = f"{geohash(mid_lat, mid_lon, self.params.geohash_precision)}-{int(round(heading)) % 360:03d}"
            cell = MapCell(key, float(lat0), float(lon0), float(lat1), float(lon1), heading,
                           haversine_m(lat0, lon0, lat1, lon1), first_ns=int(t_ns), last_ns=int(t_ns))
            self.add_cell(cell)
            self.counts["created"] += 1
        self._seen.add(pid)
        letter = msg.get("road_class")
        letter = letter if isinstance(letter, str) and len(letter) == 1 and letter in CLASS_LETTERS else "?"
        raw = RawPass(vehicle, pid[1], int(t_ns), round(sd, 3), cell.key, float(iri),
                      _num_or_none(msg.get("iri_sigma")), letter, _num_or_none(msg.get("confidence")),
                      _num_or_none(msg.get("gq_n0")))
        w, factor = self._fuse(cell, raw)
        self.counts["fused"] += 1
        return IngestResult("fused", cell.key, created, pass_row=(*raw, w, factor))

    def _fuse(self, cell: MapCell, raw: RawPass) -> tuple[float, float]:
        """Add one pass to its map segment's sums, calibrated; returns (weight, factor applied)."""
        p = self.params
        cal = self.calibration.get(raw.vehicle)
        s = cal.factor if cal is not None else 1.0
        x = s * raw.iri
        sigma = s * raw.iri_sigma if raw.iri_sigma is not None else None
        if cal is not None and math.isfinite(cal.spread) and sigma is not None:  # its error against the survey
            sigma = math.hypot(sigma, cal.spread * x)
        w = self.weight(x, sigma)
        cell.passes += 1
        cell.sw += w
        cell.swx += w * x
        cell.swxx += w * x * x
        gq = raw.gq_n0 * s * s if raw.gq_n0 is not None and raw.gq_n0 > 0 else None
        letter = raw.road_class
        if s != 1.0 and gq is not None:  # the class follows the calibrated amplitude
            letter = _classify(gq)
        k = CLASS_LETTERS.find(letter) if letter != "?" else -1
        if k >= 0:
            cell.votes[k] += self.vote(raw.confidence)
        if gq is not None:
            c = min(max(raw.confidence if raw.confidence is not None else p.default_confidence,
                        p.min_confidence), p.max_confidence)
            cell.sc += c
            cell.sclg += c * math.log(gq)
        cell.first_ns = min(cell.first_ns, raw.t_ns) if cell.passes > 1 else raw.t_ns
        cell.last_ns = max(cell.last_ns, raw.t_ns)
        cell.vehicles.add(raw.vehicle)
        return w, s

    def rebuild(self, passes: Iterable[RawPass]) -> list[tuple[float, float]]:
        """Recompute every map segment's sums from its raw passes with the current calibration.

        The segments (keys, geometry) stay; a segment without passes keeps zero sums. Returns
        the (weight, factor) of each pass, in order.
        """
        for cell in self.cells.values():
            cell.passes, cell.sw, cell.swx, cell.swxx, cell.sc, cell.sclg = 0, 0.0, 0.0, 0.0, 0.0, 0.0
            cell.votes = [0.0] * len(CLASS_LETTERS)
            cell.vehicles = set()
        return [self._fuse(self.cells[raw.key], raw) for raw in passes]

    def ingest_many(self, items: Iterable[tuple[str, int, Mapping[str, Any]]]) -> list[IngestResult]:
        return [self.ingest(v, t, m) for v, t, m in items]

    # ---- queries ------------------------------------------------------------------------
    def in_bbox(self, min_lon: float, min_lat: float, max_lon: float, max_lat: float) -> list[MapCell]:
        """Map segments with any end inside the box (GeoJSON bbox order), sorted by key."""
        out = []
        for c in self.cells.values():
            for la, lo in ((c.start_lat, c.start_lon), (c.end_lat, c.end_lon)):
                if min_lat <= la <= max_lat and min_lon <= lo <= max_lon:
                    out.append(c)
                    break
        return sorted(out, key=lambda c: c.key)

    def sorted_cells(self) -> list[MapCell]:
        return [self.cells[k] for k in sorted(self.cells)]

    def stats(self) -> dict[str, Any]:
        return {"cells": len(self.cells), **self.counts}
