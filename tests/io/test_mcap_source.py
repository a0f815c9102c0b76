"""MCAP source: v1 round trip, field mappings (JSON, ros2msg), log_time order, chunking."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from roadstream.io.inputs import InputError, IssueKind, SensorStreams, open_recording
from roadstream.io.mcap_io import McapJsonWriter
from roadstream.io.mcap_source import McapMapping, McapSource, available_decoders
from roadstream.scenarios import Drive, get_scenario, simulate


@lru_cache(maxsize=1)
def drive() -> Drive:
    return simulate(get_scenario("P2"), seed=1, duration_s=5)


def write_v1(path: Path, d: Drive, chunk_size: int = 4096) -> None:
    with McapJsonWriter(path, chunk_size=chunk_size) as w:
        w.write_columns("/vehicle/suspension", "roadstream.Suspension", d.t_ns, d.suspension)
        w.write_columns("/vehicle/speed", "roadstream.Speed", d.speed_t_ns, {"speed": d.speed})
        w.write_columns("/vehicle/gps", "foxglove.LocationFix", d.gps_t_ns, d.gps)


def assert_bit_identical(s: SensorStreams, d: Drive) -> None:
    assert np.array_equal(s.suspension.t_ns, d.t_ns)
    for c in ("acc_sprung", "acc_unsprung", "deflection"):
        assert np.array_equal(s.suspension[c], d.suspension[c])
    assert np.array_equal(s.speed.t_ns, d.speed_t_ns) and np.array_equal(s.speed["speed"], d.speed)
    assert np.array_equal(s.gps.t_ns, d.gps_t_ns)
    for c in ("latitude", "longitude", "altitude"):
        assert np.array_equal(s.gps[c], d.gps[c])


def test_v1_round_trip_bit_identical(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_v1(path, drive())
    reader = open_recording(path)
    assert isinstance(reader, McapSource)
    s = reader.read()
    assert s.counts == {}, s.summary()
    assert_bit_identical(s, drive())


def test_chunked_equals_whole(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_v1(path, drive(), chunk_size=2048)
    whole = McapSource(path).read()
    chunks = list(McapSource(path, chunk_size=41).chunks())
    assert len(chunks) > 10
    joined = SensorStreams.concat(chunks)
    for ch in ("suspension", "speed", "gps"):
        assert joined.channel(ch).equals(whole.channel(ch))


def test_log_time_order_across_and_within_chunks(tmp_path: Path) -> None:
    d = drive()
    path = tmp_path / "shuffled.mcap"
    order = np.random.default_rng(3).permutation(d.t_ns.size)
    with McapJsonWriter(path, chunk_size=1024) as w:
        w.write_columns("/vehicle/speed", "roadstream.Speed", d.speed_t_ns, {"speed": d.speed})
        w.write_columns("/vehicle/suspension", "roadstream.Suspension", d.t_ns[order],
                        {k: v[order] for k, v in d.suspension.items()})
        w.write_columns("/vehicle/gps", "foxglove.LocationFix", d.gps_t_ns, d.gps)
    s = McapSource(path).read()
    assert s.counts == {}, s.summary()  # nothing out of order once merged by log_time
    assert_bit_identical(s, d)


def write_imu(path: Path, d: Drive) -> None:
    """A Foxglove-style recording: two IMUs with gravity in z, odometry in km/h, no deflection."""
    with McapJsonWriter(path, chunk_size=4096) as w:
        for topic, col in (("/imu/body", "acc_sprung"), ("/imu/wheel", "acc_unsprung")):
            for t, a in zip(d.t_ns.tolist(), d.suspension[col].tolist(), strict=True):
                msg = {"linear_acceleration": {"x": 0.0, "y": 0.0, "z": a + 9.80665}}
                w.write_encoded(topic, "roadstream.Speed", t, json.dumps(msg).encode())  # schema name irrelevant
        for t, v in zip(d.speed_t_ns.tolist(), d.speed.tolist(), strict=True):
            w.write_encoded("/odom", "roadstream.Speed", t, json.dumps({"twist": {"linear": [v * 3.6, 0, 0]}}).encode())


def test_mapping_other_topics_and_fields(tmp_path: Path) -> None:
    d = drive()
    path = tmp_path / "imu.mcap"
    write_imu(path, d)
    mapping = {
        "acc_sprung": {"topic": "/imu/body", "field": "linear_acceleration.z", "offset": -9.80665},
        "acc_unsprung": {"topic": "/imu/wheel", "field": "linear_acceleration.z", "offset": -9.80665},
        "deflection": None,
        "speed": {"topic": "/odom", "field": "twist.linear.0", "scale": 1 / 3.6},
        "latitude": None, "longitude": None, "altitude": None,
    }
    s = open_recording(path, mapping=mapping).read()
    assert s.counts == {}, s.summary()
    assert np.array_equal(s.suspension.t_ns, d.t_ns)
    np.testing.assert_allclose(s.suspension["acc_sprung"], d.suspension["acc_sprung"], atol=1e-12)
    np.testing.assert_allclose(s.suspension["acc_unsprung"], d.suspension["acc_unsprung"], atol=1e-12)
    assert np.isnan(s.suspension["deflection"]).all()
    np.testing.assert_allclose(s.speed["speed"], d.speed, rtol=1e-14)


def test_missing_mapped_topic_lists_the_topics(tmp_path: Path) -> None:
    path = tmp_path / "imu.mcap"
    write_imu(path, drive())
    s = McapSource(path).read()  # the v1 mapping on a file without v1 topics
    assert s.count(IssueKind.MISSING_TOPIC) == 3
    msg = next(i.message for i in s.issues if i.kind is IssueKind.MISSING_TOPIC)
    assert "/vehicle/" in msg and "/imu/body" in msg


def test_bad_mappings_are_config_errors() -> None:
    with pytest.raises(InputError, match="unknown field"):
        McapMapping.from_dict({"acc_z": {"topic": "/a", "field": "z"}})
    with pytest.raises(InputError, match="expected"):
        McapMapping.from_dict({"acc_sprung": "/imu/body.z"})
    with pytest.raises(InputError, match="unknown keys"):
        McapMapping.from_dict({"acc_sprung": {"topic": "/a", "field": "z", "gain": 2}})


ROS2_IMU = """geometry_msgs/Vector3 linear_acceleration
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


@pytest.mark.skipif("ros2msg" not in available_decoders(), reason="mcap-ros2-support not installed")
def test_ros2msg_recording(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer

    d = drive()
    path = tmp_path / "ros2.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        schema = w.register_msgdef("sensor_msgs/msg/ImuLite", ROS2_IMU)
        for t, a, u in zip(d.t_ns.tolist(), d.suspension["acc_sprung"].tolist(), d.suspension["acc_unsprung"].tolist(),
                           strict=True):
            w.write_message("/imu/body", schema, {"linear_acceleration": {"x": 0.0, "y": 0.0, "z": a}}, log_time=t,
                            publish_time=t)
            w.write_message("/imu/wheel", schema, {"linear_acceleration": {"x": 0.0, "y": 0.0, "z": u}}, log_time=t,
                            publish_time=t)
        w.finish()
    mapping = {"acc_sprung": {"topic": "/imu/body", "field": "linear_acceleration.z"},
               "acc_unsprung": {"topic": "/imu/wheel", "field": "linear_acceleration.z"}, "deflection": None}
    s = McapSource(path, McapMapping.from_dict(mapping)).read()
    assert np.array_equal(s.suspension.t_ns, d.t_ns)
    assert np.array_equal(s.suspension["acc_sprung"], d.suspension["acc_sprung"])
    assert np.array_equal(s.suspension["acc_unsprung"], d.suspension["acc_unsprung"])
    assert s.count(IssueKind.MISSING_TOPIC) == 2  # no speed, no gps in this file
