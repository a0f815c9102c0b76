"""Write a simulated :class:`~roadstream.scenarios.Drive` as an MCAP file of the v1 input contract.

Topics: ``/vehicle/suspension`` (roadstream.Suspension, 100 Hz), ``/vehicle/speed``
(roadstream.Speed, 50 Hz), ``/vehicle/gps`` (foxglove.LocationFix, 10 Hz) and, for
simulations only, ``/truth/road`` (roadstream.TruthRoad, at the suspension instants).
The file's metadata record ``roadstream.simulation`` holds the scenario, seed and vehicles.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from .mcap_io import McapJsonWriter

if TYPE_CHECKING:
    from ..scenarios import Drive

__all__ = ["TOPICS", "write_drive", "drive_metadata"]

TOPICS = {
    "/vehicle/suspension": "roadstream.Suspension",
    "/vehicle/speed": "roadstream.Speed",
    "/vehicle/gps": "foxglove.LocationFix",
    "/truth/road": "roadstream.TruthRoad",
}


def drive_metadata(drive: "Drive") -> dict[str, str]:
    sc = drive.scenario
    return {
        "scenario": sc.name,
        "description": sc.description,
        "seed": str(drive.seed),
        "noise_sigma": repr(sc.noise_sigma),
        "twin": str(sc.twin).lower(),
        "truth_vehicle": json.dumps(drive.truth_vehicle.to_dict()),
        "vehicle": json.dumps(drive.vehicle.to_dict()),
    }


def write_drive(drive: "Drive", path: str | Path, *, truth: bool = True, deflection: bool = True) -> int:
    """Write ``drive`` to ``path``; returns the number of messages written."""
    with McapJsonWriter(path, metadata={"roadstream.simulation": drive_metadata(drive)}) as w:
        write_drive_to(w, drive, truth=truth, deflection=deflection)
        return w.messages_written


def write_drive_to(w: McapJsonWriter, drive: "Drive", *, truth: bool = True, deflection: bool = True) -> None:
    # interleave by time so a reader that streams in file order sees log_time order
    susp_cols = {k: drive.suspension[k] for k in ("acc_sprung", "acc_unsprung")}
    if deflection:
        susp_cols["deflection"] = drive.suspension["deflection"]
    events: list[tuple[int, int, str, str, bytes]] = []
    names = list(susp_cols)
    cols = [susp_cols[n].tolist() for n in names]
    for i, t in enumerate(drive.t_ns.tolist()):
        events.append((t, 0, "/vehicle/suspension", TOPICS["/vehicle/suspension"],
                       json.dumps({n: c[i] for n, c in zip(names, cols, strict=True)}).encode()))
    if truth:
        tr = drive.truth
        el, di, gq, cl = tr["elevation"].tolist(), tr["distance"].tolist(), tr["gq_n0"].tolist(), list(tr["road_class"])
        for i, t in enumerate(drive.t_ns.tolist()):
            g = gq[i]
            events.append((t, 1, "/truth/road", TOPICS["/truth/road"], json.dumps(
                {"elevation": el[i], "distance": di[i], "road_class": str(cl[i]),
                 "gq_n0": None if g != g else g}).encode()))
    for t, v in zip(drive.speed_t_ns.tolist(), drive.speed.tolist(), strict=True):
        events.append((t, 2, "/vehicle/speed", TOPICS["/vehicle/speed"], json.dumps({"speed": v}).encode()))
    cov = [2.25, 0.0, 0.0, 0.0, 2.25, 0.0, 0.0, 0.0, 9.0]
    g = drive.gps
    for t, la, lo, al in zip(drive.gps_t_ns.tolist(), g["latitude"].tolist(), g["longitude"].tolist(),
                             g["altitude"].tolist(), strict=True):
        # foxglove.LocationFix requires numbers: a fix without a position is left out; without an altitude
        # it is written with altitude 0 and covariance type 0 (unknown), as the sink writes one
        if not (math.isfinite(la) and math.isfinite(lo)):
            continue
        known = math.isfinite(al)
        events.append((t, 3, "/vehicle/gps", TOPICS["/vehicle/gps"], json.dumps({
            "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": "gps",
            "latitude": la, "longitude": lo, "altitude": al if known else 0.0,
            "position_covariance": cov if known else [0.0] * 9, "position_covariance_type": 2 if known else 0},
            allow_nan=False).encode()))
    events.sort(key=lambda e: (e[0], e[1]))
    for t, _k, topic, schema, data in events:
        w.write_encoded(topic, schema, t, data)
