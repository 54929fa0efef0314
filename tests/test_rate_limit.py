"""Per-sender rate limits at the bus seam (common/rate_limit.py): a flood of one sender is cut
at its bucket, counted as ``rate_limited``, aggregated into one event and one log line per
interval, and never touches another sender's messages; a genuine burst passes."""

from __future__ import annotations

import logging
import threading

import pytest

from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import ConfigError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import EventMessage, decode_message
from signalfree.common.params import LimitParams, Params
from signalfree.common.rate_limit import MAX_SENDERS, SenderLimiter, sender_of
from signalfree.common.vocabulary import DropReason, EventName
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import client_config
from signalfree.coordinator.node import Coordinator
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

KEYS = RunKeys("rate")
# No refill to speak of during a test: exactly ``burst`` messages pass, whatever the speed.
TIGHT = LimitParams(sender_rate_hz=1e-9, sender_burst=5)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_bucket_lets_its_burst_through_then_refills_at_its_rate():
    clock = FakeClock()
    limiter = SenderLimiter(rate_hz=10.0, burst=3, clock=clock)
    key = KEYS.plan("v1")
    assert [limiter.allow(key) for _ in range(4)] == [True, True, True, False]
    clock.now = 0.1  # one token back
    assert [limiter.allow(key) for _ in range(2)] == [True, False]
    clock.now = 100.0  # full again, never above the burst
    assert [limiter.allow(key) for _ in range(4)] == [True, True, True, False]


def test_the_sender_is_the_vehicle_in_the_key_whatever_the_kind():
    assert sender_of(KEYS.plan("v1")) == sender_of(KEYS.announce("v1")) \
        == sender_of(KEYS.agent_event("v1")) == "cav/v1"
    assert sender_of(KEYS.plan("v2")) != sender_of(KEYS.plan("v1"))
    # what the coordinator sends one vehicle is a sender of its own, per key
    assert sender_of(KEYS.relay("v1")) == KEYS.relay("v1")
    assert sender_of(KEYS.relay("v1")) != sender_of(KEYS.assign("v1"))


def test_one_flooding_sender_leaves_the_others_alone():
    limiter = SenderLimiter(rate_hz=1e-9, burst=2, clock=FakeClock())
    assert [limiter.allow(KEYS.plan("v1")) for _ in range(50)].count(True) == 2
    assert limiter.allow(KEYS.plan("v2")) and limiter.allow(KEYS.plan("v2"))


def test_made_up_senders_share_one_bucket_past_the_table_size():
    limiter = SenderLimiter(rate_hz=1e-9, burst=1, clock=FakeClock(), max_senders=3)
    allowed = [limiter.allow(KEYS.plan(f"x{i}")) for i in range(MAX_SENDERS)]
    assert allowed[:3] == [True] * 3
    assert allowed[3:].count(True) == 1  # the overflow bucket's one token
    assert len(limiter._buckets) == 4


def test_limits_are_validated():
    with pytest.raises(ConfigError, match="limits.sender_burst"):
        Params.from_dict({"limits": {"sender_burst": 0}})
    with pytest.raises(ConfigError, match="limits.sender_rate_hz"):
        Params.from_dict({"limits": {"sender_rate_hz": -1}})
    assert Params.from_dict({"limits": {"sender_burst": 7}}).limits.sender_burst == 7


def test_the_in_memory_bus_counts_and_reports_what_it_holds_back():
    with InMemoryBus(limits=TIGHT) as bus:
        got, limited = [], []
        bus.subscribe(KEYS.all_plans(), lambda k, p: got.append(k), on_limited=limited.append)
        for _ in range(20):
            bus.publish(KEYS.plan("v1"), b"x")
        bus.publish(KEYS.plan("v2"), b"y")
        assert got.count(KEYS.plan("v1")) == 5 and got.count(KEYS.plan("v2")) == 1
        assert len(limited) == 15 and bus.rate_limited == {"cav/v1": 15}


def test_each_subscription_has_its_own_buckets():
    # the recorder's subscription does not eat the coordinator's tokens
    with InMemoryBus(limits=TIGHT) as bus:
        a, b = [], []
        bus.subscribe(KEYS.all_plans(), lambda k, p: a.append(k))
        bus.subscribe(KEYS.everything(), lambda k, p: b.append(k))
        for _ in range(8):
            bus.publish(KEYS.plan("v1"), b"x")
        assert len(a) == len(b) == 5


def test_a_flood_at_the_coordinator_is_one_event_and_one_log_line(caplog):
    with InMemoryBus(limits=TIGHT) as bus:
        events = []
        bus.subscribe(KEYS.event(), lambda k, p: events.append(decode_message(p)))
        coord = Coordinator(bus, KEYS, drop_interval_s=3600.0)
        coord.start()
        with caplog.at_level(logging.WARNING, logger="signalfree.coordinator"):
            for _ in range(1000):
                bus.publish(KEYS.plan("v9"), b"junk")
        dropped = coord.counters.dropped
        assert dropped[DropReason.RATE_LIMITED] == 995
        assert dropped[DropReason.UNDECODABLE] == 5
        # the first drop of each reason at once, the rest held for the interval
        assert len(caplog.records) == 2
        assert [e.detail["reason"] for e in events] == [DropReason.UNDECODABLE,
                                                         DropReason.RATE_LIMITED]
        coord.close()  # flushes the counts still pending
        rate = [e for e in events if isinstance(e, EventMessage)
                and e.event == EventName.DROPPED and e.detail["reason"] == DropReason.RATE_LIMITED]
        assert sum(e.detail["count"] for e in rate) == 995
        assert len(caplog.records) <= 4


def test_an_agent_counts_a_flood_on_its_relay_key_once_per_interval(caplog):
    with InMemoryBus(limits=TIGHT) as bus:
        events = []
        bus.subscribe(KEYS.agent_event("v1"), lambda k, p: events.append(decode_message(p)))
        core = AgentCore(bus, KEYS, AgentSpec("v1", "cv", "N", 0.0, 10.0), Params(), pid=1,
                         drop_interval_s=3600.0)
        core.start()
        with caplog.at_level(logging.WARNING, logger="signalfree.vehicle_agent"):
            for _ in range(300):
                bus.publish(KEYS.relay("v1"), b"junk")
        assert core.stats.dropped == {DropReason.UNDECODABLE: 5, DropReason.RATE_LIMITED: 295}
        assert len(events) == 2 and len(caplog.records) == 2
        core.stop()


def test_a_genuine_exit_right_after_the_last_plan_passes():
    # what the router's downsampling would drop: two messages of one sender back to back
    limits = Params().limits
    limiter = SenderLimiter(limits.sender_rate_hz, limits.sender_burst, clock=FakeClock())
    assert limiter.allow(KEYS.plan("v1")) and limiter.allow(KEYS.plan("v1"))


def test_real_zenoh_limits_a_flood_per_sender():
    with open_router() as router, \
            ZenohBus.open(client_config(router.endpoint), limits=TIGHT) as sub, \
            ZenohBus.open(client_config(router.endpoint)) as pub:
        got: list[str] = []
        limited = threading.Semaphore(0)
        done = threading.Event()

        def on_plan(key: str, payload: bytes) -> None:
            got.append(key)
            if key == KEYS.plan("v2"):
                done.set()

        sub.subscribe(KEYS.all_plans(), on_plan, on_limited=lambda k: limited.release())
        sub.liveliness_token(KEYS.alive("sub"))
        seen = threading.Event()
        pub.watch_liveliness(KEYS.alive("sub"), lambda _: seen.set(), lambda _: None)
        assert seen.wait(20)
        for _ in range(30):
            pub.publish(KEYS.plan("v1"), b"x")
        pub.publish(KEYS.plan("v2"), b"y")  # after the flood, in order: delivered
        assert done.wait(20)
        assert got.count(KEYS.plan("v1")) == 5
        assert sub.rate_limited == {"cav/v1": 25}
