"""The v1 message contract: columnar batches <-> JSON messages on named topics.

One place says which topic each stream goes to and how a row becomes a message, so the
MCAP sink, the Zenoh sink and the readers agree (docs/messages.md documents the result).

Port kind -> topics:

* ``suspension`` -> ``/vehicle/suspension``; ``speed`` -> ``/vehicle/speed``;
  ``gps`` -> ``/vehicle/gps``; ``truth`` -> ``/truth/road``
* ``estimate`` (the chain's enriched 100 Hz stream) -> ``/estimate/road`` (arbitrated) and,
  when the columns are present, ``/estimate/narx``, ``/estimate/pasckf``, ``/estimate/sckf``,
  ``/estimate/smoother``; and ``/vehicle/identified`` at each row whose ``id_event`` is set (the
  identified car taken into use: the pasckf stage's ``id_*`` columns)
* ``segments`` -> ``/segments`` (with ``way``, ``direction``, ``chainage_start``, ``chainage_end`` when
  the segments stage runs on a road network: columns way_index, direction, chainage_* and the batch's
  ``meta["ways"]``, the way ids way_index points into)

Zenoh key of a topic: ``roadstream/@v1/vehicle/<id>/<topic without the leading slash>``.
"""

from __future__ import annotations

import math
from typing import Any, Iterator

import numpy as np

from ..core.batch import Batch
from .jsoncodec import dumps
from .mcap_fast import Field, Packed, float_field, interleave, json_objects, token_field

__all__ = ["CLASS_LETTERS", "SOURCE_NAMES", "encode", "encode_packed", "zenoh_key", "TOPIC_SCHEMAS"]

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
    "/vehicle/identified": "roadstream.VehicleIdentified",
}

# the pasckf stage's id_* columns -> /vehicle/identified fields (roadstream/stages/pasckf.py ID_COLUMNS)
ID_FIELDS = (("ks_l_ms", "id_ks_l_ms"), ("ks_n_ms", "id_ks_n_ms"), ("cs_l_ms", "id_cs_l_ms"), ("cs_a_ms", "id_cs_a_ms"),
             ("cs_n_ms", "id_cs_n_ms"), ("kt_mu", "id_kt_mu"), ("ms_mu", "id_ms_mu"))
ID_SENSOR_FIELDS = (("sigma_acc", "id_sigma_acc"), ("bias_sprung", "id_bias_sprung"),
                    ("bias_unsprung", "id_bias_unsprung"))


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
        for ti, v in zip(t, batch["speed"].tolist(), strict=True):
            yield "/vehicle/speed", ti, _dumps({"speed": v})
    elif kind == "gps":
        lat, lon = _col(batch, "latitude"), _col(batch, "longitude")
        alt = _col(batch, "altitude") or [0.0] * len(t)
        for i, ti in enumerate(t):
            if not (math.isfinite(lat[i]) and math.isfinite(lon[i])):
                continue  # no fix: foxglove.LocationFix has no null latitude (the message is left out)
            if not math.isfinite(alt[i]):
                alt[i] = 0.0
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
    ev = _col(b, "id_event")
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
        if ev is not None and ev[i] > 0:
            yield "/vehicle/identified", ti, _dumps(_identified(b, i, dist[i]))


def _identified(b: Batch, i: int, distance: float) -> dict[str, Any]:
    d = b.data
    return {"distance": distance,
            "coefficients": {k: _num(float(d[c][i])) for k, c in ID_FIELDS if c in d},
            "sensors": {k: _num(float(d[c][i])) for k, c in ID_SENSOR_FIELDS if c in d},
            "suspension_r2": _num(float(d["id_r2"][i])) if "id_r2" in d else None,
            "damper": "curve" if "id_curve" in d and d["id_curve"][i] > 0.5 else "parametric"}


SEGMENT_FLAGS = ("low_speed", "gap", "short")


def _encode_segments(b: Batch, t: list[int]) -> Iterator[tuple[str, int, bytes]]:
    c = {k: _col(b, k) for k in b.columns}
    meta_ways = b.meta.get("ways")
    ways: list[Any] | tuple[Any, ...] | None = meta_ways if isinstance(meta_ways, (list, tuple)) else None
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
        if ways and c.get("way_index") is not None and math.isfinite(c["way_index"][i]) \
                and 0 <= int(c["way_index"][i]) < len(ways):
            # fixed to a road network (the segments stage's network mode): optional fields, docs/network.md
            msg.update(way=str(ways[int(c["way_index"][i])]), direction=1 if c["direction"][i] > 0 else -1,
                       chainage_start=c["chainage_start"][i], chainage_end=c["chainage_end"][i])
        yield "/segments", t[i], _dumps(msg)


# -- the same messages, encoded column by column (the MCAP sink's bulk path) -------------------------
_LETTER_TOKENS = [f'"{c}"'.encode() for c in CLASS_LETTERS] + [b'"?"']
_SOURCE_TOKENS = [f'"{c}"'.encode() for c in SOURCE_NAMES]
_BOOL_TOKENS = [b"false", b"true"]


def _letters(v: np.ndarray) -> Field:
    ok = np.isfinite(v) & (v >= 0) & (v < len(CLASS_LETTERS))
    return token_field(_LETTER_TOKENS, np.where(ok, np.where(ok, v, 0).astype(np.int64), len(CLASS_LETTERS)))


def _nulls(n: int) -> Field:
    return token_field([b"null"], np.zeros(n, np.int64))


def encode_packed(kind: str, batch: Batch) -> Packed | None:
    """What :func:`encode` yields for ``batch``, encoded column by column in one pass (bytes equal,
    order equal: tests/io/test_mcap_fast.py); None for the kinds it does not cover (segments,
    gps, suspension rows with missing values), which :func:`encode` writes row by row."""
    n = len(batch)
    d = batch.data
    if kind == "estimate":
        if "id_event" in d and np.any(d["id_event"] > 0):  # a sparse /vehicle/identified row: row by row
            return None
        return _packed_estimate(batch)
    if kind == "truth":
        fields = [float_field(d["elevation"]), float_field(d["distance"]), _letters(d["class_index"]),
                  float_field(d["gq_n0"])]
        return interleave(["/truth/road"], batch.t_ns, [json_objects(["elevation", "distance", "road_class",
                                                                        "gq_n0"], fields)])
    if kind == "speed":
        return interleave(["/vehicle/speed"], batch.t_ns, [json_objects(["speed"], [float_field(d["speed"])])])
    if kind == "suspension":
        cols = [c for c in ("acc_sprung", "acc_unsprung", "deflection") if c in d]
        if not all(np.isfinite(d[c]).all() for c in cols) or not cols or n == 0:
            return None
        return interleave(["/vehicle/suspension"], batch.t_ns, [json_objects(cols, [float_field(d[c]) for c in cols])])
    return None


def _packed_estimate(b: Batch) -> Packed:
    n = len(b)
    d = b.data
    dist = float_field(d["distance"]) if "distance" in d else float_field(np.zeros(n))
    topics: list[str] = []
    parts: list[Field] = []

    def add(topic: str, keys: list[str], fields: list[Field]) -> None:
        topics.append(topic)
        parts.append(json_objects(keys, fields))

    if "elevation" in d:
        s = d["source"] if "source" in d else np.full(n, 3.0)
        ok = np.isfinite(s) & (s >= 0) & (s < 4)
        src = token_field(_SOURCE_TOKENS, np.where(ok, np.where(ok, s, 0).astype(np.int64), 3))
        add("/estimate/road", ["elevation", "sigma", "source", "road_class", "distance"],
            [float_field(d["elevation"]), float_field(d["sigma"]) if "sigma" in d else _nulls(n), src,
             _letters(d["road_class"]) if "road_class" in d else token_field([b'"?"'], np.zeros(n, np.int64)), dist])
    if "narx_elevation" in d:
        keys, fields = ["elevation", "distance"], [float_field(d["narx_elevation"]), dist]
        if "narx_class" in d:
            keys.append("road_class")
            fields.append(_letters(d["narx_class"]))
        add("/estimate/narx", keys, fields)
    if "pasckf_elevation" in d:
        keys, fields = ["elevation", "distance"], [float_field(d["pasckf_elevation"]), dist]
        for key, col in (("sigma", "pasckf_sigma"), ("eta", "eta")):
            if col in d:
                keys.append(key)
                fields.append(float_field(d[col]))
        if "converged" in d:
            keys.append("converged")
            fields.append(token_field(_BOOL_TOKENS, (d["converged"] > 0.5).astype(np.int64)))
        if "gamma" in d:
            keys.append("gamma")
            fields.append(float_field(d["gamma"]))
        add("/estimate/pasckf", keys, fields)
    for name in ("sckf", "smoother"):
        if f"{name}_elevation" in d:
            add(f"/estimate/{name}", ["elevation", "sigma", "distance"],
                [float_field(d[f"{name}_elevation"]),
                 float_field(d[f"{name}_sigma"]) if f"{name}_sigma" in d else _nulls(n), dist])
    return interleave(topics, b.t_ns, parts)


def decode_class(letters: list[str]) -> np.ndarray:
    lut = {ch: float(i) for i, ch in enumerate(CLASS_LETTERS)}
    return np.array([lut.get(x, np.nan) for x in letters])
