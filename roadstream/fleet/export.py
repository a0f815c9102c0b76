"""Exports GIS users and pavement engineers open: GeoPackage and a per-segment CSV.

``roadstream fleet --db DB --export-gpkg map.gpkg`` / ``--export-csv map.csv`` (``--bbox W,S,E,N``).

GeoPackage (OGC 12-128r18, GeoPackage 1.3), written with the stdlib's sqlite3 only:

* ``PRAGMA application_id`` = ``'GPKG'``, ``user_version`` = 10300;
* ``gpkg_spatial_ref_sys`` with the three required rows (-1, 0 and EPSG:4326, WGS 84);
* ``gpkg_contents`` (one ``features`` row, its extent), ``gpkg_geometry_columns``
  (``geom``, LINESTRING, srs 4326, no z/m), ``gpkg_extensions``;
* the feature table ``road_segments``: ``fid`` (INTEGER PRIMARY KEY), ``geom`` (a
  GeoPackageBinary LINESTRING: the ``GP`` header, version 0, little-endian, an [minx, maxx,
  miny, maxy] envelope, then ISO WKB; x = longitude, y = latitude), and one column per field
  of :data:`FIELDS`;
* the spatial index: the ``gpkg_rtree_index`` extension (an SQLite R*Tree
  ``rtree_road_segments_geom`` filled here, and the spec's triggers, which keep it in step
  when a GIS edits the table: they call ``ST_*`` functions the GIS provides).

The CSV (:data:`CSV_COLUMNS`): one row per map segment, the values pavement engineers use:
key, start and end latitude/longitude (WGS 84, degrees), length (m), IRI (m/km) and its
standard uncertainty ``iri_sigma`` (m/km), the ISO 8608 class and its confidence, passes,
vehicles, first and last pass (ISO 8601 UTC). An empty cell is a value that is not a number.

Both files are written to a temporary name and renamed over the target, so a reader never
sees half a file. They read the store through its public API (``cells``, ``in_bbox``) only.
"""

from __future__ import annotations

import csv
import math
import os
import sqlite3
import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .geojson import iso_time

__all__ = [
    "CSV_COLUMNS",
    "FIELDS",
    "GPKG_APPLICATION_ID",
    "GPKG_USER_VERSION",
    "TABLE",
    "gpkg_linestring",
    "map_cells",
    "write_csv",
    "write_gpkg",
]

GPKG_APPLICATION_ID = 0x47504B47  # "GPKG"
GPKG_USER_VERSION = 10300  # GeoPackage 1.3.0
TABLE = "road_segments"
GEOM = "geom"

WGS84_WKT = (
    'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
    'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
    'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AXIS["Latitude",NORTH],'
    'AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]'
)

FIELDS: tuple[tuple[str, str, str], ...] = (
    ("key", "TEXT", "the map segment's stable key (<geohash-9 of the anchor midpoint>-<heading>)"),
    ("iri", "REAL", "fused IRI, m/km"),
    ("iri_sigma", "REAL", "standard uncertainty of iri, m/km"),
    ("spread", "REAL", "weighted standard deviation of the passes' IRI, m/km"),
    ("road_class", "TEXT", "ISO 8608 class A-H ('?' unknown)"),
    ("confidence", "REAL", "probability of road_class (0-1)"),
    ("gq_n0", "REAL", "displacement PSD Gd(n0), m^3"),
    ("passes", "INTEGER", "fused passes"),
    ("vehicles", "INTEGER", "distinct vehicles"),
    ("length_m", "REAL", "segment length, m"),
    ("heading_deg", "REAL", "direction of travel, degrees from north"),
    ("first_pass", "DATETIME", "first pass, ISO 8601 UTC"),
    ("last_pass", "DATETIME", "last pass, ISO 8601 UTC"),
    ("color", "TEXT", "IRI band colour (the web map's and map.png's)"),
)
"""The feature table's attribute columns: (name, GeoPackage type, meaning)."""

CSV_COLUMNS = (
    "key",
    "start_lat",
    "start_lon",
    "end_lat",
    "end_lon",
    "length_m",
    "iri_m_per_km",
    "iri_sigma_m_per_km",
    "road_class",
    "confidence",
    "passes",
    "vehicles",
    "first_pass_utc",
    "last_pass_utc",
    "heading_deg",
)


def map_cells(store: Any, bbox: tuple[float, float, float, float] | None = None) -> list[dict[str, Any]]:
    """The map (or the part in ``bbox``) as ``roadstream.MapCell`` messages, sorted by key."""
    cells = store.in_bbox(*bbox) if bbox is not None else store.cells()
    return sorted((c.to_message() for c in cells), key=lambda m: m["key"])


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _when(t_ns: Any) -> str | None:
    return iso_time(int(t_ns)) if isinstance(t_ns, int) and t_ns > 0 else None


def _ends(m: Mapping[str, Any]) -> tuple[float, float, float, float]:
    """(start_lon, start_lat, end_lon, end_lat), checked finite and in range (the store checks them too)."""
    s, e = m["start"], m["end"]
    vals = (s["longitude"], s["latitude"], e["longitude"], e["latitude"])
    names = ("start longitude", "start latitude", "end longitude", "end latitude")
    for v, name in zip(vals, names, strict=True):
        if _num(v) is None:
            raise ValueError(f"map segment {m.get('key')!r}: {name} {v!r} is not a finite number")
    lon0, lat0, lon1, lat1 = (float(v) for v in vals)
    if not (-180 <= lon0 <= 180 and -180 <= lon1 <= 180 and -90 <= lat0 <= 90 and -90 <= lat1 <= 90):
        raise ValueError(
            f"map segment {m.get('key')!r}: position out of range ({lat0}, {lon0}) -> ({lat1}, {lon1})"
        )
    return lon0, lat0, lon1, lat1


def gpkg_linestring(coords: Sequence[tuple[float, float]], srs_id: int = 4326) -> bytes:
    """A GeoPackageBinary LINESTRING: header (``GP``, version 0, flags: little-endian + xy envelope), ISO WKB.

    >>> b = gpkg_linestring([(11.0, 48.0), (11.0, 48.001)])
    >>> b[:2], b[2], b[3], len(b)  # 8 + 4 x 8 (envelope) header, 9 + 2 x 16 WKB
    (b'GP', 0, 3, 81)
    """
    if len(coords) < 2:
        raise ValueError(f"a LINESTRING needs at least 2 points, got {len(coords)}")
    xs = [float(c[0]) for c in coords]
    ys = [float(c[1]) for c in coords]
    flags = 0b0000_0011  # bit 0: little-endian; bits 1-3 = 1: envelope [minx, maxx, miny, maxy]; not empty
    header = struct.pack("<2sBBi4d", b"GP", 0, flags, srs_id, min(xs), max(xs), min(ys), max(ys))
    points = b"".join(struct.pack("<2d", x, y) for x, y in zip(xs, ys, strict=True))
    wkb = struct.pack("<BII", 1, 2, len(coords)) + points  # ISO WKB: little-endian, type 2 (LineString), n
    return header + wkb


def _replace_atomically(tmp: Path, path: Path) -> Path:
    os.replace(tmp, path)
    return path


def _tmp_for(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    for p in (tmp, tmp.with_name(tmp.name + "-journal")):
        if p.exists():
            p.unlink()
    return tmp


def _feature_row(m: Mapping[str, Any]) -> tuple[Any, ...]:
    from .geojson import iri_color

    lon0, lat0, lon1, lat1 = _ends(m)
    iri = _num(m.get("iri"))
    return (
        gpkg_linestring([(lon0, lat0), (lon1, lat1)]),
        str(m["key"]),
        iri,
        _num(m.get("iri_sigma")),
        _num(m.get("spread")),
        str(m.get("road_class", "?")),
        _num(m.get("confidence")),
        _num(m.get("gq_n0")),
        int(m.get("passes", 0)),
        int(m.get("vehicles", 0)),
        _num(m.get("length_m")),
        _num(m.get("heading_deg")),
        _when(m.get("first_update_ns")),
        _when(m.get("last_update_ns")),
        iri_color(iri),
    )


def _rtree_triggers(t: str, c: str, i: str = "fid") -> list[str]:
    """The gpkg_rtree_index extension's triggers (GeoPackage 1.3, F.3): keep the index in step with edits."""
    r = f"rtree_{t}_{c}"
    box = f"NEW.{i}, ST_MinX(NEW.{c}), ST_MaxX(NEW.{c}), ST_MinY(NEW.{c}), ST_MaxY(NEW.{c})"
    return [
        f'CREATE TRIGGER "{r}_insert" AFTER INSERT ON "{t}" '
        f'WHEN (new."{c}" NOT NULL AND NOT ST_IsEmpty(NEW."{c}")) '
        f'BEGIN INSERT OR REPLACE INTO "{r}" VALUES ({box}); END',
        f'CREATE TRIGGER "{r}_update1" AFTER UPDATE OF "{c}" ON "{t}" WHEN OLD.{i} = NEW.{i} AND '
        f'(NEW."{c}" NOTNULL AND NOT ST_IsEmpty(NEW."{c}")) '
        f'BEGIN INSERT OR REPLACE INTO "{r}" VALUES ({box}); END',
        f'CREATE TRIGGER "{r}_update2" AFTER UPDATE OF "{c}" ON "{t}" WHEN OLD.{i} = NEW.{i} AND '
        f'(NEW."{c}" ISNULL OR ST_IsEmpty(NEW."{c}")) BEGIN DELETE FROM "{r}" WHERE id = OLD.{i}; END',
        f'CREATE TRIGGER "{r}_update3" AFTER UPDATE ON "{t}" WHEN OLD.{i} != NEW.{i} AND '
        f'(NEW."{c}" NOTNULL AND NOT ST_IsEmpty(NEW."{c}")) BEGIN DELETE FROM "{r}" WHERE id = OLD.{i}; '
        f'INSERT OR REPLACE INTO "{r}" VALUES ({box}); END',
        f'CREATE TRIGGER "{r}_update4" AFTER UPDATE ON "{t}" WHEN OLD.{i} != NEW.{i} AND '
        f'(NEW."{c}" ISNULL OR ST_IsEmpty(NEW."{c}")) '
        f'BEGIN DELETE FROM "{r}" WHERE id IN (OLD.{i}, NEW.{i}); END',
        f'CREATE TRIGGER "{r}_delete" AFTER DELETE ON "{t}" WHEN old."{c}" NOT NULL '
        f'BEGIN DELETE FROM "{r}" WHERE id = OLD.{i}; END',
    ]


_GPKG_DDL = """
CREATE TABLE gpkg_spatial_ref_sys (
  srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, organization TEXT NOT NULL,
  organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, description TEXT);
CREATE TABLE gpkg_contents (
  table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, identifier TEXT UNIQUE,
  description TEXT DEFAULT '',
  last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
  min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER,
  CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id));
CREATE TABLE gpkg_geometry_columns (
  table_name TEXT NOT NULL, column_name TEXT NOT NULL, geometry_type_name TEXT NOT NULL,
  srs_id INTEGER NOT NULL,
  z TINYINT NOT NULL, m TINYINT NOT NULL,
  CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name),
  CONSTRAINT uk_gc_table_name UNIQUE (table_name),
  CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name),
  CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id));
CREATE TABLE gpkg_extensions (
  table_name TEXT, column_name TEXT, extension_name TEXT NOT NULL, definition TEXT NOT NULL,
  scope TEXT NOT NULL,
  CONSTRAINT ge_tce UNIQUE (table_name, column_name, extension_name));
"""


def write_gpkg(
    path: str | Path,
    cells: Iterable[Mapping[str, Any]],
    *,
    identifier: str = "roadstream fleet map",
    description: str = "road roughness (IRI) fused from many vehicles, one feature per map segment",
) -> Path:
    """Write ``cells`` (``roadstream.MapCell`` messages) as a GeoPackage 1.3 file (see the module docstring).

    ``last_change`` is the newest pass's time (the content's last change; the same map gives the same file
    contents). Raises ValueError naming the segment for a position that is not finite or out of range.
    """
    path = Path(path)
    msgs = list(cells)
    rows = [_feature_row(m) for m in msgs]
    tmp = _tmp_for(path)
    db = sqlite3.connect(str(tmp), isolation_level=None)
    try:
        db.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
        db.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
        db.execute("PRAGMA journal_mode = DELETE")
        db.execute("BEGIN")
        for stmt in _GPKG_DDL.strip().split(";\n"):
            if stmt.strip():
                db.execute(stmt)
        db.executemany(
            "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
            [
                (
                    "Undefined cartesian SRS",
                    -1,
                    "NONE",
                    -1,
                    "undefined",
                    "undefined cartesian coordinate reference system",
                ),
                (
                    "Undefined geographic SRS",
                    0,
                    "NONE",
                    0,
                    "undefined",
                    "undefined geographic coordinate reference system",
                ),
                (
                    "WGS 84 geodetic",
                    4326,
                    "EPSG",
                    4326,
                    WGS84_WKT,
                    "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid",
                ),
            ],
        )
        cols = ", ".join(f'"{n}" {t}' for n, t, _ in FIELDS)
        db.execute(
            f'CREATE TABLE "{TABLE}" (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "{GEOM}" LINESTRING, '
            f"{cols}, CONSTRAINT uk_{TABLE}_key UNIQUE (key))"
        )
        names = ", ".join(f'"{n}"' for n, _, _ in FIELDS)
        db.executemany(
            f'INSERT INTO "{TABLE}" ("{GEOM}", {names}) VALUES ({", ".join("?" * (len(FIELDS) + 1))})', rows
        )
        ends = [_ends(m) for m in msgs]
        lons = [v for e in ends for v in (e[0], e[2])]
        lats = [v for e in ends for v in (e[1], e[3])]
        extent = (min(lons), min(lats), max(lons), max(lats)) if ends else (None, None, None, None)
        newest = max((int(m.get("last_update_ns") or 0) for m in msgs), default=0)
        db.execute(
            "INSERT INTO gpkg_contents VALUES (?, 'features', ?, ?, ?, ?, ?, ?, ?, 4326)",
            (TABLE, identifier, description, iso_time(newest), *extent),
        )
        db.execute("INSERT INTO gpkg_geometry_columns VALUES (?, ?, 'LINESTRING', 4326, 0, 0)", (TABLE, GEOM))
        rtree = f"rtree_{TABLE}_{GEOM}"
        db.execute(f'CREATE VIRTUAL TABLE "{rtree}" USING rtree(id, minx, maxx, miny, maxy)')
        fids = db.execute(f'SELECT fid FROM "{TABLE}" ORDER BY fid').fetchall()
        db.executemany(
            f'INSERT INTO "{rtree}" VALUES (?, ?, ?, ?, ?)',
            [
                (fid, min(e[0], e[2]), max(e[0], e[2]), min(e[1], e[3]), max(e[1], e[3]))
                for (fid,), e in zip(fids, ends, strict=True)
            ],
        )
        db.execute(
            "INSERT INTO gpkg_extensions VALUES (?, ?, 'gpkg_rtree_index', "
            "'http://www.geopackage.org/spec120/#extension_rtree', 'write-only')",
            (TABLE, GEOM),
        )
        for trig in _rtree_triggers(TABLE, GEOM):
            db.execute(trig)
        db.execute("COMMIT")
    except BaseException:
        db.close()
        tmp.unlink(missing_ok=True)
        raise
    db.close()
    return _replace_atomically(tmp, path)


def _csv_num(v: Any, digits: int) -> str:
    x = _num(v)
    return "" if x is None else f"{x:.{digits}f}"


def write_csv(path: str | Path, cells: Iterable[Mapping[str, Any]]) -> Path:
    """Write ``cells`` (``roadstream.MapCell`` messages) as the per-segment CSV (header: :data:`CSV_COLUMNS`).

    Coordinates with 7 decimals (~1 cm), IRI and sigma with 4 (m/km), confidence with 4; RFC 4180 quoting.
    """
    path = Path(path)
    tmp = _tmp_for(path)
    try:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\r\n")
            w.writerow(CSV_COLUMNS)
            for m in cells:
                lon0, lat0, lon1, lat1 = _ends(m)
                w.writerow(
                    [
                        str(m["key"]),
                        f"{lat0:.7f}",
                        f"{lon0:.7f}",
                        f"{lat1:.7f}",
                        f"{lon1:.7f}",
                        _csv_num(m.get("length_m"), 2),
                        _csv_num(m.get("iri"), 4),
                        _csv_num(m.get("iri_sigma"), 4),
                        str(m.get("road_class", "?")),
                        _csv_num(m.get("confidence"), 4),
                        int(m.get("passes", 0)),
                        int(m.get("vehicles", 0)),
                        _when(m.get("first_update_ns")) or "",
                        _when(m.get("last_update_ns")) or "",
                        _csv_num(m.get("heading_deg"), 1),
                    ]
                )
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return _replace_atomically(tmp, path)
