"""Valid MCAP files whose summary holds no channel copies (the mcap library's ``repeat_channels=False``).

``report`` and the batch replay read them through :func:`roadstream.io.mcap_io.iter_json_messages` /
:func:`topics_of`, which crashed with KeyError (or saw no channels) on them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from roadstream.io.mcap_io import iter_json_messages, read_columns, topics_of
from roadstream.scenarios import get_scenario, simulate


def _write(path: Path, *, segments: bool = False) -> Path:
    from mcap.writer import Writer

    d = simulate(get_scenario("P1"), seed=3, duration_s=40.0)
    with open(path, "wb") as fh:
        w = Writer(fh, repeat_channels=False, repeat_schemas=False, chunk_size=4096)
        w.start()
        w.add_metadata("roadstream.graph", {"vehicle_id": "car-7"})
        sid = w.register_schema("roadstream.TruthRoad", "jsonschema", b"{}")
        eid = w.register_schema("roadstream.RoadEstimate", "jsonschema", b"{}")
        truth = w.register_channel("/truth/road", "json", sid)
        est = w.register_channel("/estimate/road", "json", eid)
        el, di = d.truth["elevation"].tolist(), d.truth["distance"].tolist()
        for i, t in enumerate(d.t_ns.tolist()):
            w.add_message(truth, log_time=t, publish_time=t, data=json.dumps(
                {"elevation": el[i], "distance": di[i], "road_class": "A", "gq_n0": None}).encode())
            w.add_message(est, log_time=t, publish_time=t, data=json.dumps(
                {"elevation": el[i] * 0.9, "sigma": 0.001, "source": "fused", "road_class": "A",
                 "distance": di[i]}).encode())
        if segments:
            gid = w.register_schema("roadstream.Segment", "jsonschema", b"{}")
            seg = w.register_channel("/segments", "json", gid)
            t = int(d.t_ns[-1])
            w.add_message(seg, log_time=t, publish_time=t, data=json.dumps(
                {"start_distance": 0.0, "end_distance": 100.0, "iri": 1.5, "road_class": "A", "valid": True,
                 "start": {"latitude": 48.1, "longitude": 11.5}, "end": {"latitude": 48.101, "longitude": 11.5},
                 "samples": 100, "confidence": 0.9, "flags": [], "events": []}).encode())
        w.finish()
    return path


def test_mcap_summary_without_channels_reads(tmp_path: Path) -> None:
    path = _write(tmp_path / "nochan.mcap")
    assert topics_of(path) == {"/truth/road": "roadstream.TruthRoad", "/estimate/road": "roadstream.RoadEstimate"}
    msgs = list(iter_json_messages(path, ["/estimate/road"]))
    assert len(msgs) == 4001 and all(tp == "/estimate/road" for tp, _t, _m in msgs)
    times = [t for _tp, t, _m in msgs]
    assert times == sorted(times)
    cols = read_columns(path, "/truth/road", ["elevation", "distance"])
    assert cols["t_ns"].size == 4001 and np.isfinite(cols["elevation"]).all()


def test_report_on_a_summary_without_channels(tmp_path: Path) -> None:
    from roadstream.report import write_report

    path = _write(tmp_path / "nochan.mcap")
    text = write_report(path, tmp_path / "report")
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert "/estimate/road" in metrics["estimates"], text


def test_batch_replay_segments_from_a_summary_without_channels(tmp_path: Path) -> None:
    from roadstream.fleet.batch_replay import run_job

    path = _write(tmp_path / "nochan.mcap", segments=True)
    res = run_job(str(path))
    assert res.ok, res.error
    assert len(res.items) == 1 and res.items[0][0] == "car-7" and res.items[0][2]["iri"] == 1.5
