"""InMemoryBus: key-expression matching, delivery and liveliness."""

from __future__ import annotations

import pytest

from signalfree.common.bus import InMemoryBus, key_expr_regex
from signalfree.common.keys import RunKeys

KEYS = RunKeys("r1")


@pytest.mark.parametrize("expr,key,match", [
    ("sf/r1/cav/v1/plan", "sf/r1/cav/v1/plan", True),
    ("sf/r1/cav/v1/plan", "sf/r1/cav/v2/plan", False),
    ("sf/r1/cav/*/plan", "sf/r1/cav/v1/plan", True),
    ("sf/r1/cav/*/plan", "sf/r1/cav/v1/announce", False),
    ("sf/r1/cav/*/plan", "sf/r1/cav/plan", False),  # * is exactly one chunk
    ("sf/r1/cav/*/plan", "sf/r1/cav/a/b/plan", False),
    ("sf/r1/**", "sf/r1/cav/v1/plan", True),
    ("sf/r1/**", "sf/r1/coord/event", True),
    ("sf/r1/**", "sf/r1", True),  # ** may match nothing
    ("sf/r1/**", "sf/r2/coord/event", False),
    ("sf/r1/**", "sf/r10/coord/event", False),  # chunk boundaries, not prefixes
    ("sf/**/plan", "sf/r1/cav/v1/plan", True),
    ("sf/**/plan", "sf/plan", True),
    ("sf/**/plan", "sf/r1/cav/v1/relay", False),
    ("**/alive", "sf/r1/cav/v1/alive", True),
    ("**", "sf/r1/cav/v1/alive", True),
    ("sf/*/cav/**", "sf/r1/cav/v1/plan", True),
    ("sf/*/cav/**", "sf/r1/coord/event", False),
    ("sf/r1/cav/v.1/plan", "sf/r1/cav/vx1/plan", False),  # literal chunks are escaped
])
def test_key_expr_matching(expr: str, key: str, match: bool) -> None:
    assert bool(key_expr_regex(expr).match(key)) is match


def test_keys_module_wildcards_match_their_keys() -> None:
    assert key_expr_regex(KEYS.all_plans()).match(KEYS.plan("v03"))
    assert key_expr_regex(KEYS.all_alive()).match(KEYS.alive("v03"))
    assert key_expr_regex(KEYS.all_announces()).match(KEYS.announce("v03"))
    everything = key_expr_regex(KEYS.everything())
    for key in (KEYS.plan("v1"), KEYS.assign("v1"), KEYS.relay("v1"), KEYS.event(),
                KEYS.announce("v1")):
        assert everything.match(key)
    assert not everything.match(RunKeys("r2").plan("v1"))


def test_publish_delivers_to_matching_subscribers_in_order() -> None:
    with InMemoryBus() as bus:
        got: list[tuple[str, str, bytes]] = []
        bus.subscribe(KEYS.all_plans(), lambda k, p: got.append(("plans", k, p)))
        bus.subscribe(KEYS.everything(), lambda k, p: got.append(("all", k, p)))
        bus.subscribe(KEYS.plan("v2"), lambda k, p: got.append(("v2", k, p)))
        bus.publish(KEYS.plan("v1"), b"a")
        bus.publish(KEYS.event(), b"b")
        assert got == [("plans", KEYS.plan("v1"), b"a"), ("all", KEYS.plan("v1"), b"a"),
                       ("all", KEYS.event(), b"b")]


def test_literal_and_wildcard_subscriptions_are_called_in_subscription_order() -> None:
    with InMemoryBus() as bus:
        got: list[str] = []
        bus.subscribe(KEYS.relay("v1"), lambda k, p: got.append("v1 first"))
        bus.subscribe(KEYS.everything(), lambda k, p: got.append("all"))
        second = bus.subscribe(KEYS.relay("v1"), lambda k, p: got.append("v1 second"))
        bus.subscribe(KEYS.relay("v2"), lambda k, p: got.append("v2"))
        bus.publish(KEYS.relay("v1"), b"x")
        assert got == ["v1 first", "all", "v1 second"]
        second.undeclare()
        got.clear()
        bus.publish(KEYS.relay("v1"), b"y")
        bus.publish(KEYS.relay("v3"), b"z")
        assert got == ["v1 first", "all", "all"]


def test_undeclared_subscriber_gets_nothing() -> None:
    with InMemoryBus() as bus:
        got: list[bytes] = []
        sub = bus.subscribe(KEYS.everything(), lambda k, p: got.append(p))
        bus.publish(KEYS.event(), b"1")
        sub.undeclare()
        sub.undeclare()  # idempotent
        bus.publish(KEYS.event(), b"2")
        assert got == [b"1"]


def test_reentrant_publish_is_delivered_depth_first() -> None:
    with InMemoryBus() as bus:
        got: list[str] = []

        def relay(key: str, payload: bytes) -> None:
            got.append(key)
            if key == KEYS.plan("v1"):
                bus.publish(KEYS.relay("v2"), payload)

        bus.subscribe(KEYS.everything(), relay)
        bus.publish(KEYS.plan("v1"), b"x")
        bus.publish(KEYS.event(), b"y")
        assert got == [KEYS.plan("v1"), KEYS.relay("v2"), KEYS.event()]


def test_payload_is_copied() -> None:
    with InMemoryBus() as bus:
        got: list[bytes] = []
        bus.subscribe("**", lambda k, p: got.append(p))
        data = bytearray(b"abc")
        bus.publish(KEYS.event(), data)  # type: ignore[arg-type]
        data[0] = ord("z")
        assert got == [b"abc"] and isinstance(got[0], bytes)


def test_liveliness_alive_and_gone() -> None:
    with InMemoryBus() as bus:
        events: list[tuple[str, str]] = []
        early = bus.liveliness_token(KEYS.alive("v1"))
        watch = bus.watch_liveliness(KEYS.all_alive(), lambda k: events.append(("alive", k)),
                                     lambda k: events.append(("gone", k)))
        assert events == [("alive", KEYS.alive("v1"))]  # present at declaration
        late = bus.liveliness_token(KEYS.alive("v2"))
        other = bus.liveliness_token(KEYS.coordinator_alive())  # not watched
        assert events[-1] == ("alive", KEYS.alive("v2"))
        early.undeclare()
        assert events[-1] == ("gone", KEYS.alive("v1"))
        early.undeclare()  # idempotent: no second "gone"
        assert events.count(("gone", KEYS.alive("v1"))) == 1
        other.undeclare()
        watch.undeclare()
        late.undeclare()  # no longer watched
        assert events == [("alive", KEYS.alive("v1")), ("alive", KEYS.alive("v2")),
                          ("gone", KEYS.alive("v1"))]


def test_a_key_is_gone_only_when_its_last_token_goes() -> None:
    with InMemoryBus() as bus:
        events: list[tuple[str, str]] = []
        bus.watch_liveliness("**", lambda k: events.append(("alive", k)),
                             lambda k: events.append(("gone", k)))
        a = bus.liveliness_token(KEYS.recorder_alive())
        b = bus.liveliness_token(KEYS.recorder_alive())
        a.undeclare()
        assert ("gone", KEYS.recorder_alive()) not in events
        b.undeclare()
        assert events[-1] == ("gone", KEYS.recorder_alive())


def test_present_tokens_are_reported_once_each_sorted() -> None:
    with InMemoryBus() as bus:
        for vid in ("v3", "v1", "v2"):
            bus.liveliness_token(KEYS.alive(vid))
        seen: list[str] = []
        bus.watch_liveliness(KEYS.all_alive(), seen.append, lambda k: None)
        assert seen == [KEYS.alive(v) for v in ("v1", "v2", "v3")]


def test_close_drops_everything() -> None:
    bus = InMemoryBus()
    got: list[bytes] = []
    bus.subscribe("**", lambda k, p: got.append(p))
    bus.close()
    bus.publish(KEYS.event(), b"after")
    assert got == [] and bus.closed
