"""GeoJSON sink (file + foxglove.GeoJSON MCAP channel), the stand-in stage, the offline PNG."""

from __future__ import annotations

import json

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.graph import compile_graph, parse_graph
from roadstream.core.runtime import Runtime
from roadstream.fleet.geojson import FOXGLOVE_TOPIC, iso_time
from roadstream.fleet.mapplot import plot_map
from roadstream.fleet.standin import TruthStandin
from roadstream.io.mcap_io import iter_json_messages, topics_of
from roadstream.io.schemas import validator


def test_geojson_sink_writes_a_feature_per_segment_and_a_foxglove_channel(tmp_path):
    g = {"version": 1, "clock": "fast", "vehicle": {"id": "carX"}, "stages": [
        {"id": "car", "plugin": "synthetic", "params": {"route": "B:250", "speed_kmh": 50, "seed": 3}},
        {"id": "grid", "plugin": "resampler",
         "inputs": {"suspension": "car.suspension", "speed": "car.speed", "gps": "car.gps"}},
        {"id": "est", "plugin": "truth_standin", "inputs": {"in": "grid.out", "truth": "car.truth"}},
        {"id": "seg", "plugin": "segments", "inputs": {"in": "est.out"}},
        {"id": "map", "plugin": "geojson_sink", "params": {"path": "out/car.geojson", "mcap_path": "out/car.mcap"},
         "inputs": {"segments": "seg.out"}}]}
    Runtime(compile_graph(parse_graph(g, base_dir=tmp_path))).run()
    fc = json.loads((tmp_path / "out" / "car.geojson").read_text())
    assert fc["vehicle"] == "carX" and len(fc["features"]) >= 2
    for f in fc["features"]:
        p = f["properties"]
        assert {"iri", "road_class", "confidence", "passes", "time", "style"} <= set(p)
        assert p["passes"] == 1 and p["vehicle"] == "carX"
    mcap = tmp_path / "out" / "car.mcap"
    assert topics_of(mcap) == {FOXGLOVE_TOPIC: "foxglove.GeoJSON"}
    msgs = [m for _t, _ts, m in iter_json_messages(mcap)]
    v = validator("foxglove.GeoJSON")
    for m in msgs:
        v.validate(m)
    assert len(json.loads(msgs[-1]["geojson"])["features"]) == len(fc["features"])


def test_standin_chunked_equals_one_pass_and_error_depends_on_distance_only():
    ex = TruthStandin.example_input()
    whole = TruthStandin({"seed": 3}).process(ex)["out"]
    s = TruthStandin({"seed": 3})
    parts = []
    n = len(ex["in"])
    for a, b in [(0, 7), (7, 150), (150, n)]:
        tb = b if b < n else len(ex["truth"])
        out = s.process({"in": ex["in"].slice(a, b), "truth": ex["truth"].slice(a, tb)})
        parts += [out["out"]] if out else []
    tail = s.flush()
    parts += [tail["out"]] if tail else []
    joined = Batch.concat(parts)
    assert joined.equals(whole)
    err = whole["elevation"] - np.interp(whole.t_ns, ex["truth"].t_ns, ex["truth"]["elevation"])
    assert 0 < np.std(err) < 0.01


def test_iso_time_and_png(tmp_path):
    assert iso_time(1_500_000_000_123_000_000) == "2017-07-14T02:40:00.123Z"
    cells = [{"start": {"latitude": 48.0, "longitude": 11.0}, "end": {"latitude": 48.0009, "longitude": 11.0},
              "iri": 3.0, "passes": 2}]
    assert plot_map(cells, tmp_path / "m.png").stat().st_size > 5000
    assert plot_map([], tmp_path / "empty.png").exists()
