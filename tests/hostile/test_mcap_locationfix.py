"""GPS output against foxglove.LocationFix (issue 13, item 2): a missing GPS value was written as null, which
the schema does not allow, and the bundled schema lacked fields of the official one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from roadstream.core.batch import Batch
from roadstream.io.mcap_io import iter_json_messages
from roadstream.io.schemas import load_schema, validator


def test_bundled_location_fix_is_the_official_schema() -> None:
    s = load_schema("foxglove.LocationFix")
    assert s["title"] == "foxglove.LocationFix"
    assert s["required"] == ["timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
                             "position_covariance_type"]
    for name in ("heading", "velocity", "color", "metadata"):  # fields the old copy lacked
        assert name in s["properties"], name
    assert s["properties"]["color"]["required"] == ["r", "g", "b", "a"]


def _gps(n: int = 80) -> Batch:
    lat = np.linspace(48.1, 48.2, n)
    lon = np.linspace(11.5, 11.6, n)
    alt = np.full(n, 520.0)
    lat[3] = np.nan  # no fix
    lon[5] = np.nan
    alt[7] = np.nan  # a fix without altitude
    return Batch(np.arange(n, dtype=np.int64) * 100_000_000, {"latitude": lat, "longitude": lon, "altitude": alt})


def test_sink_writes_only_valid_location_fixes(tmp_path: Path) -> None:
    from roadstream.stages.mcap_sink import McapSink

    v = validator("foxglove.LocationFix")
    for n in (10, 80):  # the row-by-row and the batch paths
        path = tmp_path / f"gps{n}.mcap"
        sink = McapSink({"path": str(path)})
        sink.open()
        sink.process({"gps": _gps(n)})
        sink.flush()
        sink.close()
        msgs = [m for _t, _ts, m in iter_json_messages(path, ["/vehicle/gps"])]
        assert len(msgs) == n - 2 and sink.gps_omitted == 2
        for m in msgs:
            errors = [e.message for e in v.iter_errors(m)]
            assert not errors, (m, errors)
        assert [m["altitude"] for m in msgs][5] == 0.0  # row 7, after the two left out


def test_simulated_drive_gps_is_valid_with_missing_values(tmp_path: Path) -> None:
    from roadstream.io.drive_mcap import write_drive
    from roadstream.scenarios import get_scenario, simulate

    d = simulate(get_scenario("P1"), seed=2, duration_s=3.0)
    d.gps["latitude"][2] = np.nan
    d.gps["altitude"][4] = np.nan
    path = tmp_path / "d.mcap"
    write_drive(d, path)
    v = validator("foxglove.LocationFix")
    msgs = [m for _t, _ts, m in iter_json_messages(path, ["/vehicle/gps"])]
    assert len(msgs) == d.gps_t_ns.size - 1
    for m in msgs:
        assert not list(v.iter_errors(m)), m
        json.dumps(m, allow_nan=False)
