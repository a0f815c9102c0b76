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

Segments fixed to a road network
--------------------------------

A pass whose vehicle map-matched it to a road network (``roadstream/stages/segments.py`` with
``network``) carries ``way``, ``direction`` (+1/-1), ``chainage_start`` and ``chainage_end``
(the fixed bin on the way's linear reference, docs/network.md). It is keyed
``<way>:<+|->:<chainage_start, whole metres>``, e.g. ``ahornstrasse:+:300``: every pass of that
bin, from any vehicle, joins that map segment, with no spatial matching. Its line is the way's own
geometry: from the aggregator's ``network`` when it has one (a pass naming a way it does not
know, or a bin outside the way, is rejected, code ``network``), else the pass's start and end
(which the vehicle snapped onto the way). Network segments are not in the spatial hash, so
passes without a network reference keep the anchored behaviour below and never join them.
A network reference that is partly there or out of range is rejected (``network``).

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

One vehicle cannot dominate a map segment (robust fusion)
--------------------------------------------------------

The sums above are not taken over the passes directly but per vehicle, then across vehicles:

* a vehicle's passes over a segment within one ``vehicle_window_s`` (by the pass time ``t_ns``,
  default one day) count as ONE pass: their sums divided by their number (same mean, the weight
  of one pass, one class vote); a pass older than the vehicle's current window joins the current
  window (so an out-of-order replay is not a new window); a vehicle's windows add up, but to at
  most ``vehicle_max_windows`` pass-equivalents (its sums scaled down beyond), and its class vote
  is the mean over its windows (one vote per vehicle);
* across vehicles, with ``min_vehicles_trim`` (3) or more: a vehicle whose mean IRI is further than
  ``outlier_k`` x max(1.4826 MAD, ``outlier_floor_rel`` x median, ``sigma_floor``) from the median
  of the vehicles' means is left out of the segment's values (``MapCell.trimmed`` counts them;
  its passes stay stored and count in ``passes``). Consistent vehicles are never trimmed, so with
  one pass per vehicle the values are the inverse-variance rules above exactly.

So 300 passes of one vehicle id weigh as one pass (or ``vehicle_max_windows``), and a vehicle that
disagrees grossly with the others is outvoted. Many forged vehicle ids are the ACL's business
(mutual TLS, certificate common name = vehicle id); the caps below bound what they can do.

What is accepted (every rejection counted by code in ``Aggregator.rejected_by``)
------------------------------------------------------------------------------

Passes flagged ``low_speed``, ``gap`` or ``short`` (``valid: false``) or without IRI or
position are counted as rejected, never fused. So is every pass whose fields are out of
:class:`PassLimits`: a message that is not an object, a field of the wrong type (``malformed``),
IRI outside [0, ``max_iri``] m/km (``iri_range``), ``iri_sigma``, ``confidence`` (in [0, 1]),
``gq_n0``, ``samples``, ``start_distance``/``end_distance`` out of range, a latitude outside
[-90, 90] or a longitude outside [-180, 180] (``position_range``), a segment shorter than
``min_length_m`` or longer than ``max_length_m`` (``length``), a vehicle id that is not a string
of 1-``max_vehicle_id`` characters or not storable text (a lone surrogate, a control character:
``vehicle``), a time that is not int ns in [0, 2^63) (``time``), and a new map segment beyond
``max_new_cells_per_vehicle`` per vehicle or
``max_new_cells_total`` in all per ``new_cell_window_s`` (``new_cells_vehicle``,
``new_cells_total``; the window runs on ``now_ns``, the arrival clock the store passes, else on
``t_ns``). The reason names the stage, the field and the value. :func:`decode_segment` turns a
payload into a message, raising only :class:`SegmentError`.

A pass is identified by the vehicle and a digest of its message (:func:`pass_digest`): a pass
seen twice (a redelivery, a replayed recording of a drive that was already ingested live) is
fused once; ``t_ns`` (the segment's log time, or the arrival time on Zenoh, whose messages carry
none) dates it and picks its vehicle window.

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

import json
import math
import numbers
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from statistics import median
from typing import Any

from roadstream.analysis.iso8608 import CLASS_LETTERS

from .calibration import VehicleCalibration
from .geo import EARTH_RADIUS_M, angle_diff, geohash, haversine_m, heading_deg
from .passes import (
    _WAY_RE,
    PassLimits,
    RawPass,
    SegmentError,
    _finite,
    _is_map,
    _num_or_none,
    _number,
    _position,
    _Reject,
    _show,
    _show_flags,
    decode_segment,
    is_network_key,
    network_key,
    parse_segment_key,
    pass_digest,
)

_CONTROL_RE = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def _storable_text(s: str) -> bool:
    """Whether ``s`` encodes to UTF-8 (no lone surrogate, which JSON's ``\\ud800`` escape gives) and holds no
    control character: what SQLite's and PostgreSQL's text columns take (no NUL there), and a log prints."""
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return _CONTROL_RE.search(s) is None


__all__ = [
    "CLASS_LETTERS",
    "Aggregator",
    "FusionParams",
    "IngestResult",
    "MapCell",
    "PassLimits",
    "RawPass",
    "SegmentError",
    "VehicleContrib",
    "decode_segment",
    "geohash",
    "haversine_m",
    "heading_deg",
    "is_network_key",
    "network_key",
    "parse_segment_key",
    "pass_digest",
]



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
    # robust fusion: one vehicle cannot dominate a map segment (module docstring)
    vehicle_window_s: float = 86_400.0  # a vehicle's passes within one window count as one pass
    vehicle_max_windows: int = 10  # ... and its windows as at most this many passes
    outlier_k: float = 4.0  # a vehicle further from the median of the vehicles than k x the robust scale
    outlier_floor_rel: float = 0.1  # ... (at least this share of the median) is left out
    min_vehicles_trim: int = 3  # ... when the segment has at least this many vehicles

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
    trimmed: int = 0  # vehicles left out of the values (outliers)
    contribs: dict[str, VehicleContrib] = field(default_factory=dict, repr=False, compare=False)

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


# a vehicle's sums over a map segment: [sw, swx, swxx, sc, sclg, votes A..H]
_NS = 5 + len(CLASS_LETTERS)


class VehicleContrib:
    """One vehicle's passes over one map segment: the sums of its current window (``cur``, ``n`` passes,
    window index ``win``) and of its earlier windows, each divided by its pass count (``hist``, ``m``
    windows). Layout of both: sw, swx, swxx, sc, sclg, then the 8 class votes."""

    __slots__ = ("cur", "first_ns", "hist", "last_ns", "m", "n", "passes", "win")

    def __init__(self, win: int = 0, n: int = 0, m: int = 0, passes: int = 0, cur: list[float] | None = None,
                 hist: list[float] | None = None, first_ns: int = 0, last_ns: int = 0) -> None:
        self.win, self.n, self.m, self.passes = win, n, m, passes
        self.cur = cur if cur is not None else [0.0] * _NS
        self.hist = hist if hist is not None else [0.0] * _NS
        self.first_ns, self.last_ns = first_ns, last_ns

    def add(self, win: int, sums: list[float], t_ns: int) -> None:
        if self.n == 0:
            self.win, self.first_ns, self.last_ns = win, t_ns, t_ns
        elif win > self.win:  # a new window: the current one is closed as one pass-equivalent
            inv = 1.0 / self.n
            self.hist = [h + c * inv for h, c in zip(self.hist, self.cur, strict=True)]
            self.m += 1
            self.cur, self.n, self.win = [0.0] * _NS, 0, win
        self.cur = [c + x for c, x in zip(self.cur, sums, strict=True)]
        self.n += 1
        self.passes += 1
        self.first_ns = min(self.first_ns, t_ns)
        self.last_ns = max(self.last_ns, t_ns)

    def effective(self, max_windows: int) -> tuple[list[float], list[float]]:
        """(sw, swx, swxx, sc, sclg) scaled to at most ``max_windows`` pass-equivalents, and the mean vote."""
        inv = 1.0 / self.n if self.n else 0.0
        k = self.m + (1 if self.n else 0)
        tot = [h + c * inv for h, c in zip(self.hist, self.cur, strict=True)]
        scale = min(1.0, max_windows / k) if k else 0.0
        return [v * scale for v in tot[:5]], [v / k for v in tot[5:]] if k else [0.0] * len(CLASS_LETTERS)

    def to_row(self) -> tuple[Any, ...]:
        return (self.win, self.n, self.m, self.passes, json.dumps(self.cur), json.dumps(self.hist), self.first_ns,
                self.last_ns)

    @classmethod
    def from_row(cls, row: Iterable[Any]) -> VehicleContrib:
        win, n, m, passes, cur, hist, first_ns, last_ns = row
        return cls(int(win), int(n), int(m), int(passes), [float(v) for v in json.loads(cur)],
                   [float(v) for v in json.loads(hist)], int(first_ns), int(last_ns))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, VehicleContrib) and self.to_row() == other.to_row()

    def __repr__(self) -> str:
        return f"VehicleContrib(win={self.win}, n={self.n}, m={self.m}, passes={self.passes})"


@dataclass(frozen=True)
class IngestResult:
    """What one segment message did: ``status`` is fused, duplicate or rejected (``reason`` says why, naming
    the stage, the field and the value; ``code`` is the counter it went to in ``Aggregator.rejected_by``)."""

    status: str
    key: str | None = None
    created: bool = False
    reason: str = ""
    pass_row: tuple[Any, ...] | None = None  # (*RawPass, weight, factor): a row of the store's passes table
    code: str = ""


def _classify(gd_n0: float) -> str:
    from roadstream.analysis.iso8608 import classify

    return classify(gd_n0)


class Aggregator:
    """In-memory fused map: ``ingest(vehicle, log_time_ns, segment_message)``; ``cells`` by key.

    Pure and deterministic (no clock, no I/O): :class:`roadstream.fleet.store.MapStore`
    persists it, :mod:`roadstream.fleet.service` feeds it from Zenoh. ``ingest`` never raises
    for a message: a bad one is rejected, counted in ``counts["rejected"]`` and by code in
    ``rejected_by``.
    """

    def __init__(self, params: FusionParams | None = None, limits: PassLimits | None = None,
                 network: Any = None) -> None:
        self.network = network  # roadstream.fleet.network.RoadNetwork: the geometry of network segments
        self.params = params or FusionParams()
        self.limits = limits or PassLimits()
        self.cells: dict[str, MapCell] = {}
        self._grid: dict[tuple[int, int], list[str]] = {}
        self._seen: set[tuple[str, str]] = set()
        self.counts = {"fused": 0, "duplicate": 0, "rejected": 0, "created": 0}
        self.rejected_by: dict[str, int] = {}
        self.outliers = 0  # vehicles left out of their map segments' values now (sum of MapCell.trimmed)
        self.calibration: dict[str, VehicleCalibration] = {}  # vehicle -> its IRI factor and spread
        self._dlat = self.params.match_radius_m / (EARTH_RADIUS_M * math.pi / 180.0)
        self._new_by_vehicle: dict[str, list[int]] = {}  # vehicle -> [window, new cells in it]
        self._new_total = [0, 0]

    def clear_map(self) -> None:
        """Forget the map (segments, pass ids); counters of rejections and the new-cell windows stay."""
        self.cells.clear()
        self._grid.clear()
        self._seen.clear()
        self.outliers = 0

    # ---- spatial hash -------------------------------------------------------------------
    def _row_col(self, lat: float, lon: float, row: int | None = None) -> tuple[int, int]:
        r = math.floor(lat / self._dlat) if row is None else row
        row_lat = (r + 0.5) * self._dlat
        dlon = self._dlat / max(0.01, math.cos(math.radians(row_lat)))
        return r, math.floor(lon / dlon)

    def _index(self, cell: MapCell) -> None:
        if is_network_key(cell.key):  # fixed to a network: found by key, never by position
            return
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
                    if angle_diff(cell.heading, heading) > p.max_heading_deg:
                        continue
                    d = haversine_m(mid_lat, mid_lon, cell.mid_lat, cell.mid_lon)
                    if d <= p.match_radius_m and d < best_d:
                        best, best_d = cell, d
        return best

    def add_cell(self, cell: MapCell) -> None:
        """Insert a (restored) map segment (or replace the one with its key: same geometry)."""
        old = self.cells.get(cell.key)
        self.cells[cell.key] = cell
        if old is None:
            self._index(cell)
        self.outliers += cell.trimmed - (old.trimmed if old is not None else 0)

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

    def _reject(self, code: str, reason: str) -> IngestResult:
        self.counts["rejected"] += 1
        self.rejected_by[code] = self.rejected_by.get(code, 0) + 1
        return IngestResult("rejected", reason=reason, code=code)

    def check(self, vehicle: Any, t_ns: Any, msg: Any) -> tuple[float, float, float, float, float, float]:
        """Validate one pass; (lat0, lon0, lat1, lon1, iri, start_distance) or _Reject(code, reason)."""
        lim = self.limits
        if not _is_map(msg):
            raise _Reject("malformed", f"aggregator: segment message is a {type(msg).__name__}, expected an object")
        if not isinstance(vehicle, str) or not 0 < len(vehicle) <= lim.max_vehicle_id:
            raise _Reject("vehicle", f"aggregator: vehicle id {_show(vehicle)} is not a string of 1-"
                                     f"{lim.max_vehicle_id} characters")
        if not _storable_text(vehicle):
            raise _Reject("vehicle", f"aggregator: vehicle id {ascii(vehicle)[:80]} is not storable text "
                                     "(a lone UTF-16 surrogate or a control character)")
        if type(t_ns) is not int or not 0 <= t_ns < 1 << 63:
            raise _Reject("time", f"aggregator: time {_show(t_ns)} is not int ns in [0, 2^63)")
        valid, flags = msg.get("valid"), msg.get("flags")
        if valid is not None and not isinstance(valid, bool):
            raise _Reject("malformed", f"aggregator: field 'valid' = {_show(valid)} is not a boolean")
        if flags is not None and (not isinstance(flags, list) or not all(isinstance(f, str) for f in flags)):
            raise _Reject("malformed", f"aggregator: field 'flags' = {_show(flags)} is not a list of strings")
        if valid is False or flags:
            raise _Reject("flagged", _show_flags(flags))
        iri = msg.get("iri")
        if iri is None or (isinstance(iri, float) and math.isnan(iri)):
            raise _Reject("no_iri", "no iri")
        iri = _number(msg, "iri", 0.0, lim.max_iri, "iri_range", " m/km")
        lat0, lon0 = _position(msg, "start")
        lat1, lon1 = _position(msg, "end")
        length = haversine_m(lat0, lon0, lat1, lon1)
        if not lim.min_length_m <= length <= lim.max_length_m:
            raise _Reject("length", f"aggregator: segment length (start -> end) = {length:.4g} m is outside "
                                    f"[{lim.min_length_m:g}, {lim.max_length_m:g}] m")
        _number(msg, "iri_sigma", 0.0, lim.max_iri_sigma, "iri_sigma", " m/km")
        _number(msg, "confidence", 0.0, 1.0, "confidence")
        _number(msg, "gq_n0", 0.0, lim.max_gq_n0, "gq_n0", " m^3")
        sd = _number(msg, "start_distance", -lim.max_distance_m, lim.max_distance_m, "distance", " m")
        _number(msg, "end_distance", -lim.max_distance_m, lim.max_distance_m, "distance", " m")
        n = msg.get("samples")
        if n is not None and ((type(n) is not int and (isinstance(n, bool) or not isinstance(n, numbers.Integral)))
                              or not 0 <= n <= lim.max_samples):
            raise _Reject("samples", f"aggregator: field 'samples' = {_show(n)} is not an integer in "
                                     f"[0, {lim.max_samples}]")
        cls = msg.get("road_class")
        if cls is not None and not isinstance(cls, str):
            raise _Reject("malformed", f"aggregator: field 'road_class' = {_show(cls)} is not a string")
        return lat0, lon0, lat1, lon1, float(iri), float(sd or 0.0)  # type: ignore[arg-type]

    def network_ref(self, msg: Mapping[str, Any]) -> tuple[str, int, float, float] | None:
        """(way, direction, chainage_start, chainage_end) of a pass fixed to a network, None for one without;
        _Reject("network", reason) when the reference is partial or out of range."""
        names = ("way", "direction", "chainage_start", "chainage_end")
        present = [n for n in names if msg.get(n) is not None]
        if not present:
            return None
        if len(present) != len(names):
            missing = [n for n in names if n not in present]
            raise _Reject("network", f"aggregator: network reference without {', '.join(map(repr, missing))}")
        way, direc = msg["way"], msg["direction"]
        if not isinstance(way, str) or not _WAY_RE.fullmatch(way):
            raise _Reject("network", f"aggregator: field 'way' = {_show(way)} is not a way id "
                                     "(1-64 of A-Z a-z 0-9 _ . -)")
        if type(direc) is not int or direc not in (-1, 1):
            raise _Reject("network", f"aggregator: field 'direction' = {_show(direc)} is not 1 or -1")
        lim = self.limits
        c0 = _number(msg, "chainage_start", 0.0, lim.max_distance_m, "network", " m")
        c1 = _number(msg, "chainage_end", 0.0, lim.max_distance_m, "network", " m")
        assert c0 is not None and c1 is not None
        if not lim.min_length_m <= c1 - c0 <= lim.max_length_m:
            raise _Reject("network", f"aggregator: chainage_end - chainage_start = {c1 - c0:.4g} m is "
                                     f"outside [{lim.min_length_m:g}, {lim.max_length_m:g}] m")
        if self.network is not None:
            w = self.network.ways.get(way)
            if w is None:
                raise _Reject("network", f"aggregator: field 'way' = {_show(way)}: no such way in the "
                                         "network")
            if c1 > w.length + 1.0:
                raise _Reject("network", f"aggregator: field 'chainage_end' = {c1:g} m is beyond the end "
                                         f"of way {way!r} ({w.length:.1f} m)")
        return way, direc, c0, c1

    def _new_cell_allowed(self, vehicle: str, clock_ns: int) -> str:
        """'' if the vehicle may create a map segment now, else the rejection code (counts it when allowed)."""
        lim = self.limits
        win = clock_ns // max(1, int(lim.new_cell_window_s * 1e9))
        tot = self._new_total
        if tot[0] != win:
            tot[0], tot[1] = win, 0
        mine = self._new_by_vehicle.get(vehicle)
        if mine is None or mine[0] != win:
            if len(self._new_by_vehicle) >= 100_000:  # keep only the current window's (fake ids must not grow it)
                self._new_by_vehicle = {v: w for v, w in self._new_by_vehicle.items() if w[0] == win}
            mine = self._new_by_vehicle[vehicle] = [win, 0]
        if mine[1] >= lim.max_new_cells_per_vehicle:
            return "new_cells_vehicle"
        if tot[1] >= lim.max_new_cells_total:
            return "new_cells_total"
        mine[1] += 1
        tot[1] += 1
        return ""

    def ingest(self, vehicle: str, t_ns: int, msg: Mapping[str, Any], now_ns: int | None = None) -> IngestResult:
        """Fuse one ``roadstream.Segment`` message of ``vehicle`` published at ``t_ns``.

        ``now_ns``: the arrival clock, for the new-cell rate windows (default ``t_ns``). Never raises for a
        bad message: it is rejected (``status`` rejected, ``reason`` and ``code`` say why) and counted.
        """
        try:
            lat0, lon0, lat1, lon1, iri, sd = self.check(vehicle, t_ns, msg)
            ref = self.network_ref(msg)
            pid = (vehicle, pass_digest(msg))
        except _Reject as r:
            return self._reject(r.code, r.reason)
        except (TypeError, ValueError, RecursionError, OverflowError) as exc:  # e.g. a digest of odd content
            return self._reject("malformed", f"aggregator: segment message cannot be read: {type(exc).__name__}: "
                                             f"{str(exc)[:100]}")
        if pid in self._seen:
            self.counts["duplicate"] += 1
            return IngestResult("duplicate")
        key = None
        if ref is not None:
            key = network_key(ref[0], ref[1], ref[2])
            if self.network is not None:  # the way's own geometry, whatever the pass says
                (lat0, lon0), (lat1, lon1) = (self.network.point(ref[0], c) for c in
                                              ((ref[2], ref[3]) if ref[1] > 0 else (ref[3], ref[2])))
        heading = heading_deg(lat0, lon0, lat1, lon1)
        mid_lat, mid_lon = 0.5 * (lat0 + lat1), 0.5 * (lon0 + lon1)
        cell = self.match(mid_lat, mid_lon, heading) if key is None else self.cells.get(key)
        created = cell is None
        if cell is None:
            code = self._new_cell_allowed(vehicle, t_ns if now_ns is None else int(now_ns))
            if code:
                lim = self.limits
                n = lim.max_new_cells_per_vehicle if code == "new_cells_vehicle" else lim.max_new_cells_total
                return self._reject(code, f"aggregator: vehicle {_show(vehicle)}: new map segment refused: "
                                          f"{n} new segments in {lim.new_cell_window_s:g} s "
                                          f"({'this vehicle' if code == 'new_cells_vehicle' else 'all vehicles'})")
            if key is None:
                gh = geohash(mid_lat, mid_lon, self.params.geohash_precision)
                key = f"{gh}-{int(round(heading)) % 360:03d}"
            length = ref[3] - ref[2] if ref is not None else haversine_m(lat0, lon0, lat1, lon1)
            cell = MapCell(key, float(lat0), float(lon0), float(lat1), float(lon1), heading, length,
                           first_ns=int(t_ns), last_ns=int(t_ns))
            self.add_cell(cell)
            self.counts["created"] += 1
        self._seen.add(pid)
        letter = msg.get("road_class")
        letter = letter if isinstance(letter, str) and len(letter) == 1 and letter in CLASS_LETTERS else "?"
        raw = RawPass(vehicle, pid[1], int(t_ns), round(sd, 3), cell.key, iri,
                      _num_or_none(msg.get("iri_sigma")), letter, _num_or_none(msg.get("confidence")),
                      _num_or_none(msg.get("gq_n0")))
        w, factor = self._add(cell, raw)
        self._refuse(cell)
        self.counts["fused"] += 1
        return IngestResult("fused", cell.key, created, pass_row=(*raw, w, factor))

    def _add(self, cell: MapCell, raw: RawPass) -> tuple[float, float]:
        """Add one pass to its vehicle's sums over the map segment, calibrated; returns (weight, factor applied)."""
        p = self.params
        cal = self.calibration.get(raw.vehicle)
        s = cal.factor if cal is not None else 1.0
        x = s * raw.iri
        sigma = s * raw.iri_sigma if raw.iri_sigma is not None else None
        if cal is not None and math.isfinite(cal.spread) and sigma is not None:  # its error against the survey
            sigma = math.hypot(sigma, cal.spread * x)
        w = self.weight(x, sigma)
        sums = [0.0] * _NS
        sums[0], sums[1], sums[2] = w, w * x, w * x * x
        gq = raw.gq_n0 * s * s if raw.gq_n0 is not None and raw.gq_n0 > 0 else None
        letter = raw.road_class
        if s != 1.0 and gq is not None:  # the class follows the calibrated amplitude
            letter = _classify(gq)
        k = CLASS_LETTERS.find(letter) if letter != "?" else -1
        if k >= 0:
            sums[5 + k] = self.vote(raw.confidence)
        if gq is not None:
            c = min(max(raw.confidence if raw.confidence is not None else p.default_confidence,
                        p.min_confidence), p.max_confidence)
            sums[3], sums[4] = c, c * math.log(gq)
        vc = cell.contribs.get(raw.vehicle)
        if vc is None:
            vc = cell.contribs[raw.vehicle] = VehicleContrib()
        win = raw.t_ns // max(1, int(p.vehicle_window_s * 1e9))
        vc.add(win, sums, raw.t_ns)
        cell.vehicles.add(raw.vehicle)
        return w, s

    def _refuse(self, cell: MapCell) -> None:
        """The map segment's values from its vehicles' sums: per-vehicle caps, outlier vehicles left out."""
        p = self.params
        eff = [(v, *cell.contribs[v].effective(p.vehicle_max_windows)) for v in sorted(cell.contribs)]
        eff = [e for e in eff if e[1][0] > 0]
        keep = eff
        if len(eff) >= p.min_vehicles_trim:
            means = [e[1][1] / e[1][0] for e in eff]
            med = median(means)
            mad = median(abs(m - med) for m in means)
            scale = max(1.4826 * mad, p.outlier_floor_rel * abs(med), p.sigma_floor)
            keep = [e for e, m in zip(eff, means, strict=True) if abs(m - med) <= p.outlier_k * scale]
        sw = swx = swxx = sc = sclg = 0.0
        votes = [0.0] * len(CLASS_LETTERS)
        for _, sums, vv in keep:
            sw += sums[0]
            swx += sums[1]
            swxx += sums[2]
            sc += sums[3]
            sclg += sums[4]
            votes = [a + b for a, b in zip(votes, vv, strict=True)]
        cell.sw, cell.swx, cell.swxx, cell.sc, cell.sclg, cell.votes = sw, swx, swxx, sc, sclg, votes
        cs = cell.contribs.values()
        cell.passes = sum(c.passes for c in cs)
        if cell.passes:
            cell.first_ns = min(c.first_ns for c in cs if c.passes)
            cell.last_ns = max(c.last_ns for c in cs if c.passes)
        trimmed = len(eff) - len(keep)
        self.outliers += trimmed - cell.trimmed
        cell.trimmed = trimmed

    def rebuild(self, passes: Iterable[RawPass]) -> list[tuple[float, float]]:
        """Recompute every map segment's sums from its raw passes with the current calibration.

        The segments (keys, geometry) stay; a segment without passes keeps zero sums. Returns
        the (weight, factor) of each pass, in order.
        """
        for cell in self.cells.values():
            cell.passes, cell.sw, cell.swx, cell.swxx, cell.sc, cell.sclg = 0, 0.0, 0.0, 0.0, 0.0, 0.0
            cell.votes = [0.0] * len(CLASS_LETTERS)
            cell.vehicles = set()
            cell.contribs = {}
        out = [self._add(self.cells[raw.key], raw) for raw in passes]
        for cell in self.cells.values():
            self._refuse(cell)
        return out

    def ingest_many(self, items: Iterable[Any], now_ns: int | None = None) -> list[IngestResult]:
        """``ingest`` each ``(vehicle, t_ns, message)``; an item of another shape is rejected (malformed)."""
        out = []
        for item in items:
            try:
                v, t, m = item
            except (TypeError, ValueError):
                out.append(self._reject("malformed", f"aggregator: item {_show(item)} is not (vehicle, t_ns, "
                                                     "message)"))
                continue
            out.append(self.ingest(v, t, m, now_ns))
        return out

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
        """Counts: cells, fused, duplicate, rejected, created, rejected_by (code -> count), outliers."""
        return {"cells": len(self.cells), **self.counts, "rejected_by": dict(sorted(self.rejected_by.items())),
                "outliers": self.outliers}
