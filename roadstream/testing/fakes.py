"""Fakes for the conformance suite: an in-process Zenoh session, a small drive, example streams.

:class:`FakeZenohSession` stands in for ``zenoh.Session`` where a stage reaches Zenoh through
``context.zenoh_session()``: publishers, subscribers, queryables and liveliness tokens on one
process-local key space, with ``*`` and ``**`` key expressions. A put is delivered to every
matching subscriber synchronously, on the caller's thread, before ``put`` returns, so a test
that feeds a source and then polls it sees every sample (size the source's queue for what you
feed: a subscriber that blocks on a full queue blocks the put). Every put is also recorded in
``session.published`` as ``(key, payload bytes, attachment bytes or None)``.

>>> s = FakeZenohSession()
>>> got = []
>>> sub = s.declare_subscriber("demo/**", lambda sample: got.append(str(sample.key_expr)))
>>> pub = s.declare_publisher("demo/a/b")
>>> pub.matching_status.matching
True
>>> pub.put(b"1"); s.put("other/x", b"2")
>>> got, len(s.published)
(['demo/a/b'], 2)

:func:`example_drive` is a short deterministic drive (sine road, no simulation: cheap to build),
for stages that read a recording; :func:`example_streams` gives the v1 streams as batches.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from roadstream.core.batch import Batch

__all__ = ["FakeZenohSession", "example_drive", "example_estimate", "example_segments", "example_streams",
           "key_matches"]


def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches the key expression ``expr`` (``*``: one chunk, ``**``: any number).

    >>> key_matches("a/**", "a/b/c"), key_matches("a/*/c", "a/b/c"), key_matches("a/*", "a/b/c")
    (True, True, False)
    """
    return _match(expr.split("/"), key.split("/"))


def _match(pat: list[str], chunks: list[str]) -> bool:
    if not pat:
        return not chunks
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    return (head == "*" or head == chunks[0]) and _match(rest, chunks[1:])


class _Bytes:
    """What ``zenoh.ZBytes`` gives the stages: ``to_bytes()``."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, str):
        return data.encode()
    return bytes(data)


@dataclass(frozen=True)
class _Sample:
    key_expr: str
    payload: _Bytes
    attachment: _Bytes | None
    kind: Any
    encoding: Any = None


class _Handle:
    """A declared entity; ``undeclare()`` removes it from its session (idempotent)."""

    def __init__(self, session: FakeZenohSession, key: str, table: list[Any]) -> None:
        self.session, self.key_expr, self._table = session, key, table

    def undeclare(self) -> None:
        with self.session._lock:
            if self in self._table:
                self._table.remove(self)


class _Subscriber(_Handle):
    def __init__(self, session: FakeZenohSession, key: str, handler: Callable[[Any], None]) -> None:
        super().__init__(session, key, session._subscribers)
        self.handler = handler


class _Matching:
    def __init__(self, publisher: _Publisher) -> None:
        self._publisher = publisher

    @property
    def matching(self) -> bool:
        return self._publisher.session._has_subscriber(self._publisher.key_expr)


class _Publisher(_Handle):
    def __init__(self, session: FakeZenohSession, key: str, encoding: Any = None) -> None:
        super().__init__(session, key, session._publishers)
        self.encoding = encoding

    @property
    def matching_status(self) -> _Matching:
        return _Matching(self)

    def put(self, payload: Any, *, attachment: Any = None, encoding: Any = None, **_: Any) -> None:
        self.session.put(self.key_expr, payload, attachment=attachment, encoding=encoding or self.encoding)


class _Liveliness:
    def __init__(self, session: FakeZenohSession) -> None:
        self.session = session

    def declare_token(self, key: str) -> _Handle:
        with self.session._lock:
            h = _Handle(self.session, key, self.session._tokens)
            self.session._tokens.append(h)
            return h


class FakeZenohSession:
    """An in-process stand-in for ``zenoh.Session`` (see the module docstring). Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subscribers: list[_Subscriber] = []
        self._publishers: list[_Publisher] = []
        self._queryables: list[_Handle] = []
        self._tokens: list[_Handle] = []
        self.published: list[tuple[str, bytes, bytes | None]] = []
        self.closed = False

    def _has_subscriber(self, key: str) -> bool:
        with self._lock:
            return any(key_matches(s.key_expr, key) for s in self._subscribers)

    def declare_subscriber(self, key: str, handler: Callable[[Any], None], **_: Any) -> _Subscriber:
        with self._lock:
            sub = _Subscriber(self, key, handler)
            self._subscribers.append(sub)
            return sub

    def declare_publisher(self, key: str, *, encoding: Any = None, **_: Any) -> _Publisher:
        with self._lock:
            pub = _Publisher(self, key, encoding)
            self._publishers.append(pub)
            return pub

    def declare_queryable(self, key: str, handler: Callable[[Any], None], **_: Any) -> _Handle:
        with self._lock:
            q = _Handle(self, key, self._queryables)
            q.handler = handler  # type: ignore[attr-defined]
            self._queryables.append(q)
            return q

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)

    @property
    def tokens(self) -> list[str]:
        """Key expressions of the liveliness tokens declared now."""
        with self._lock:
            return [t.key_expr for t in self._tokens]

    def put(self, key: str, payload: Any, *, attachment: Any = None, encoding: Any = None, **_: Any) -> None:
        """Record the put and deliver it to every matching subscriber before returning."""
        import zenoh

        data = _as_bytes(payload)
        att = None if attachment is None else _as_bytes(attachment)
        with self._lock:
            if self.closed:
                raise RuntimeError("FakeZenohSession: put after close")
            self.published.append((key, data, att))
            targets = [s for s in self._subscribers if key_matches(s.key_expr, key)]
        sample = _Sample(key, _Bytes(data), None if att is None else _Bytes(att), zenoh.SampleKind.PUT, encoding)
        for sub in targets:
            sub.handler(sample)

    def close(self) -> None:
        with self._lock:
            self.closed = True
            for table in (self._subscribers, self._publishers, self._queryables, self._tokens):
                table.clear()


# ---- example data ------------------------------------------------------------------------------
def example_drive(seconds: float = 2.0) -> Any:
    """A short deterministic :class:`~roadstream.scenarios.Drive`: 100 Hz suspension (a sine road), 50 Hz
    speed, 10 Hz GPS with one fix missing, the truth road; built directly, without simulating."""
    from roadstream.physics.vehicle import VehicleParams
    from roadstream.scenarios import Drive, get_scenario

    n = int(round(seconds * 100))
    t = np.arange(n, dtype=np.int64) * 10_000_000
    x = np.arange(n) * 0.1
    road = 0.01 * np.sin(2 * np.pi * x / 7.0)
    k = np.arange(n)
    acc_u = 2.0 * np.cos(k * 0.7)
    defl = 0.01 * np.sin(k * 0.2)  # 20 rad/s at 100 Hz: its second derivative is -4 sin
    susp = {"acc_sprung": acc_u - 0.01 * 20.0 ** 2 * np.sin(k * 0.2), "acc_unsprung": acc_u, "deflection": defl}
    sp_t = t[::2]
    speed = 10.0 + 0.01 * np.arange(sp_t.size)
    g_t = t[::10]
    j = np.arange(g_t.size)
    lat = 48.1374 + 1e-6 * j
    lat[min(3, lat.size - 1)] = np.nan  # a fix without latitude (left out by the MCAP sink, counted by readers)
    gps = {"latitude": lat, "longitude": 11.5755 + 2e-6 * j, "altitude": 520.0 + 0.1 * j}
    truth = {"elevation": road, "distance": x, "gq_n0": np.full(n, 16e-6), "road_class": np.full(n, "C", object)}
    vp = VehicleParams()
    return Drive(get_scenario("P2"), 1, t, susp, sp_t, speed, g_t, gps, truth, vp, vp)


def example_estimate(n: int = 300) -> Batch:
    """A ``road_estimate`` batch (the arbiter's columns plus the PASCKF's)."""
    t = np.arange(n, dtype=np.int64) * 10_000_000
    x = np.arange(n) * 0.1
    road = 0.01 * np.sin(2 * np.pi * x / 7.0)
    return Batch(t, {"elevation": road * 0.98, "sigma": np.full(n, 1e-3), "source": np.full(n, 2.0),
                     "road_class": np.full(n, 2.0), "distance": x, "pasckf_elevation": road,
                     "pasckf_sigma": np.full(n, 2e-3)})


def example_segments(n: int = 12, length_m: float = 25.0) -> Batch:
    """A ``segments`` batch: ``n`` consecutive segments with positions (one without, one flagged)."""
    k = np.arange(n)
    t = (k + 1).astype(np.int64) * 250_000_000
    start = k * length_m
    lat0 = 48.1374 + 2e-4 * k
    lat1 = lat0 + 2e-4
    lat0[min(2, n - 1)] = np.nan  # a segment without a position (the GeoJSON sink leaves it out)
    return Batch(t, {
        "start_distance": start, "end_distance": start + length_m, "iri": 1.0 + 0.1 * k,
        "iri_sigma": np.full(n, 0.05), "iri_stroke": 1.1 + 0.1 * k, "class_index": np.full(n, 2.0),
        "gq_n0": np.full(n, 16e-6), "speed_mean": np.full(n, 10.0), "start_lat": lat0,
        "start_lon": np.full(n, 11.5755), "end_lat": lat1, "end_lon": np.full(n, 11.5757),
        "samples": np.full(n, 250.0), "confidence": np.full(n, 0.9),
        "flags": np.where(k == n - 1, 1.0, 0.0)})


def example_streams(seconds: float = 3.0) -> dict[str, Batch]:
    """Every v1 stream a sink may take (``estimate``, ``segments``, ``suspension``, ``speed``, ``gps``,
    ``truth``), over the same ``seconds`` of stream time."""
    from roadstream.stages.synthetic import class_index

    d = example_drive(seconds)
    n = d.t_ns.size
    return {"estimate": example_estimate(n), "segments": example_segments(),
            "suspension": Batch(d.t_ns, dict(d.suspension)), "speed": Batch(d.speed_t_ns, {"speed": d.speed}),
            "gps": Batch(d.gps_t_ns, dict(d.gps)),
            "truth": Batch(d.t_ns, {"elevation": d.truth["elevation"], "distance": d.truth["distance"],
                                    "gq_n0": d.truth["gq_n0"], "class_index": class_index(d.truth["road_class"])})}


def time_ordered(streams: Mapping[str, Batch]) -> Iterator[tuple[str, int, int]]:
    """``(port, t_ns, row)`` of every row of ``streams``, in time order (ties: port order, then row)."""
    order = {p: i for i, p in enumerate(streams)}
    events = [(int(t), order[p], i, p) for p, b in streams.items() for i, t in enumerate(b.t_ns.tolist())]
    for t, _o, i, p in sorted(events):
        yield p, t, i
