"""Issue 13 (security): what a peer may *declare* behind the fleet hub's ACL, on real Zenoh sessions over
loopback mutual TLS (certificates made in the test, CN = ACL identity; a router holds ``fleet_acl``).

Before: every authenticated peer had the "routes" rule, every declaration (subscriber, queryable, liveliness
token) anywhere under ``roadstream/@v1/**``. So car1 could declare a fleet-ingest claim for car2 (the other
shards then take car2 as someone else's, ``roadstream/@v1/fleet-ingest/<out>/claim/<vehicle>/<zid>``), car2's
``alive`` token, a queryable for car2's ``state`` and a subscriber on the map. And the ACL had no fleet-ingest
subject at all: behind it, fleet-ingest got no link frame and could publish no estimate. Now declarations are
per subject: a vehicle under its own prefix; the aggregator its segment subscription and the map; fleet-ingest
its link subscriptions and the registry's tokens; operators subscriptions to what they may receive.
"""

from __future__ import annotations

import time

import pytest

from hostile import wait_until, write_acl

zenoh = pytest.importorskip("zenoh")

from roadstream.io.zenoh_session import fleet_acl, free_loopback_port, open_session  # noqa: E402

V = "roadstream/@v1/vehicle"
REG = "roadstream/@v1/fleet-ingest/fleet"
SETTLE = 0.8  # a declaration the router forwards arrives well within this on loopback


@pytest.fixture
def hub(tmp_path, pki):
    """A router with the fleet ACL; ``connect(cn)`` opens a client session with that certificate."""
    acl = write_acl(tmp_path / "acl.json5", fleet_acl(["car1", "car2"]))
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    router = open_session(pki.settings("aggregator", listen=(ep,), acl=acl, mode="router"))
    opened: list = []

    def connect(cn: str):
        s = open_session(pki.settings(cn, connect=(ep,), mode="client"))
        opened.append(s)
        return s

    yield connect
    for s in reversed(opened):
        s.close()
    router.close()


def _tokens(events: list) -> set[str]:
    alive: set[str] = set()
    for kind, key in events:
        (alive.add if kind == zenoh.SampleKind.PUT else alive.discard)(key)
    return alive


def _watch(session, key: str) -> tuple[list, object]:
    events: list = []
    sub = session.liveliness().declare_subscriber(key, lambda s: events.append((s.kind, str(s.key_expr))),
                                                  history=True)
    return events, sub


def test_a_vehicle_cannot_declare_a_claim_nor_another_vehicles_token(hub):
    watcher, other_shard, car1, operator = hub("fleet-ingest"), hub("fleet-ingest"), hub("car1"), hub("operator")
    claims, _s1 = _watch(watcher, f"{REG}/claim/*/*")
    alive, _s2 = _watch(operator, f"{V}/*/alive")
    spoof_claim = car1.liveliness().declare_token(f"{REG}/claim/car2/{car1.zid()}")
    spoof_alive = car1.liveliness().declare_token(f"{V}/car2/alive")
    own_alive = car1.liveliness().declare_token(f"{V}/car1/alive")
    legit = other_shard.liveliness().declare_token(f"{REG}/claim/car1/{other_shard.zid()}")
    try:
        assert wait_until(lambda: f"{REG}/claim/car1/{other_shard.zid()}" in _tokens(claims), 10)
        assert wait_until(lambda: f"{V}/car1/alive" in _tokens(alive), 10)
        time.sleep(SETTLE)
        assert _tokens(claims) == {f"{REG}/claim/car1/{other_shard.zid()}"}, claims  # not car1's claim of car2
        assert _tokens(alive) == {f"{V}/car1/alive"}, alive  # not car1 posing as car2
    finally:
        for t in (spoof_claim, spoof_alive, own_alive, legit):
            t.undeclare()


def test_a_vehicle_cannot_declare_a_queryable_for_another_vehicle_nor_a_map_subscriber(hub):
    car1, car2, operator, aggregator = hub("car1"), hub("car2"), hub("operator"), hub("aggregator")
    state2 = operator.declare_querier(f"{V}/car2/state")
    cell = aggregator.declare_publisher("roadstream/@v1/map/cell/x")
    fake_state = car1.declare_queryable(f"{V}/car2/state", lambda q: q.reply(f"{V}/car2/state", b"{}"))
    fake_sub = car1.declare_subscriber("roadstream/@v1/map/**", lambda s: None)
    try:
        time.sleep(SETTLE)
        assert not state2.matching_status.matching  # car1's queryable for car2 never reached the operator
        assert not cell.matching_status.matching  # nor its map subscriber the aggregator
        real = car2.declare_queryable(f"{V}/car2/state", lambda q: q.reply(f"{V}/car2/state", b'{"ok": 1}'))
        assert wait_until(lambda: state2.matching_status.matching, 10)  # car2's own is routed
        replies = [r.ok.payload.to_bytes() for r in operator.get(f"{V}/car2/state", timeout=5) if r.ok is not None]
        assert replies == [b'{"ok": 1}'], replies
        real.undeclare()
    finally:
        fake_state.undeclare()
        fake_sub.undeclare()


def test_fleet_ingest_gets_link_frames_and_publishes_estimates_behind_the_acl(hub):
    ingest, car1, operator = hub("fleet-ingest"), hub("car1"), hub("operator")
    frames: list = []
    estimates: list = []
    sub = ingest.declare_subscriber(f"{V}/*/link/main", lambda s: frames.append(str(s.key_expr)))
    out = operator.declare_subscriber(f"{V}/**", lambda s: estimates.append(str(s.key_expr)))
    link = car1.declare_publisher(f"{V}/car1/link/main")
    est = ingest.declare_publisher(f"{V}/car1/estimate/fleet")
    try:
        assert wait_until(lambda: link.matching_status.matching and est.matching_status.matching, 10)
        link.put(b"frame")
        car1.put(f"{V}/car2/link/main", b"spoofed")  # another vehicle's link: refused
        assert wait_until(lambda: frames, 10)
        est.put(b"estimate")
        assert wait_until(lambda: f"{V}/car1/estimate/fleet" in estimates, 10)
        time.sleep(SETTLE)
        assert frames == [f"{V}/car1/link/main"], frames
    finally:
        for h in (sub, out, link, est):
            h.undeclare()
