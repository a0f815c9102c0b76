"""Test helpers (imported as graph_helpers): the main job's graph (config/live.yaml) set up for a test run."""

from __future__ import annotations

from pathlib import Path

import yaml

from roadstream.io.zenoh_session import free_loopback_port as free_port

REPO = Path(__file__).resolve().parents[1]


def run_stage(st, b, sizes=None):
    """Feed ``b`` to an opened one-port stage (in pieces of ``sizes``), flush it, return all output concatenated."""
    from roadstream.core.batch import Batch

    parts, i = [], 0
    for k in sizes or [len(b)]:
        parts.append(st.process({"in": b.slice(i, i + k)}).get("out"))
        i += k
    parts.append(st.flush().get("out"))
    return Batch.concat([p for p in parts if p is not None])




def write_live_graph(directory: Path, duration_s: float, mcap: Path, zenoh: bool = False) -> Path:
    """config/live.yaml, fast clock, ``duration_s`` of drive, recorded to ``mcap``; Zenoh on a free
    loopback port when ``zenoh``, else without the Zenoh sink and session."""
    g = yaml.safe_load((REPO / "config" / "live.yaml").read_text())
    g["vehicle"]["params"] = str(REPO / "config" / "vehicle.yaml")
    g["clock"] = "fast"
    if zenoh:
        g["zenoh"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    else:
        g.pop("zenoh")
        g["stages"] = [s for s in g["stages"] if s["plugin"] != "zenoh_sink"]
    for st in g["stages"]:
        if st["id"] == "vehicle":
            st["params"]["duration_s"] = duration_s
        if st["id"] == "record":
            st["params"]["path"] = str(mcap)
    path = directory / "live.yaml"
    path.write_text(yaml.safe_dump(g, sort_keys=False))
    return path
