"""The conformance fakes (roadstream.testing.fakes): the in-process Zenoh session and the example data."""

from __future__ import annotations

import doctest

import numpy as np
import pytest

from roadstream.testing import fakes
from roadstream.testing.fakes import FakeZenohSession, example_drive, key_matches

zenoh = pytest.importorskip("zenoh")


def test_doctests():
    assert doctest.testmod(fakes, optionflags=doctest.ELLIPSIS).failed == 0


@pytest.mark.parametrize("expr, key, hit", [
    ("a/b", "a/b", True), ("a/b", "a/c", False), ("a/*", "a/b", True), ("a/*", "a", False),
    ("a/**", "a", True), ("a/**", "a/b/c", True), ("a/**/c", "a/c", True), ("a/**/c", "a/x/y/c", True),
    ("a/**/c", "a/x/y/d", False), ("*/b/**", "x/b", True), ("a/*/c", "a/b/d/c", False),
])
def test_key_expressions(expr, key, hit):
    assert key_matches(expr, key) is hit


def test_puts_reach_matching_subscribers_in_order_with_attachment_and_kind():
    s = FakeZenohSession()
    got: list[tuple[str, bytes, bytes | None]] = []
    sub = s.declare_subscriber("v/raw/**", lambda x: got.append(
        (str(x.key_expr), x.payload.to_bytes(), None if x.attachment is None else x.attachment.to_bytes(), x.kind)))
    s.put("v/raw/speed", b'{"speed": 1}', attachment=b"10")
    s.put("v/other", "ignored")
    s.declare_publisher("v/raw/gps").put("text", attachment=b"20")
    assert got == [("v/raw/speed", b'{"speed": 1}', b"10", zenoh.SampleKind.PUT),
                   ("v/raw/gps", b"text", b"20", zenoh.SampleKind.PUT)]
    assert [k for k, _d, _a in s.published] == ["v/raw/speed", "v/other", "v/raw/gps"]
    sub.undeclare()
    sub.undeclare()  # idempotent
    s.put("v/raw/speed", b"{}")
    assert len(got) == 2


def test_matching_status_follows_subscribers_and_tokens_are_listed():
    s = FakeZenohSession()
    pub = s.declare_publisher("v/link/main")
    assert pub.matching_status.matching is False
    sub = s.declare_subscriber("v/link/*", lambda _x: None)
    assert pub.matching_status.matching is True
    sub.undeclare()
    assert pub.matching_status.matching is False
    token = s.liveliness().declare_token("v/alive")
    assert s.tokens == ["v/alive"]
    token.undeclare()
    assert s.tokens == []


def test_put_after_close_fails():
    s = FakeZenohSession()
    s.close()
    with pytest.raises(RuntimeError, match="after close"):
        s.put("k", b"")


def test_the_example_drive_is_deterministic_and_physically_consistent():
    a, b = example_drive(2.0), example_drive(2.0)
    for k in a.suspension:
        assert np.array_equal(a.suspension[k], b.suspension[k])
    d = a.suspension["deflection"]
    dd = (d[2:] - 2 * d[1:-1] + d[:-2]) / 0.01 ** 2  # second derivative at 100 Hz
    rel = a.suspension["acc_sprung"][1:-1] - a.suspension["acc_unsprung"][1:-1]
    assert np.allclose(dd, rel, atol=0.05 * np.abs(rel).max())
    assert np.isnan(a.gps["latitude"]).sum() == 1
