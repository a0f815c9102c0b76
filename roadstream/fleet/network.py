"""A road network from a file, its linear reference and map-matching (docs/network.md).

Files
-----

* **GeoJSON** (``.geojson``, ``.json``): a FeatureCollection of LineString features, one per
  way: ``properties.id`` (or the feature's ``id``), ``name``, ``road_class`` (ISO 8608 letter,
  optional: the road the synthetic demo lays on the way) and ``highway`` (optional);
  coordinates ``[longitude, latitude]`` (RFC 7946; an altitude is ignored).
* **OSM XML** (``.osm``, ``.xml``): the ``<way>`` elements that carry a ``highway`` tag and their
  ``<node>`` elements; ``name`` from the ``name`` tag; the class from a ``road_class`` tag, else
  from ``smoothness`` (excellent A, good B, intermediate C, bad D, very_bad E, horrible F,
  very_horrible G, impassable H). Parsed with the standard library, offline; a document with a
  DOCTYPE or an entity declaration is refused (no entity expansion).

Every file is hostile: it is read up to :class:`NetworkLimits` (bytes, ways, points per way,
points in all, extent) and every error (:class:`NetworkError`) names the file, the feature (its
index and id) and the field with its value.

Linear reference
----------------

Positions are projected onto a local plane (equirectangular about the network's centre:
``x = R cos(lat0) (lon - lon0)``, ``y = R (lat - lat0)``, metres; < 0.1 % scale error over
the few tens of km a network may span). A way's **chainage** is the distance along its
polyline from its first point, in metres; ``direction`` +1 is driving towards increasing
chainage, -1 the other way. Ways that share a node (an OSM node id; in GeoJSON the same
coordinate to 1e-7 deg) meet at an **intersection**; a way's **junctions** are its two ends and
its intersections (their chainages).

Map-matching (:meth:`RoadNetwork.match_xy`): a position and a heading (degrees from north)
go to the way whose polyline is nearest within ``tolerance_m`` among those whose direction
(either way) is within ``max_heading_deg`` of the heading; cost = distance + 0.05 m/deg x
heading difference. Candidate edges come from a grid index of ``index_cell_m`` cells built
with the edges' boxes grown by ``max_tolerance_m``, so one lookup per point.

>>> net = parse_geojson({"type": "FeatureCollection", "features": [
...     {"type": "Feature", "properties": {"id": "a", "name": "A St", "road_class": "B"},
...      "geometry": {"type": "LineString", "coordinates": [[11.0, 48.0], [11.0, 48.0018]]}}]})
>>> w = net.ways["a"]
>>> round(w.length, 1), w.road_class
(200.2, 'B')
>>> m = net.match(48.0009, 11.00001, 180.0)
>>> m.way, round(m.chainage), m.direction
('a', 100, -1)
"""

from __future__ import annotations

import json
import math
import re
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "EARTH_RADIUS_M",
    "Leg",
    "Match",
    "NetworkError",
    "NetworkLimits",
    "RoadNetwork",
    "Way",
    "lane_profile",
    "lane_seed",
    "load_network",
    "parse_geojson",
    "parse_legs",
    "parse_osm",
]

EARTH_RADIUS_M = 6_371_008.8
CLASS_LETTERS = "ABCDEFGH"
WAY_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
SMOOTHNESS_CLASS = {"excellent": "A", "good": "B", "intermediate": "C", "bad": "D", "very_bad": "E",
                    "horrible": "F", "very_horrible": "G", "impassable": "H"}
HEADING_COST_M_PER_DEG = 0.05


class NetworkError(ValueError):
    """A network file or a reference into it is unusable; the message names the feature and the field."""


@dataclass(frozen=True)
class NetworkLimits:
    """What a network file may hold (every limit is checked before the work it bounds)."""

    max_bytes: int = 64 << 20
    max_ways: int = 100_000
    max_points_per_way: int = 20_000
    max_points: int = 2_000_000
    max_way_length_m: float = 200_000.0
    max_extent_m: float = 200_000.0  # every point within this of the network's centre (the local projection)
    max_name: int = 200  # characters of a way's name


@dataclass(frozen=True)
class Way:
    """One way: its id, name, road class, nodes and polyline (WGS84 and the local plane) with chainage."""

    id: str
    name: str
    road_class: str  # ISO 8608 letter, or "" when the file says none
    highway: str
    lat: np.ndarray
    lon: np.ndarray
    nodes: tuple[str, ...]  # one per point: the OSM node id, or the rounded coordinate
    x: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    y: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    chainage: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # m, cumulative, from 0
    junctions: tuple[float, ...] = ()  # chainages of its ends and intersections, sorted

    @property
    def length(self) -> float:
        return float(self.chainage[-1])


class Match(NamedTuple):
    """A matched position: way id, chainage (m), direction (+1/-1), offset (m), heading error."""

    way: str
    chainage: float
    direction: int
    distance_m: float
    heading_diff_deg: float


@dataclass(frozen=True)
class Leg:
    """Part of a route: way ``way`` driven from chainage ``start`` to ``end`` (end < start: backwards)."""

    way: str
    start: float
    end: float

    @property
    def direction(self) -> int:
        return 1 if self.end >= self.start else -1

    @property
    def length(self) -> float:
        return abs(self.end - self.start)


def _angle_diff(a: np.ndarray | float, b: np.ndarray | float) -> Any:
    d = np.abs(np.asarray(a) - np.asarray(b)) % 360.0
    return np.minimum(d, 360.0 - d)


class RoadNetwork:
    """Ways on a local plane with their chainage, intersections and a grid index for matching."""

    def __init__(self, ways: Iterable[Way], source: str = "<network>", max_tolerance_m: float = 30.0,
                 index_cell_m: float = 100.0, limits: NetworkLimits | None = None) -> None:
        lim = limits or NetworkLimits()
        raw = list(ways)
        if not raw:
            raise NetworkError(f"{source}: no ways (no LineString feature / no way with a highway tag)")
        lat_all = np.concatenate([w.lat for w in raw])
        lon_all = np.concatenate([w.lon for w in raw])
        self.source = source
        self.lat0 = 0.5 * (float(lat_all.min()) + float(lat_all.max()))
        self.lon0 = 0.5 * (float(lon_all.min()) + float(lon_all.max()))
        self._kx = EARTH_RADIUS_M * math.cos(math.radians(self.lat0)) * math.pi / 180.0
        self._ky = EARTH_RADIUS_M * math.pi / 180.0
        node_ways: dict[str, set[str]] = {}
        for w in raw:
            for n in set(w.nodes):
                node_ways.setdefault(n, set()).add(w.id)
        self.intersections: dict[str, tuple[str, ...]] = {n: tuple(sorted(ws)) for n, ws in node_ways.items()
                                                          if len(ws) >= 2}
        self.ways: dict[str, Way] = {}
        for w in raw:
            x, y = self.to_xy(w.lat, w.lon)
            if float(np.max(np.hypot(x, y))) > lim.max_extent_m:
                raise NetworkError(f"{source}: way {w.id!r}: a point is more than {lim.max_extent_m:g} m "
                                   f"from the network's centre ({self.lat0:.5f}, {self.lon0:.5f})")
            s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
            if s[-1] > lim.max_way_length_m:
                raise NetworkError(f"{source}: way {w.id!r}: length {s[-1]:.0f} m is over the limit of "
                                   f"{lim.max_way_length_m:g} m")
            junc = {0.0, float(s[-1])}
            junc.update(float(s[i]) for i, n in enumerate(w.nodes) if n in self.intersections)
            self.ways[w.id] = Way(w.id, w.name, w.road_class, w.highway, w.lat, w.lon, w.nodes, x, y, s,
                                  tuple(sorted(junc)))
        self.way_ids: tuple[str, ...] = tuple(self.ways)
        self.index_of = {wid: i for i, wid in enumerate(self.way_ids)}
        self.max_tolerance_m = float(max_tolerance_m)
        self._build_index(float(index_cell_m))

    # ---- projection -------------------------------------------------------------------
    def to_xy(self, lat: Any, lon: Any) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 degrees -> local plane metres (east, north)."""
        x = (np.asarray(lon, float) - self.lon0) * self._kx
        return x, (np.asarray(lat, float) - self.lat0) * self._ky

    def to_latlon(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Local plane metres -> WGS84 degrees (lat, lon)."""
        return self.lat0 + np.asarray(y, float) / self._ky, self.lon0 + np.asarray(x, float) / self._kx

    # ---- linear reference -------------------------------------------------------------
    def way(self, way_id: str) -> Way:
        try:
            return self.ways[way_id]
        except KeyError:
            raise NetworkError(f"{self.source}: no way {way_id!r}") from None

    def xy_at(self, way_id: str, chainage: Any) -> tuple[np.ndarray, np.ndarray]:
        """Local plane position of chainage(s) along a way (clipped to the way)."""
        w = self.way(way_id)
        c = np.clip(np.asarray(chainage, float), 0.0, w.length)
        return np.interp(c, w.chainage, w.x), np.interp(c, w.chainage, w.y)

    def point(self, way_id: str, chainage: Any) -> tuple[Any, Any]:
        """(lat, lon) of chainage(s) along a way."""
        x, y = self.xy_at(way_id, chainage)
        lat, lon = self.to_latlon(x, y)
        return (float(lat), float(lon)) if np.ndim(lat) == 0 else (lat, lon)

    def heading(self, way_id: str, chainage: float, direction: int = 1) -> float:
        """Heading (deg from north) of the way at a chainage, driven in ``direction``."""
        w = self.way(way_id)
        i = int(np.clip(np.searchsorted(w.chainage, chainage, side="right") - 1, 0, w.chainage.size - 2))
        h = math.degrees(math.atan2(w.x[i + 1] - w.x[i], w.y[i + 1] - w.y[i]))
        return (h + (0.0 if direction > 0 else 180.0)) % 360.0

    def line(self, way_id: str, c0: float, c1: float) -> list[tuple[float, float]]:
        """The way's polyline between two chainages as (lat, lon), from c0 to c1 (either order)."""
        w = self.way(way_id)
        lo, hi = sorted((float(c0), float(c1)))
        inner = [float(c) for c in w.chainage if lo < c < hi]
        cs = [lo, *inner, hi]
        if c1 < c0:
            cs.reverse()
        lat, lon = self.point(way_id, np.array(cs))
        return list(zip(np.asarray(lat).tolist(), np.asarray(lon).tolist(), strict=True))

    def junctions(self, way_id: str) -> tuple[float, ...]:
        return self.way(way_id).junctions

    # ---- matching ---------------------------------------------------------------------
    def _build_index(self, cell: float) -> None:
        rows = []
        for wi, wid in enumerate(self.way_ids):
            w = self.ways[wid]
            n = w.x.size - 1
            rows.append(np.column_stack([w.x[:-1], w.y[:-1], w.x[1:], w.y[1:], np.full(n, wi),
                                         w.chainage[:-1], np.diff(w.chainage)]))
        e = np.concatenate(rows)
        e = e[e[:, 6] > 0]
        self._edges = e
        self._edge_heading = np.degrees(np.arctan2(e[:, 2] - e[:, 0], e[:, 3] - e[:, 1])) % 360.0
        self._cell = cell
        grow = self.max_tolerance_m
        grid: dict[tuple[int, int], list[int]] = {}
        for k in range(e.shape[0]):
            x0, x1 = sorted((e[k, 0], e[k, 2]))
            y0, y1 = sorted((e[k, 1], e[k, 3]))
            for cx in range(math.floor((x0 - grow) / cell), math.floor((x1 + grow) / cell) + 1):
                for cy in range(math.floor((y0 - grow) / cell), math.floor((y1 + grow) / cell) + 1):
                    grid.setdefault((cx, cy), []).append(k)
        self._grid = {c: np.array(v, np.int64) for c, v in grid.items()}

    def match_xy(self, x: np.ndarray, y: np.ndarray, heading: np.ndarray, tolerance_m: float = 15.0,
                 max_heading_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Match many positions (local plane) with headings: (way index or -1, chainage, direction, distance).

        A point with a NaN coordinate or heading is not matched (way index -1).
        """
        if tolerance_m > self.max_tolerance_m:
            raise NetworkError(f"match: tolerance {tolerance_m:g} m is over the index's "
                               f"{self.max_tolerance_m:g} m")
        x, y, h = (np.asarray(v, float) for v in (x, y, heading))
        n = x.size
        way = np.full(n, -1, np.int64)
        chain = np.full(n, np.nan)
        direc = np.zeros(n, np.int64)
        dist = np.full(n, np.nan)
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(h)
        if not ok.any():
            return way, chain, direc, dist
        idx = np.flatnonzero(ok)
        cells = np.column_stack([np.floor(x[idx] / self._cell),
                                 np.floor(y[idx] / self._cell)]).astype(np.int64)
        uniq, inv = np.unique(cells, axis=0, return_inverse=True)
        inv = np.asarray(inv).reshape(-1)
        for u in range(uniq.shape[0]):
            cand = self._grid.get((int(uniq[u, 0]), int(uniq[u, 1])))
            if cand is None:
                continue
            pts = idx[inv == u]
            e = self._edges[cand]
            px, py = x[pts][:, None], y[pts][:, None]
            dx, dy = (e[:, 2] - e[:, 0])[None, :], (e[:, 3] - e[:, 1])[None, :]
            ln2 = dx * dx + dy * dy
            t = np.clip(((px - e[:, 0]) * dx + (py - e[:, 1]) * dy) / ln2, 0.0, 1.0)
            d = np.hypot(px - (e[:, 0] + t * dx), py - (e[:, 1] + t * dy))
            eh = self._edge_heading[cand][None, :]
            fwd = _angle_diff(h[pts][:, None], eh)
            hd = np.minimum(fwd, 180.0 - fwd)
            inside = (d <= tolerance_m) & (hd <= max_heading_deg)
            cost = np.where(inside, d + HEADING_COST_M_PER_DEG * hd, np.inf)
            best = np.argmin(cost, axis=1)
            r = np.arange(pts.size)
            good = np.isfinite(cost[r, best])
            if not good.any():
                continue
            p, b = pts[good], best[good]
            eb = e[b]
            way[p] = eb[:, 4].astype(np.int64)
            chain[p] = eb[:, 5] + t[r[good], b] * eb[:, 6]
            direc[p] = np.where(fwd[r[good], b] <= 90.0, 1, -1)
            dist[p] = d[r[good], b]
        return way, chain, direc, dist

    def match(self, lat: float, lon: float, heading: float, tolerance_m: float = 15.0,
              max_heading_deg: float = 60.0) -> Match | None:
        """One GPS position + heading -> (way, chainage, direction), or None (no way in tolerance)."""
        x, y = self.to_xy(np.array([lat]), np.array([lon]))
        w, c, d, dist = self.match_xy(x, y, np.array([heading]), tolerance_m, max_heading_deg)
        if w[0] < 0:
            return None
        wid = self.way_ids[int(w[0])]
        hd = float(_angle_diff(heading, self.heading(wid, float(c[0]), int(d[0]))))
        return Match(wid, float(c[0]), int(d[0]), float(dist[0]), hd)

    # ---- routes -----------------------------------------------------------------------
    def check_legs(self, legs: list[Leg], gap_m: float = 1.0) -> None:
        """Raise NetworkError unless every leg lies on its way and each starts where the previous ended."""
        if not legs:
            raise NetworkError("route: no legs")
        for i, leg in enumerate(legs):
            w = self.way(leg.way)
            for name, c in (("start", leg.start), ("end", leg.end)):
                if not (math.isfinite(c) and -gap_m <= c <= w.length + gap_m):
                    raise NetworkError(f"route leg {i} ({leg.way}): {name} chainage {c!r} is outside the way "
                                       f"[0, {w.length:.1f}] m")
            if leg.length <= 0:
                raise NetworkError(f"route leg {i} ({leg.way}): start = end = {leg.start!r}")
            if i:
                prev = legs[i - 1]
                xa, ya = self.xy_at(prev.way, prev.end)
                xb, yb = self.xy_at(leg.way, leg.start)
                gap = float(np.hypot(xa - xb, ya - yb))
                if gap > gap_m:
                    raise NetworkError(f"route leg {i} ({leg.way} from {leg.start:g} m) starts {gap:.1f} m "
                                       f"from where leg {i - 1} ({prev.way}) ends: legs must meet at an "
                                       "intersection")


def parse_legs(spec: str) -> list[Leg]:
    """``"elm:0:600;oak:300:0"`` (way:from:to chainage, m; ';'-separated) -> legs."""
    legs = []
    for i, part in enumerate(p.strip() for p in spec.split(";") if p.strip()):
        bits = part.split(":")
        if len(bits) != 3:
            raise NetworkError(f"route leg {i} {part!r}: expected WAY:FROM_M:TO_M")
        try:
            a, b = float(bits[1]), float(bits[2])
        except ValueError:
            raise NetworkError(f"route leg {i} {part!r}: chainages must be numbers") from None
        legs.append(Leg(bits[0], a, b))
    return legs


# ---- road under a way (the synthetic demo) ----------------------------------------------
def lane_seed(road_seed: int, way_id: str, direction: int) -> int:
    """The seed of one lane's road: a function of the network's road seed, the way and the direction."""
    return zlib.crc32(f"{int(road_seed)}:{way_id}:{'+' if direction > 0 else '-'}".encode())


def lane_profile(way: Way, direction: int, road_seed: int, dx: float = 0.05, default_class: str = "C"
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The road of one lane (way, direction): (chainage, elevation) on a ``dx`` grid, in travel order.

    Drawn from the way's ISO class (roadstream.physics.road.generate_route, seed :func:`lane_seed`),
    then pinned to zero at every junction by removing a piecewise-linear trend between them, so
    routes through any intersection see a continuous road (IRI is unchanged by a linear trend).
    The same (way, direction, road_seed) gives the same road to every car.
    """
    from roadstream.physics.road import generate_route

    cls = way.road_class or default_class
    n = max(2, int(round(way.length / dx)))
    prof = generate_route(f"{cls}:{n * dx}", seed=lane_seed(road_seed, way.id, direction), dx=dx)
    u = np.arange(n + 1) * (way.length / n)  # travel coordinate, scaled onto the way's exact length
    z = prof.elevation[: n + 1].astype(float)
    junc_u = np.array(sorted({way.length - j if direction < 0 else j for j in way.junctions}))
    z = z - np.interp(u, junc_u, np.interp(junc_u, u, z))
    chainage = u if direction > 0 else way.length - u
    return chainage, z


# ---- parsing ------------------------------------------------------------------------------
def load_network(path: str | Path, limits: NetworkLimits | None = None, **kwargs: Any) -> RoadNetwork:
    """A network from a GeoJSON or OSM XML file (by suffix; else by its first character)."""
    lim = limits or NetworkLimits()
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > lim.max_bytes:
            raise NetworkError(f"{p}: {size} bytes is over the limit of {lim.max_bytes}")
        with p.open("rb") as fh:
            data = fh.read(lim.max_bytes + 1)
    except OSError as exc:
        raise NetworkError(f"{p}: cannot be read: {exc.strerror or exc}") from None
    if len(data) > lim.max_bytes:
        raise NetworkError(f"{p}: over the limit of {lim.max_bytes} bytes")
    suffix = p.suffix.lower()
    head = data.lstrip()[:1]
    if suffix in (".osm", ".xml") or (suffix not in (".geojson", ".json") and head == b"<"):
        return parse_osm(data, str(p), lim, **kwargs)
    try:
        obj = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise NetworkError(f"{p}: not JSON: {type(exc).__name__}: {str(exc)[:120]}") from None
    return parse_geojson(obj, str(p), lim, **kwargs)


def _way_id(value: Any, where: str) -> str:
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise NetworkError(f"{where}: field 'id' = {_show(value)} is not a string or an integer")
    s = str(value)
    if not WAY_ID_RE.fullmatch(s):
        raise NetworkError(f"{where}: field 'id' = {_show(value)}: expected 1-64 characters of "
                           "A-Z a-z 0-9 _ . -")
    return s


def _road_class(value: Any, where: str) -> str:
    if value is None or value == "":
        return ""
    if not isinstance(value, str) or value.upper() not in CLASS_LETTERS or len(value) != 1:
        raise NetworkError(f"{where}: field 'road_class' = {_show(value)} is not an ISO 8608 class A-H")
    return value.upper()


def _text(value: Any, name: str, where: str, limit: int) -> str:
    if value is None:
        return ""
    if not isinstance(value, str):
        raise NetworkError(f"{where}: field {name!r} = {_show(value)} is not a string")
    if len(value) > limit:
        raise NetworkError(f"{where}: field {name!r} has {len(value)} characters, over the limit of {limit}")
    return value


def _show(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _node_key(lat: float, lon: float) -> str:
    return f"{round(lat * 1e7)},{round(lon * 1e7)}"


def _checked_points(lat: list[float], lon: list[float], nodes: list[str], where: str
                    ) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Consecutive duplicate points dropped; at least two distinct points."""
    keep_lat, keep_lon, keep_n = [lat[0]], [lon[0]], [nodes[0]]
    for a, b, n in zip(lat[1:], lon[1:], nodes[1:], strict=True):
        if a != keep_lat[-1] or b != keep_lon[-1]:
            keep_lat.append(a)
            keep_lon.append(b)
            keep_n.append(n)
    if len(keep_lat) < 2:
        raise NetworkError(f"{where}: field 'coordinates' has fewer than two distinct points")
    return np.array(keep_lat), np.array(keep_lon), tuple(keep_n)


def parse_geojson(obj: Any, source: str = "<geojson>", limits: NetworkLimits | None = None,
                  **kwargs: Any) -> RoadNetwork:
    """A network from a GeoJSON FeatureCollection of LineStrings (module docstring)."""
    lim = limits or NetworkLimits()
    if not isinstance(obj, Mapping) or obj.get("type") != "FeatureCollection":
        raise NetworkError(f"{source}: expected a GeoJSON FeatureCollection, got "
                           f"{_show(obj.get('type')) if isinstance(obj, Mapping) else type(obj).__name__}")
    feats = obj.get("features")
    if not isinstance(feats, list):
        raise NetworkError(f"{source}: field 'features' = {_show(feats)} is not a list")
    if len(feats) > lim.max_ways:
        raise NetworkError(f"{source}: {len(feats)} features, over the limit of {lim.max_ways}")
    ways: list[Way] = []
    seen: set[str] = set()
    total = 0
    for i, f in enumerate(feats):
        where = f"{source}: feature {i}"
        if not isinstance(f, Mapping):
            raise NetworkError(f"{where}: is a {type(f).__name__}, expected an object")
        props = f.get("properties") or {}
        if not isinstance(props, Mapping):
            raise NetworkError(f"{where}: field 'properties' = {_show(props)} is not an object")
        wid = _way_id(props.get("id", f.get("id")), where)
        where = f"{source}: feature {i} (id {wid!r})"
        if wid in seen:
            raise NetworkError(f"{where}: field 'id' = {wid!r} is used by an earlier feature")
        seen.add(wid)
        geom = f.get("geometry")
        if not isinstance(geom, Mapping) or geom.get("type") != "LineString":
            got = geom.get("type") if isinstance(geom, Mapping) else geom
            raise NetworkError(f"{where}: field 'geometry.type' = {_show(got)}, expected 'LineString'")
        coords = geom.get("coordinates")
        if not isinstance(coords, list) or len(coords) < 2:
            raise NetworkError(f"{where}: field 'coordinates' is not a list of two or more positions")
        if len(coords) > lim.max_points_per_way:
            raise NetworkError(f"{where}: {len(coords)} points, over the limit of {lim.max_points_per_way} "
                               "per way")
        total += len(coords)
        if total > lim.max_points:
            raise NetworkError(f"{where}: over the limit of {lim.max_points} points in all")
        lat, lon = [], []
        for j, c in enumerate(coords):
            if (not isinstance(c, list) or len(c) < 2 or not all(_finite_number(v) for v in c[:2])
                    or not -180.0 <= c[0] <= 180.0 or not -90.0 <= c[1] <= 90.0):
                raise NetworkError(f"{where}: field 'coordinates[{j}]' = {_show(c)} is not "
                                   "[longitude, latitude] in range")
            lon.append(float(c[0]))
            lat.append(float(c[1]))
        keys = [_node_key(a, b) for a, b in zip(lat, lon, strict=True)]
        la, lo, nodes = _checked_points(lat, lon, keys, where)
        ways.append(Way(wid, _text(props.get("name"), "name", where, lim.max_name),
                        _road_class(props.get("road_class"), where),
                        _text(props.get("highway"), "highway", where, lim.max_name), la, lo, nodes))
    return RoadNetwork(ways, source, limits=lim, **kwargs)


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def parse_osm(data: bytes, source: str = "<osm>", limits: NetworkLimits | None = None,
              **kwargs: Any) -> RoadNetwork:
    """A network from an OSM XML extract: the ways with a ``highway`` tag (module docstring)."""
    import xml.etree.ElementTree as ET

    lim = limits or NetworkLimits()
    if len(data) > lim.max_bytes:
        raise NetworkError(f"{source}: {len(data)} bytes is over the limit of {lim.max_bytes}")
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise NetworkError(f"{source}: a DOCTYPE or ENTITY declaration is refused (no entity expansion)")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise NetworkError(f"{source}: not XML: {exc}") from None
    if root.tag != "osm":
        raise NetworkError(f"{source}: root element <{root.tag[:40]}>, expected <osm>")
    nodes = _osm_nodes(root, source, lim)
    ways: list[Way] = []
    total = 0
    seen: set[str] = set()
    for i, el in enumerate(root.iter("way")):
        tags = {t.get("k", ""): t.get("v", "") for t in el.iter("tag")}
        if "highway" not in tags:
            continue
        where = f"{source}: way element {i}"
        wid = _way_id(el.get("id"), where)
        where = f"{source}: way {wid!r}"
        if wid in seen:
            raise NetworkError(f"{where}: field 'id' is used by an earlier way")
        seen.add(wid)
        if len(ways) >= lim.max_ways:
            raise NetworkError(f"{source}: over the limit of {lim.max_ways} ways")
        refs = [nd.get("ref", "") for nd in el.iter("nd")]
        if len(refs) > lim.max_points_per_way:
            raise NetworkError(f"{where}: {len(refs)} nodes, over the limit of {lim.max_points_per_way} "
                               "per way")
        total += len(refs)
        if total > lim.max_points:
            raise NetworkError(f"{where}: over the limit of {lim.max_points} way nodes in all")
        missing = [r for r in refs if r not in nodes]
        if missing:
            raise NetworkError(f"{where}: field 'nd ref' = {missing[0][:30]!r}: no such node in the file")
        if len(refs) < 2:
            raise NetworkError(f"{where}: fewer than two nodes")
        cls = tags.get("road_class") or SMOOTHNESS_CLASS.get(tags.get("smoothness", ""), "")
        la, lo, nd = _checked_points([nodes[r][0] for r in refs], [nodes[r][1] for r in refs], refs, where)
        ways.append(Way(wid, _text(tags.get("name"), "name", where, lim.max_name), _road_class(cls, where),
                        _text(tags.get("highway"), "highway", where, lim.max_name), la, lo, nd))
    return RoadNetwork(ways, source, limits=lim, **kwargs)


def _osm_nodes(root: Any, source: str, lim: NetworkLimits) -> dict[str, tuple[float, float]]:
    """Every ``<node>``: id -> (lat, lon), each checked."""
    nodes: dict[str, tuple[float, float]] = {}
    for el in root.iter("node"):
        nid = el.get("id", "")
        try:
            la, lo = float(el.get("lat", "nan")), float(el.get("lon", "nan"))
        except ValueError:
            la = lo = math.nan
        if not (math.isfinite(la) and math.isfinite(lo) and -90 <= la <= 90 and -180 <= lo <= 180):
            raise NetworkError(f"{source}: node {nid[:30]!r}: fields 'lat', 'lon' = {el.get('lat')!r}, "
                               f"{el.get('lon')!r} are not a position in range")
        nodes[nid] = (la, lo)
        if len(nodes) > lim.max_points:
            raise NetworkError(f"{source}: over the limit of {lim.max_points} nodes")
    return nodes
