"""A graph split over a Zenoh link: two processes give exactly what one process gives.

``config/split_vehicle.yaml`` and ``config/split_cloud.yaml`` are the two halves; joined
back (each consumer of ``link_in.<port>`` fed from what fed ``link_out.<port>``) they are
the single-process graph. The halves run as two ``roadstream run`` processes on loopback.
"""

from __future__ import annotations

import copy
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from roadstream.core.batch import Batch
from roadstream.core.errors import StageError
from roadstream.core.graph import ZenohSettings, compile_graph, parse_graph
from roadstream.core.runtime import Runtime
from roadstream.core.stage import StageContext
from roadstream.io.zenoh_codec import encode_frame
from roadstream.io.zenoh_session import SharedSession, open_session
from roadstream.io.zenoh_session import free_loopback_port as free_port
from roadstream.stages.zenoh_link import ZenohLinkIn, ZenohLinkOut, link_key

zenoh = pytest.importorskip("zenoh")

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config"
DURATION_S = 12.0  # one full 100 m segment and a short one at 10 m/s




def load(name: str) -> dict[str, Any]:
    return yaml.safe_load((CONFIG / name).read_text())


def stage(graph: dict[str, Any], plugin: str) -> dict[str, Any]:
    (found,) = [s for s in graph["stages"] if s["plugin"] == plugin]
    return found


def halves(tmp_path: Path, port: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """The shipped halves, made hermetic for the test: a free port, files under tmp_path."""
    vehicle, cloud = load("split_vehicle.yaml"), load("split_cloud.yaml")
    for g in (vehicle, cloud):
        g["vehicle"]["params"] = str(CONFIG / g["vehicle"]["params"])
        assert g["zenoh"]["scouting_multicast"] is False
    assert vehicle["zenoh"]["connect"] and cloud["zenoh"]["listen"]
    vehicle["zenoh"]["connect"] = [f"tcp/127.0.0.1:{port}"]
    cloud["zenoh"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    vehicle["zenoh"]["status_period_s"] = 0  # keep the comparison to the data path
    stage(vehicle, "synthetic")["params"]["duration_s"] = DURATION_S
    stage(cloud, "mcap_sink")["params"]["path"] = str(tmp_path / "split.mcap")
    return vehicle, cloud


def join(vehicle: dict[str, Any], cloud: dict[str, Any]) -> dict[str, Any]:
    """The single-process graph the two halves are: the link edge replaced by direct edges."""
    out_stage, in_stage = stage(vehicle, "zenoh_link_out"), stage(cloud, "zenoh_link_in")
    feeds = {port: (src if isinstance(src, str) else src["from"]) for port, src in out_stage["inputs"].items()}
    stages = [s for s in vehicle["stages"] if s is not out_stage]
    for s in cloud["stages"]:
        if s is in_stage:
            continue
        s = copy.deepcopy(s)
        for port, src in list((s.get("inputs") or {}).items()):
            name = src if isinstance(src, str) else src["from"]
            sid, _, p = name.partition(".")
            if sid == in_stage["id"]:
                s["inputs"][port] = feeds[p]
        stages.append(s)
    single = {k: v for k, v in vehicle.items() if k not in ("zenoh", "stages")}
    single["stages"] = stages
    return single


def mcap_messages(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, int, bytes]]] = {}
    with open(path, "rb") as fh:
        for _schema, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, m.publish_time, m.data))
    return out


def wait_listening(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"the cloud half exited early: {proc.communicate()[1]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise AssertionError(f"the cloud half did not listen on port {port} within {timeout} s")


def test_two_process_split_graph_equals_the_single_process_graph(tmp_path):
    port = free_port()
    vehicle, cloud = halves(tmp_path, port)
    single = join(vehicle, cloud)
    stage(single, "mcap_sink")["params"]["path"] = str(tmp_path / "single.mcap")
    for name, g in (("vehicle.yaml", vehicle), ("cloud.yaml", cloud), ("single.yaml", single)):
        (tmp_path / name).write_text(yaml.safe_dump(g, sort_keys=False))

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    run = [sys.executable, "-m", "roadstream", "run"]
    cloud_proc = subprocess.Popen(run + [str(tmp_path / "cloud.yaml")], cwd=REPO, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    veh_proc = None
    try:
        # while the cloud half starts: the same graph in one process (in this one)
        summary = Runtime(compile_graph(parse_graph(single, tmp_path))).run()
        # the vehicle half connects once the cloud half listens (no connect retry to wait out)
        wait_listening(port, cloud_proc)
        veh_proc = subprocess.Popen(run + [str(tmp_path / "vehicle.yaml")], cwd=REPO, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, veh_err = veh_proc.communicate(timeout=60)
        _, cloud_err = cloud_proc.communicate(timeout=60)
    finally:
        for proc in (veh_proc, cloud_proc):
            if proc is not None and proc.poll() is None:
                proc.kill()
    assert summary.ok and summary.reason == "end_of_stream"
    assert veh_proc.returncode == 0, veh_err
    assert cloud_proc.returncode == 0, cloud_err
    assert "did not confirm" not in veh_err, veh_err  # the cloud half got the end frame

    one, two = mcap_messages(tmp_path / "single.mcap"), mcap_messages(tmp_path / "split.mcap")
    assert set(one) >= {"/estimate/road", "/estimate/narx", "/estimate/pasckf", "/segments", "/vehicle/suspension",
                        "/vehicle/speed", "/vehicle/gps", "/truth/road"}
    assert set(two) == set(one)
    for topic in one:
        assert len(two[topic]) == len(one[topic]), topic
        assert two[topic] == one[topic], topic  # bit-identical: same times, same bytes, same order
    assert len(one["/segments"]) == 2 and len(one["/vehicle/suspension"]) == int(DURATION_S * 100) + 1


# ---- the link's guarantees, in one process --------------------------------------------------------
def make_link_in(shared: SharedSession, **params: Any) -> ZenohLinkIn:
    return ZenohLinkIn({"ports": {"out": "any"}, "name": "t", **params},
                       context=StageContext(stage_id="link_in", vehicle_id="car3", zenoh_provider=shared))


def batch(i: int) -> Batch:
    return Batch(np.array([i * 10]), {"x": np.array([float(i)])})


def collect(link: ZenohLinkIn, timeout: float = 10.0) -> list[Batch]:
    got: list[Batch] = []
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        out = link.poll()
        if out is None:
            return got
        if out:
            got.append(out["out"])
        else:
            time.sleep(0.002)
    raise AssertionError("the link did not end")


def test_link_in_detects_lost_and_repeated_frames_and_ends_on_the_end_frame(caplog):
    port = free_port()
    shared = SharedSession(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    link = make_link_in(shared)
    car = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        link.open()
        pub = car.declare_publisher(link_key("car3", "t"), congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.01)
        for seq in (0, 1, 1, 3, 4):  # 2 is lost, 1 repeats
            pub.put(encode_frame(seq, {"out": batch(seq)}))
        pub.put(b"not a frame")
        pub.put(encode_frame(5, {}, eos=True))
        got = collect(link)
    finally:
        link.close()
        car.close()
        shared.close()
    assert [int(b["x"][0]) for b in got] == [0, 1, 3, 4]
    assert link.stats == {"frames": 4, "lost": 1, "duplicates": 1, "malformed": 1}
    assert link.end_reason == "end_of_stream" and link.snapshot().state.next_seq == 5
    assert "1 frame(s) lost on roadstream/@v1/vehicle/car3/link/t: expected frame 2, got 3" in caplog.text


def test_link_in_on_gap_fail_stops_with_the_key_and_the_numbers():
    port = free_port()
    shared = SharedSession(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    link = make_link_in(shared, on_gap="fail")
    car = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        link.open()
        pub = car.declare_publisher(link_key("car3", "t"))
        t_end = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.01)
        pub.put(encode_frame(7, {"out": batch(7)}))
        with pytest.raises(StageError, match=r"7 frame\(s\) lost .*link/t: expected frame 0, got 7"):
            collect(link)
    finally:
        link.close()
        car.close()
        shared.close()


def test_link_out_without_a_receiver_fails_on_open_and_link_in_needs_ports():
    port = free_port()
    shared = SharedSession(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    out = ZenohLinkOut({"name": "t", "wait_for_subscriber_s": 0.2},
                       context=StageContext(stage_id="link_out", vehicle_id="car3", zenoh_provider=shared))
    try:
        with pytest.raises(StageError, match=r"no receiver subscribed to roadstream/@v1/vehicle/car3/link/t"):
            out.open()
    finally:
        out.close()
        shared.close()
    from roadstream.core.errors import ParamError

    with pytest.raises(ParamError, match="'ports' is empty"):
        ZenohLinkIn({})


def test_link_out_resumes_its_sequence_number_after_a_hot_swap():
    out = ZenohLinkOut({"name": "t"})
    out.seq = 12
    assert ZenohLinkOut({"name": "t", "linger_s": 1.0}, resume_state=out.snapshot()).seq == 12
