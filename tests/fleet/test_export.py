"""GeoPackage and CSV exports (roadstream/fleet/export.py), read back with independent readers.

The GeoPackage is checked with GDAL (pyogrio bundles it): layers, CRS, geometry, every field,
the spatial index (GDAL's HasSpatialIndex, a bbox query, and an edit through GDAL that the
rtree triggers must follow), and the GeoPackage header fields with sqlite3. The CSV with the
stdlib's csv reader. The map is filled through the real aggregator (MapStore.ingest).
"""

from __future__ import annotations

import csv
import importlib
import json
import sqlite3
import struct

import pytest
from fleet_helpers import segment

from roadstream.fleet.export import (
    CSV_COLUMNS,
    FIELDS,
    GPKG_APPLICATION_ID,
    TABLE,
    gpkg_linestring,
    map_cells,
    write_csv,
    write_gpkg,
)
from roadstream.fleet.geojson import iri_color, iso_time
from roadstream.fleet.store import MapStore

T0 = 1_700_000_000 * 10**9


@pytest.fixture
def store(tmp_path):
    with MapStore(tmp_path / "map.sqlite") as st:
        res = st.ingest(
            [
                ("car1", T0, segment(48.0, 11.0, iri=2.0)),
                ("car2", T0 + 10**9, segment(48.0, 11.0, iri=3.0, sigma=0.2)),
                ("car1", T0 + 3 * 10**9, segment(48.0009, 11.0, iri=5.5, cls="C", start_distance=100.0)),
                (
                    "car3",
                    T0 + 86_400 * 10**9,
                    segment(48.3, 11.3, iri=12.0, cls="E", dlat=-0.0009),
                ),  # southbound
                ("car4", T0 + 9 * 10**9, segment(-33.9, 151.2, iri=1.5, sigma=None, conf=None, dlon=0.0012)),
            ]
        )
        assert [r.status for r in res] == ["fused"] * 5
        yield st


def _gdal():
    """pyogrio (it bundles GDAL: an independent GeoPackage reader), a test dependency."""
    pyogrio = pytest.importorskip(
        "pyogrio", reason="pyogrio (GDAL) is not installed: pip install pyogrio==0.13.0 (a test dependency)"
    )
    importlib.import_module("pyogrio.raw")
    return pyogrio


def _wkb_points(wkb: bytes) -> list[tuple[float, float]]:
    order, gtype, n = struct.unpack_from("<BII", wkb)
    assert order == 1 and gtype == 2  # little-endian LineString
    return [struct.unpack_from("<2d", wkb, 9 + 16 * i) for i in range(n)]


def test_geopackage_reads_back_in_gdal_with_geometry_fields_and_spatial_index(store, tmp_path):
    pyogrio = _gdal()
    cells = map_cells(store)
    assert len(cells) == 4
    out = write_gpkg(tmp_path / "out" / "map.gpkg", cells)

    info = pyogrio.read_info(out)
    assert pyogrio.list_layers(out).tolist() == [[TABLE, "LineString"]]
    assert info["crs"] == "EPSG:4326" and info["geometry_type"] == "LineString" and info["features"] == 4
    assert list(info["fields"]) == [name for name, _, _ in FIELDS]
    types = dict(zip(info["fields"], info["ogr_types"], strict=True))
    assert (
        types["iri"] == "OFTReal" and types["passes"].startswith("OFTInteger") and types["key"] == "OFTString"
    )
    assert types["first_pass"] == "OFTDateTime" and types["last_pass"] == "OFTDateTime"
    assert info["capabilities"]["fast_spatial_filter"]  # GDAL found the rtree index
    lons = [p[k]["longitude"] for p in cells for k in ("start", "end")]
    lats = [p[k]["latitude"] for p in cells for k in ("start", "end")]
    assert info["total_bounds"] == pytest.approx((min(lons), min(lats), max(lons), max(lats)))

    meta, _, geoms, fields = pyogrio.raw.read(out)
    rows = {str(k): i for i, k in enumerate(fields[0])}
    col = {name: fields[i] for i, name in enumerate(meta["fields"])}
    for c in cells:
        i = rows[c["key"]]
        pts = _wkb_points(geoms[i])
        assert pts == [
            (c["start"]["longitude"], c["start"]["latitude"]),
            (c["end"]["longitude"], c["end"]["latitude"]),
        ]
        assert col["iri"][i] == pytest.approx(c["iri"]) and col["iri_sigma"][i] == pytest.approx(
            c["iri_sigma"]
        )
        assert col["road_class"][i] == c["road_class"] and col["passes"][i] == c["passes"]
        assert col["vehicles"][i] == c["vehicles"] and col["color"][i] == iri_color(c["iri"])
        assert col["confidence"][i] == pytest.approx(c["confidence"]) and col["length_m"][i] == pytest.approx(
            c["length_m"]
        )
        got_last = str(col["last_pass"][i])
        assert iso_time(c["last_update_ns"]).startswith(got_last[:19])
    near = next(c for c in cells if c["passes"] == 2)
    assert near["iri"] == pytest.approx((2.0 / 0.1**2 + 3.0 / 0.2**2) / (1 / 0.1**2 + 1 / 0.2**2))

    has_index = pyogrio.raw.read(out, sql=f"SELECT HasSpatialIndex('{TABLE}', 'geom') AS h")[3][0]
    assert list(has_index) == [1]
    boxed = pyogrio.raw.read(out, bbox=(151.0, -34.0, 151.5, -33.5))[3][0]
    assert list(boxed) == [next(c["key"] for c in cells if c["start"]["latitude"] < 0)]

    # an edit through GDAL: the rtree triggers (they call GDAL's ST_* functions) keep the index in step
    wkb = struct.pack("<BII4d", 1, 2, 2, 2.0, 50.0, 2.0, 50.001)
    new = [fields[i][:1].copy() for i in range(len(fields))]
    new[0][0] = "added-000"
    pyogrio.raw.write(
        out,
        geometry=[wkb],
        field_data=new,
        fields=meta["fields"],
        layer=TABLE,
        driver="GPKG",
        append=True,
        crs="EPSG:4326",
        geometry_type="LineString",
    )
    assert list(pyogrio.raw.read(out, bbox=(1.9, 49.9, 2.1, 50.1))[3][0]) == ["added-000"]


def test_geopackage_header_tables_and_binary_geometry(store, tmp_path):
    out = write_gpkg(tmp_path / "map.gpkg", map_cells(store))
    db = sqlite3.connect(out)
    try:
        assert db.execute("PRAGMA application_id").fetchone()[0] == GPKG_APPLICATION_ID
        assert db.execute("PRAGMA application_id").fetchone()[0].to_bytes(4, "big") == b"GPKG"
        assert db.execute("PRAGMA user_version").fetchone()[0] == 10300
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert db.execute("PRAGMA foreign_key_check").fetchall() == []
        assert {r[0] for r in db.execute("SELECT srs_id FROM gpkg_spatial_ref_sys")} == {-1, 0, 4326}
        assert db.execute(
            "SELECT data_type, srs_id FROM gpkg_contents WHERE table_name = ?", (TABLE,)
        ).fetchone() == ("features", 4326)
        assert db.execute("SELECT last_change FROM gpkg_contents").fetchone()[0] == iso_time(
            T0 + 86_400 * 10**9
        )
        assert db.execute(
            "SELECT column_name, geometry_type_name, srs_id, z, m FROM gpkg_geometry_columns"
        ).fetchone() == ("geom", "LINESTRING", 4326, 0, 0)
        assert db.execute("SELECT extension_name FROM gpkg_extensions").fetchone()[0] == "gpkg_rtree_index"
        n_tr = db.execute("SELECT count(*) FROM sqlite_master WHERE type = 'trigger' AND name LIKE 'rtree_%'")
        assert n_tr.fetchone()[0] == 6
        blob, key = db.execute(f"SELECT geom, key FROM {TABLE} WHERE passes = 1 AND iri > 10").fetchone()
        magic, version, flags, srs, minx, maxx, miny, maxy = struct.unpack_from("<2sBBi4d", blob)
        assert (magic, version, flags & 1, (flags >> 1) & 7, (flags >> 4) & 1, srs) == (
            b"GP",
            0,
            1,
            1,
            0,
            4326,
        )
        c = store.cell(key).to_message()
        assert (minx, maxx, miny, maxy) == (
            11.3,
            11.3,
            c["end"]["latitude"],
            c["start"]["latitude"],
        )  # southbound
        assert _wkb_points(blob[40:]) == [(11.3, c["start"]["latitude"]), (11.3, c["end"]["latitude"])]
        (fid,) = db.execute(f"SELECT fid FROM {TABLE} WHERE key = ?", (key,)).fetchone()
        assert db.execute(
            f"SELECT minx, maxx FROM rtree_{TABLE}_geom WHERE id = ?", (fid,)
        ).fetchone() == pytest.approx((11.3, 11.3), abs=1e-5)  # the rtree stores float32 bounds
        nulls = db.execute(f"SELECT iri_sigma, confidence FROM {TABLE} WHERE iri < 2").fetchone()
        assert (
            nulls[0] == pytest.approx(0.15 * 1.5, rel=1e-6) and nulls[1] is not None
        )  # default sigma; vote 0.5
    finally:
        db.close()
    assert not (tmp_path / "map.gpkg.tmp").exists()
    # the same map gives the same file content (no wall clock inside)
    again = write_gpkg(tmp_path / "again.gpkg", map_cells(store))
    dump = [list(sqlite3.connect(p).iterdump()) for p in (out, again)]
    assert dump[0] == dump[1]


def test_csv_has_the_engineers_columns(store, tmp_path):
    cells = map_cells(store)
    out = write_csv(tmp_path / "map.csv", cells)
    with open(out, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(CSV_COLUMNS) and len(rows) == 4
    assert [r["key"] for r in rows] == [c["key"] for c in cells]
    for r, c in zip(rows, cells, strict=True):
        assert float(r["start_lat"]) == pytest.approx(c["start"]["latitude"], abs=1e-7)
        assert float(r["end_lon"]) == pytest.approx(c["end"]["longitude"], abs=1e-7)
        assert float(r["length_m"]) == pytest.approx(c["length_m"], abs=0.01)
        assert float(r["iri_m_per_km"]) == pytest.approx(c["iri"], abs=1e-4)
        assert float(r["iri_sigma_m_per_km"]) == pytest.approx(c["iri_sigma"], abs=1e-4)
        assert r["road_class"] == c["road_class"] and int(r["passes"]) == c["passes"]
        assert int(r["vehicles"]) == c["vehicles"]
        assert r["first_pass_utc"] == iso_time(c["first_update_ns"]) and r["last_pass_utc"].endswith("Z")
    near = next(r for r in rows if r["passes"] == "2")
    assert (
        near["first_pass_utc"] == "2023-11-14T22:13:20.000Z"
        and near["last_pass_utc"] == "2023-11-14T22:13:21.000Z"
    )
    assert any(r["road_class"] == "E" and float(r["iri_m_per_km"]) == 12.0 for r in rows)


def test_bad_positions_are_named_and_leave_no_file(tmp_path):
    good = {
        "key": "u0xc461yy-000",
        "iri": 2.0,
        "passes": 1,
        "start": {"latitude": 48.0, "longitude": 11.0},
        "end": {"latitude": 48.001, "longitude": 11.0},
    }
    for bad, words in (
        ({"latitude": float("nan"), "longitude": 11.0}, "start latitude nan"),
        ({"latitude": 95.0, "longitude": 11.0}, "out of range"),
        ({"latitude": "48", "longitude": 11.0}, "not a finite number"),
    ):
        cells = [good, {**good, "key": "bad-000", "start": bad}]
        for writer, name in ((write_gpkg, "x.gpkg"), (write_csv, "x.csv")):
            with pytest.raises(ValueError, match=words) as exc:
                writer(tmp_path / name, cells)
            assert "'bad-000'" in str(exc.value)
            assert not (tmp_path / name).exists() and not (tmp_path / f"{name}.tmp").exists()
    with pytest.raises(ValueError, match="at least 2 points"):
        gpkg_linestring([(1.0, 2.0)])


def test_empty_map_exports(tmp_path):
    with MapStore(tmp_path / "empty.sqlite") as st:
        write_gpkg(tmp_path / "e.gpkg", map_cells(st))
        write_csv(tmp_path / "e.csv", map_cells(st))
    db = sqlite3.connect(tmp_path / "e.gpkg")
    assert db.execute(f"SELECT count(*) FROM {TABLE}").fetchone()[0] == 0
    assert db.execute("SELECT min_x FROM gpkg_contents").fetchone()[0] is None
    db.close()
    assert (tmp_path / "e.csv").read_text().splitlines() == [",".join(CSV_COLUMNS)]


def test_cli_exports_with_bbox(store, tmp_path):
    from roadstream.cli import main

    db = store.path
    store.close()  # the CLI opens it read-only beside (here: after) the writer
    gpkg, csv_path, gj = tmp_path / "cli.gpkg", tmp_path / "cli.csv", tmp_path / "cli.geojson"
    rc = main(
        [
            "fleet",
            "--db",
            str(db),
            "--export-gpkg",
            str(gpkg),
            "--export-csv",
            str(csv_path),
            "--export-geojson",
            str(gj),
            "--bbox",
            "10.9,47.9,11.1,48.1",
        ]
    )
    assert rc == 0
    with open(csv_path, newline="") as f:
        keys = [r["key"] for r in csv.DictReader(f)]
    assert len(keys) == 2  # the two northbound segments near 48.0 N 11.0 E
    assert sorted(f["properties"]["key"] for f in json.loads(gj.read_text())["features"]) == sorted(keys)
    db2 = sqlite3.connect(gpkg)
    assert sorted(k for (k,) in db2.execute(f"SELECT key FROM {TABLE}")) == sorted(keys)
    db2.close()
    assert main(["fleet", "--db", str(db), "--export-csv", str(csv_path), "--bbox", "1,2,3"]) != 0
