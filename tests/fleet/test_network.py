"""Road network files, the linear reference, map-matching, lane roads, and segments fixed to the network.

The segments stage's network mode is checked on a short drive over two streets of the demo network
(roadstream.stages.synthetic.simulate_path, the true road as the estimate): its segments are the
fixed 100 m chainage bins of the ways, keyed alike for every pass, and chunked processing gives the
same rows to the bit as one pass (a property test, as tests/hostile/test_determinism_segments.py
does for the distance mode).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from roadstream.core.batch import Batch
from roadstream.fleet.aggregator import Aggregator, is_network_key, network_key, parse_segment_key
from roadstream.fleet.network import (
    NetworkError,
    NetworkLimits,
    lane_profile,
    load_network,
    parse_geojson,
    parse_legs,
    parse_osm,
)
from roadstream.io.contract import encode

DEMO = Path(__file__).resolve().parents[2] / "config" / "network" / "demo_streets.geojson"
M_PER_DEG = 111_195.0


def _line(wid: str, coords: list[list[float]], **props: object) -> dict:
    return {"type": "Feature", "properties": {"id": wid, **props},
            "geometry": {"type": "LineString", "coordinates": coords}}


def _cross() -> dict:
    """Two 400 m streets crossing at their middles (a shared vertex) and a spur from the east end."""
    d = 200 / M_PER_DEG
    dl = d / math.cos(math.radians(48.0))
    return {"type": "FeatureCollection", "features": [
        _line("ns", [[11.0, 48.0 - d], [11.0, 48.0], [11.0, 48.0 + d]], name="North-South", road_class="b"),
        _line("ew", [[11.0 - dl, 48.0], [11.0, 48.0], [11.0 + dl, 48.0]], name="East-West",
              highway="primary"),
        _line("spur", [[11.0 + dl, 48.0], [11.0 + dl, 48.0 + d]]),
    ]}


def test_geojson_ways_chainage_and_intersections():
    net = parse_geojson(_cross())
    assert set(net.ways) == {"ns", "ew", "spur"}
    ns, ew = net.ways["ns"], net.ways["ew"]
    assert ns.road_class == "B" and ns.name == "North-South"
    assert ew.highway == "primary" and ew.road_class == ""
    assert ns.length == pytest.approx(400.0, abs=0.5) and ew.length == pytest.approx(400.0, abs=0.5)
    assert len(net.intersections) == 2  # the crossing, and the spur at ew's east end
    assert ns.junctions == pytest.approx((0.0, 200.0, 400.0), abs=0.3)
    assert ew.junctions == pytest.approx((0.0, 200.0, 400.0), abs=0.3)
    lat, lon = net.point("ns", 100.0)
    assert (lat - (48.0 - 100 / M_PER_DEG)) * M_PER_DEG == pytest.approx(0.0, abs=0.5)
    assert lon == pytest.approx(11.0)
    assert net.heading("ns", 50.0) == pytest.approx(0.0, abs=0.1)
    assert net.heading("ew", 50.0, -1) == pytest.approx(270.0, abs=0.1)
    # the polyline between two chainages, in the order asked for
    assert len(net.line("ew", 300.0, 100.0)) == 3 and net.line("ew", 300.0, 100.0)[0][1] > 11.0


def test_matching_uses_position_heading_and_tolerance():
    net = parse_geojson(_cross())
    m = net.match(48.0 + 50 / M_PER_DEG, 11.0 + 3 / (M_PER_DEG * math.cos(math.radians(48))), 10.0)
    assert m is not None and m.way == "ns" and m.direction == 1
    assert m.chainage == pytest.approx(250.0, abs=0.5)
    assert m.distance_m == pytest.approx(3.0, abs=0.3) and m.heading_diff_deg == pytest.approx(10.0, abs=0.2)
    # at the crossing the heading picks the way: west-bound is ew backwards
    m = net.match(48.0, 11.0, 265.0)
    assert m is not None and (m.way, m.direction) == ("ew", -1)
    assert m.chainage == pytest.approx(200.0, abs=0.5)
    assert net.match(48.0 + 50 / M_PER_DEG, 11.0, 45.0, max_heading_deg=30.0) is None  # no way runs that way
    assert net.match(48.0 + 50 / M_PER_DEG, 11.0 + 40 / M_PER_DEG, 0.0, tolerance_m=15.0) is None  # too far
    with pytest.raises(NetworkError, match="tolerance"):
        net.match(48.0, 11.0, 0.0, tolerance_m=100.0)


OSM = b"""<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6">
 <node id="1" lat="48.0" lon="11.0"/><node id="2" lat="48.001" lon="11.0"/>
 <node id="3" lat="48.002" lon="11.0"/><node id="4" lat="48.001" lon="11.0015"/>
 <way id="10"><nd ref="1"/><nd ref="2"/><nd ref="3"/><tag k="highway" v="residential"/>
  <tag k="name" v="Hauptstrasse"/><tag k="smoothness" v="bad"/></way>
 <way id="11"><nd ref="2"/><nd ref="4"/><tag k="highway" v="service"/></way>
 <way id="12"><nd ref="1"/><nd ref="4"/><tag k="building" v="yes"/></way>
</osm>"""


def test_osm_extract_highways_nodes_and_classes(tmp_path):
    net = parse_osm(OSM)
    assert set(net.ways) == {"10", "11"}  # the building is not a road
    assert net.ways["10"].name == "Hauptstrasse" and net.ways["10"].road_class == "D"
    assert net.intersections == {"2": ("10", "11")}
    assert net.ways["10"].junctions == pytest.approx((0.0, 111.2, 222.4), abs=0.3)
    p = tmp_path / "x.osm"
    p.write_bytes(OSM)
    assert set(load_network(p).ways) == {"10", "11"}


@pytest.mark.parametrize("data, match", [
    (b'<?xml version="1.0"?><!DOCTYPE osm [<!ENTITY a "aaaa">]><osm>&a;</osm>', "DOCTYPE"),
    (b"<osm><way id='5'><nd ref='9'/><nd ref='8'/><tag k='highway' v='x'/></way></osm>", "way '5'.*'nd ref'"),
    (b"<osm><node id='1' lat='95' lon='0'/></osm>", "node '1'.*'lat'"),
    (b"<osm><way", "not XML"),
    (b"<html/>", "expected <osm>"),
    (b"<osm></osm>", "no ways"),
])
def test_hostile_osm_is_refused_with_the_element_and_field(data, match):
    with pytest.raises(NetworkError, match=match):
        parse_osm(data, "t.osm")


@pytest.mark.parametrize("mutate, match", [
    (lambda fc: fc["features"][1]["geometry"].update(type="Polygon"),
     r"feature 1 \(id 'ew'\).*geometry.type"),
    (lambda fc: fc["features"][1]["geometry"]["coordinates"][1].__setitem__(1, 91.0),
     r"feature 1.*coordinates\[1\]"),
    (lambda fc: fc["features"][2]["properties"].update(id="ns"), r"feature 2.*'id' = 'ns' is used"),
    (lambda fc: fc["features"][2]["properties"].update(id="a b/c"), r"feature 2: field 'id'"),
    (lambda fc: fc["features"][0]["properties"].update(road_class="Z"), r"feature 0.*'road_class' = 'Z'"),
    (lambda fc: fc["features"][0]["geometry"].update(coordinates=[[11.0, 48.0], [11.0, 48.0]]),
     "two distinct points"),
    (lambda fc: fc["features"][0]["geometry"]["coordinates"][0].__setitem__(0, float("nan")), "coordinates"),
    (lambda fc: fc.update(features={"a": 1}), "'features'"),
])
def test_hostile_geojson_names_the_feature_and_field(mutate, match):
    fc = _cross()
    mutate(fc)
    with pytest.raises(NetworkError, match=match):
        parse_geojson(fc, "t.geojson")


def test_file_limits(tmp_path):
    p = tmp_path / "n.geojson"
    p.write_text(json.dumps(_cross()))
    with pytest.raises(NetworkError, match="over the limit"):
        load_network(p, NetworkLimits(max_bytes=100))
    with pytest.raises(NetworkError, match="points, over the limit"):
        load_network(p, NetworkLimits(max_points_per_way=2))
    with pytest.raises(NetworkError, match="not JSON"):
        (tmp_path / "bad.geojson").write_text("{")
        load_network(tmp_path / "bad.geojson")
    with pytest.raises(NetworkError, match="cannot be read"):
        load_network(tmp_path / "missing.geojson")
    with pytest.raises(NetworkError, match="more than 1000 m"):
        fc = _cross()
        fc["features"].append(_line("far", [[12.0, 48.0], [12.0, 48.001]]))
        parse_geojson(fc, limits=NetworkLimits(max_extent_m=1000.0))


def test_lane_roads_are_seeded_per_way_and_direction_and_continuous_at_junctions():
    net = load_network(DEMO)
    w = net.ways["kastanienstrasse"]
    c1, z1 = lane_profile(w, 1, 7)
    c2, z2 = lane_profile(w, 1, 7)
    cb, zb = lane_profile(w, -1, 7)
    # one road per lane, the same for every car
    assert np.array_equal(z1, z2) and not np.allclose(z1, zb[::-1])
    assert c1[0] == 0.0 and c1[-1] == pytest.approx(w.length) and cb[0] == pytest.approx(w.length)
    for j in w.junctions:  # pinned to zero at every junction: a route through an intersection sees no step
        assert abs(np.interp(j, c1, z1)) < 2e-4 and abs(np.interp(j, cb[::-1], zb[::-1])) < 2e-4
    assert np.std(z1) > 1e-3  # class D: centimetres


def test_legs_must_meet_at_intersections():
    net = load_network(DEMO)
    net.check_legs(parse_legs("lindenweg:0:300;kastanienstrasse:0:600"))
    with pytest.raises(NetworkError, match="must meet"):
        net.check_legs(parse_legs("lindenweg:0:200;kastanienstrasse:0:600"))
    with pytest.raises(NetworkError, match="outside the way"):
        net.check_legs(parse_legs("lindenweg:0:900"))
    with pytest.raises(NetworkError, match="no way"):
        net.check_legs(parse_legs("nowhere:0:100"))
    with pytest.raises(NetworkError, match="WAY:FROM_M:TO_M"):
        parse_legs("lindenweg:0")


# ---- the aggregator --------------------------------------------------------------------------
def _pass(way: str, direc: int, c0: float, iri: float = 3.0, dlat: float = 0.0) -> dict:
    lat0, lat1 = 48.0 + c0 / M_PER_DEG + dlat, 48.0 + (c0 + 100) / M_PER_DEG + dlat
    if direc < 0:
        lat0, lat1 = lat1, lat0
    return {"start": {"latitude": lat0, "longitude": 11.0}, "end": {"latitude": lat1, "longitude": 11.0},
            "iri": iri, "iri_sigma": 0.1, "road_class": "B", "confidence": 0.8, "gq_n0": 5e-5,
            "start_distance": 0.0, "end_distance": 100.0, "valid": True, "flags": [],
            "way": way, "direction": direc, "chainage_start": c0, "chainage_end": c0 + 100.0}


def test_aggregator_keys_network_passes_by_way_direction_and_chainage():
    agg = Aggregator()
    r1 = agg.ingest("a", 1, _pass("ns", 1, 100.0))
    # 30 m off: the same fixed segment
    r2 = agg.ingest("b", 2, _pass("ns", 1, 100.0, iri=4.0, dlat=30 / M_PER_DEG))
    r3 = agg.ingest("c", 3, _pass("ns", -1, 100.0))
    r4 = agg.ingest("d", 4, _pass("ns", 1, 200.0))
    assert (r1.key, r3.key, r4.key) == ("ns:+:100", "ns:-:100", "ns:+:200") and r2.key == r1.key
    assert agg.cells["ns:+:100"].passes == 2 and agg.cells["ns:+:100"].length_m == 100.0
    assert is_network_key("ns:+:100") and not is_network_key("u281z7j5k-060")
    assert network_key("a", -1, 99.6) == "a:-:100"
    with pytest.raises(ValueError):
        parse_segment_key(r1.key)  # an anchored-key parser does not take them
    # a pass without a network reference never joins a network segment: anchored behaviour
    plain = {k: v for k, v in _pass("ns", 1, 100.0).items() if k not in ("way", "direction", "chainage_start",
                                                                           "chainage_end")}
    r5 = agg.ingest("e", 5, plain)
    assert r5.status == "fused" and r5.key is not None and not is_network_key(r5.key)


@pytest.mark.parametrize("change, reason", [
    ({"way": None}, "without 'way'"),
    ({"direction": 0}, "'direction' = 0"),
    ({"direction": True}, "'direction' = True"),
    ({"way": "a/b"}, "'way' = 'a/b'"),
    ({"chainage_start": -5.0}, "'chainage_start' = -5.0"),
    ({"chainage_end": 100.0}, "chainage_end - chainage_start"),
])
def test_aggregator_rejects_a_bad_network_reference(change, reason):
    agg = Aggregator()
    r = agg.ingest("a", 1, {**_pass("ns", 1, 100.0), **change})
    assert r.status == "rejected" and r.code == "network" and reason in r.reason
    assert agg.stats()["rejected_by"] == {"network": 1}


def test_aggregator_with_a_network_takes_the_ways_geometry_and_knows_its_ways():
    net = parse_geojson(_cross())
    agg = Aggregator(network=net)
    r = agg.ingest("a", 1, _pass("ns", -1, 100.0, dlat=40 / M_PER_DEG))  # its own positions 40 m off
    cell = agg.cells[r.key]
    (lat_s, _), (lat_e, _) = net.point("ns", 200.0), net.point("ns", 100.0)
    assert cell.start_lat == pytest.approx(lat_s) and cell.end_lat == pytest.approx(lat_e)
    assert cell.heading == pytest.approx(180.0, abs=0.1)
    assert agg.ingest("a", 2, _pass("nowhere", 1, 0.0)).reason.endswith("no such way in the network")
    assert "beyond the end of way 'ns'" in agg.ingest("a", 3, _pass("ns", 1, 350.0)).reason


def test_contract_writes_the_network_fields_only_when_the_batch_has_them():
    from roadstream.kernels.segments import NETWORK_COLUMNS, SEGMENT_COLUMNS

    cols = {c: np.array([1.0]) for c in SEGMENT_COLUMNS}
    plain = json.loads(next(encode("segments", Batch(np.array([5]), cols)))[2])
    assert "way" not in plain and "chainage_start" not in plain
    net_cols = {**cols, **dict(zip(NETWORK_COLUMNS, (np.array([1.0]), np.array([-1.0]), np.array([200.0]),
                                                     np.array([300.0])), strict=True))}
    msg = json.loads(next(encode("segments", Batch(np.array([5]), net_cols, {"ways": ("a", "b")})))[2])
    got = (msg["way"], msg["direction"], msg["chainage_start"], msg["chainage_end"])
    assert got == ("b", -1, 200.0, 300.0)
    assert {k: msg[k] for k in plain} == plain  # the old fields as before


# ---- the segments stage on the network -------------------------------------------------------
LEGS = "lindenweg:0:300;kastanienstrasse:0:300"


def _drive_batch() -> Batch:
    from roadstream.scenarios import custom_scenario
    from roadstream.stages.synthetic import NetworkPath, simulate_path

    net = load_network(DEMO)
    d = simulate_path(custom_scenario("C:100", 50.0), NetworkPath(net, parse_legs(LEGS), 7), seed=4)
    tr = d.truth
    # linear between the 10 Hz fixes (as the resampler's grid), NaN before the first fix
    lat, lon = (np.interp(d.t_ns, d.gps_t_ns, d.gps[c]) for c in ("latitude", "longitude"))
    lat[d.t_ns < d.gps_t_ns[0]] = lon[d.t_ns < d.gps_t_ns[0]] = np.nan
    return Batch(d.t_ns, {"elevation": tr["elevation"], "sigma": np.full(d.t_ns.size, 1e-4),
                          "distance": tr["distance"], "speed": tr["speed"],
                          "stroke_rate": tr["vs"] - tr["vu"],
                          "latitude": lat, "longitude": lon, "gap": np.zeros(d.t_ns.size)})


_CACHE: dict[str, object] = {}


def _run(parts: list[Batch]) -> Batch:
    from roadstream.stages.segments import SegmentAnalysis

    s = SegmentAnalysis({"network": str(DEMO), "uncertainty_draws": 2})
    outs = [s.process({"in": b}).get("out") for b in parts]
    outs.append(s.flush().get("out"))
    return Batch.concat([o for o in outs if o is not None and len(o)])


def _reference() -> tuple[Batch, Batch]:
    if "ref" not in _CACHE:
        b = _drive_batch()
        _CACHE["drive"], _CACHE["ref"] = b, _run([b])
    return _CACHE["drive"], _CACHE["ref"]  # type: ignore[return-value]


def test_network_mode_cuts_the_fixed_bins_of_each_way():
    from roadstream.fleet.demo import truth_network

    _, ref = _reference()
    ways = ref.meta["ways"]
    keys = [network_key(ways[int(w)], int(r), c) for w, r, c in
            zip(ref["way_index"], ref["direction"], ref["chainage_start"], strict=True)]
    assert keys == [f"{w}:+:{c}" for w in ("lindenweg", "kastanienstrasse") for c in (0, 100, 200)]
    assert np.all(ref["flags"] == 0)
    # complete bins: covered to within 1 m (the drive ends at the last intersection, GPS-fused to ~0.5 m)
    assert np.allclose(ref["chainage_end"] - ref["chainage_start"], 100.0, atol=1.0)
    assert np.all(np.diff(ref.t_ns) > 0)
    # each cut at the bin's chainage: the odometer length is the chainage length, the positions are on the way
    length = ref["chainage_end"] - ref["chainage_start"]
    assert np.allclose(ref["end_distance"] - ref["start_distance"], length)
    assert ref["start_distance"][3] == pytest.approx(300.0, abs=0.5)  # the turn at the intersection
    net = load_network(DEMO)
    lat, lon = net.point("kastanienstrasse", 100.0)
    assert ref["start_lat"][4] == pytest.approx(lat, abs=1e-9) and ref["start_lon"][4] == pytest.approx(lon)
    # on the true road, the IRI is the truth's IRI of the same 100 m (the 100 Hz rows smooth ~1 % away)
    truth = truth_network(net, 7)
    err = [abs(i - truth[k].iri) / truth[k].iri for i, k in zip(ref["iri"], keys, strict=True)]
    assert max(err) < 0.03


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


def _same(a: Batch, b: Batch) -> bool:
    return (a.columns == b.columns and np.array_equal(a.t_ns, b.t_ns) and a.meta == b.meta
            and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a.columns))


def _split(b: Batch, cuts: list[int]) -> list[Batch]:
    edges = [0, *sorted(set(c for c in cuts if 0 < c < len(b))), len(b)]
    return [b.slice(x, y) for x, y in zip(edges[:-1], edges[1:], strict=True)]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(min_value=1, max_value=4400), min_size=0, max_size=40))
def test_network_mode_chunked_equals_one_pass(cuts):
    drive, ref = _reference()
    assert _same(_run(_split(drive, cuts)), ref)


def test_network_mode_small_batches_and_a_resume_equal_one_pass():
    from roadstream.stages.segments import SegmentAnalysis

    drive, ref = _reference()
    assert _same(_run(_split(drive, list(range(3, len(drive), 3)))), ref)
    # a snapshot taken mid-visit resumes to the same rows
    s = SegmentAnalysis({"network": str(DEMO), "uncertainty_draws": 2})
    first = s.process({"in": drive.slice(0, 1900)}).get("out")
    snap = s.snapshot()
    assert SegmentAnalysis.can_resume(snap, s.params)
    assert not SegmentAnalysis.can_resume(snap, SegmentAnalysis({"uncertainty_draws": 2}).params)
    t = SegmentAnalysis({"network": str(DEMO), "uncertainty_draws": 2}, resume_state=snap)
    rest = [t.process({"in": drive.slice(1900, len(drive))}).get("out"), t.flush().get("out")]
    assert _same(Batch.concat([o for o in [first, *rest] if o is not None and len(o)]), ref)
