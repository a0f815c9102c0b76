"""The v1 message contract: columnar batches <-> JSON messages on named topics.

One place says which topic each stream goes to and how a row becomes a message, so the
MCAP sink, the Zenoh sink and the readers agree (docs/messages.md documents the result).

Port kind -> topics:

* ``suspension`` -> ``/vehicle/suspension``; ``speed`` -> ``/vehicle/speed``;
  ``gps`` -> ``/vehicle/gps``; ``truth`` -> ``/truth/road``
* ``estimate`` (the chain's enriched 100 Hz stream) -> ``/estimate/road`` (arbitrated) and,
  when the columns are present, ``/estimate/narx``, ``/estimate/pasckf``, ``/estimate/sckf``,
  ``/estimate/smoother``
* ``segments`` -> ``/segments``

Zenoh key of a topic: ``roadstream/@v1/vehicle/<id>/<topic without the leading slash>``.
"""

from __future__ import annotations

import math
from typing import Any, Iterator

import numpy as np

from ..core.batch import Batch
from .jsoncodec import dumps

__all__ = ["CLASS_LETTERS", "SOURCE_NAMES", "encode", "zenoh_key", "TOPIC_SCHEMAS"]

CLASS_LETTERS = "ABCDEFGH"
SOURCE_NAMES = ("narx", "pasckf", "fused", "none")

TOPIC_SCHEMAS = {
    "/vehicle/suspension": "roadstream.Suspension",
    "/vehicle/speed": "roadstream.Speed",
    "/vehicle/gps": "foxglove.LocationFix",
    "/truth/road": "roadstream.TruthRoad",
    "/estimate/road": "roadstream.RoadEstimate",
    "/estimate/narx": "roadstream.EstimatorOutput",
    "/estimate/pasckf": "roadstream.EstimatorOutput",
    "/estimate/sckf": "roadstream.EstimatorOutput",
    "/estimate/smoother": "roadstream.EstimatorOutput",
    "/segments": "roadstream.Segment",
}


def zenoh_key(vehicle_id: str, topic: str) -> str:
    return f"roadstream/@v1/vehicle/{vehicle_id}/{topic.lstrip('/')}"


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _letter(v: float) -> str:
    return CLASS_LETTERS[int(v)] if math.isfinite(v) and 0 <= v < len(CLASS_LETTERS) else "?"


def _col(b: Batch, name: str) -> list | None:
    return b.data[name].tolist() if name in b.data else None


_dumps = dumps  # roadstream.io.jsoncodec: orjson when installed


def encode(kind: str, batch: Batch) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, JSON bytes) for every row of ``batch`` of port kind ``kind``."""
    t = batch.t_ns.tolist()
    if kind == "estimate":
        yield from _encode_estimate(batch, t)
    elif kind == "segments":
        yield from _encode_segments(batch, t)
    elif kind == "suspension":
        cols = [(c, _col(batch, c)) for c in ("acc_sprung", "acc_unsprung", "deflection") if c in batch.data]
        for i, ti in enumerate(t):
            yield "/vehicle/suspension", ti, _dumps({c: v[i] for c, v in cols if math.isfinite(v[i])})
    elif kind == "speed":
        for ti, v in zip(t, batch["speed"].tolist()):
            yield "/vehicle/speed", ti, _dumps({"speed": v})
    elif kind == "gps":
        lat, lon = _col(batch, "latitude"), _col(batch, "longitude")
        alt = _col(batch, "altitude") or [0.0] * len(t)
        for i, ti in enumerate(t):
            yield "/vehicle/gps", ti, _dumps({"timestamp": {"sec": ti // 1_000_000_000, "nsec": ti % 1_000_000_000},
                                              "frame_id": "gps", "latitude": lat[i], "longitude": lon[i],
                                              "altitude": alt[i], "position_covariance": [0.0] * 9,
                                              "position_covariance_type": 0})
    elif kind == "truth":
        el, di, gq, ci = (_col(batch, c) for c in ("elevation", "distance", "gq_n0", "class_index"))
        for i, ti in enumerate(t):
            yield "/truth/road", ti, _dumps({"elevation": el[i], "distance": di[i], "road_class": _letter(ci[i]),
                                             "gq_n0": _num(gq[i])})
    else:
        raise ValueError(f"contract: unknown stream kind {kind!r}; known: estimate, segments, suspension, speed, "
                         f"gps, truth")


def _encode_estimate(b: Batch, t: list[int]) -> Iterator[tuple[str, int, bytes]]:
    n = len(t)
    dist = _col(b, "distance") or [0.0] * n
    el, sg, src, rc = (_col(b, c) for c in ("elevation", "sigma", "source", "road_class"))
    nx, ncls = _col(b, "narx_elevation"), _col(b, "narx_class")
    pe, ps, eta, conv, gam = (_col(b, c) for c in ("pasckf_elevation", "pasckf_sigma", "eta", "converged", "gamma"))
    se, ss = _col(b, "sckf_elevation"), _col(b, "sckf_sigma")
    me, ms = _col(b, "smoother_elevation"), _col(b, "smoother_sigma")
    for i in range(n):
        ti = t[i]
        if el is not None:
            s = src[i] if src is not None else 3.0
            yield "/estimate/road", ti, _dumps({
                "elevation": _num(el[i]), "sigma": _num(sg[i]) if sg is not None else None,
                "source": SOURCE_NAMES[int(s)] if math.isfinite(s) and 0 <= s < 4 else "none",
                "road_class": _letter(rc[i]) if rc is not None else "?", "distance": dist[i]})
        if nx is not None:
            msg: dict[str, Any] = {"elevation": _num(nx[i]), "distance": dist[i]}
            if ncls is not None:
                msg["road_class"] = _letter(ncls[i])
            yield "/estimate/narx", ti, _dumps(msg)
        if pe is not None:
            msg = {"elevation": _num(pe[i]), "distance": dist[i]}
            if ps is not None:
                msg["sigma"] = _num(ps[i])
            if eta is not None:
                msg["eta"] = _num(eta[i])
            if conv is not None:
                msg["converged"] = bool(conv[i] > 0.5)
            if gam is not None:
                msg["gamma"] = _num(gam[i])
            yield "/estimate/pasckf", ti, _dumps(msg)
        if se is not None:
            yield "/estimate/sckf", ti, _dumps({"elevation": _num(se[i]), "sigma": _num(ss[i]) if ss else None,
                                                "distance": dist[i]})
        if me is not None:
            yield "/estimate/smoother", ti, _dumps({"elevation": _num(me[i]), "sigma": _num(ms[i]) if ms else None,
                                                    "distance": dist[i]})


SEGMENT_FLAGS = ("low_speed", "gap", "short")


def _encode_segments(b: Batch, t: list[int]) -> Iterator[tuple[str, int, bytes]]:
    c = {k: _col(b, k) for k in b.columns}
    n = len(t)
    for i in range(n):
        flags_bits = int(c["flags"][i]) if c.get("flags") else 0
        flags = [f for j, f in enumerate(SEGMENT_FLAGS) if flags_bits >> j & 1]
        msg = {
            "start_distance": c["start_distance"][i], "end_distance": c["end_distance"][i],
            "iri": _num(c["iri"][i]), "iri_sigma": _num(c["iri_sigma"][i]) if c.get("iri_sigma") else None,
            "iri_stroke": _num(c["iri_stroke"][i]) if c.get("iri_stroke") else None,
            "road_class": _letter(c["class_index"][i]), "gq_n0": _num(c["gq_n0"][i]),
            "speed_mean": c["speed_mean"][i],
            "start": {"latitude": _num(c["start_lat"][i]), "longitude": _num(c["start_lon"][i])},
            "end": {"latitude": _num(c["end_lat"][i]), "longitude": _num(c["end_lon"][i])},
            "samples": int(c["samples"][i]), "confidence": _num(c["confidence"][i]),
            "valid": not flags, "flags": flags,
        }
        if c.get("event_distance") is not None and math.isfinite(c["event_distance"][i]):
            msg["events"] = [{"distance": c["event_distance"][i], "iri": c["event_iri"][i]}]
        yield "/segments", t[i], _dumps(msg)


def decode_class(letters: list[str]) -> np.ndarray:
    lut = {ch: float(i) for i, ch in enumerate(CLASS_LETTERS)}
    return np.array([lut.get(x, np.nan) for x in letters])
