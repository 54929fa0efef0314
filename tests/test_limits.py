"""The bus seam's size limit: an oversized payload is counted, never handed on, never lost
silently (common/bus.py MAX_PAYLOAD_BYTES)."""

from __future__ import annotations

import threading

from signalfree.common.bus import MAX_PAYLOAD_BYTES, InMemoryBus
from signalfree.common.keys import RunKeys
from signalfree.common.params import Params
from signalfree.common.vocabulary import DropReason
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import client_config
from signalfree.coordinator.node import Coordinator
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

KEYS = RunKeys("rlim")
BIG = b"x" * (MAX_PAYLOAD_BYTES + 1)


def test_the_coordinator_counts_an_oversized_plan():
    with InMemoryBus() as bus:
        coord = Coordinator(bus, KEYS)
        coord.start()
        bus.publish(KEYS.plan("v1"), BIG)
        assert coord.counters.dropped == {DropReason.OVERSIZED: 1}
        assert coord.counters.plans == 0  # never reached the handler
        assert bus.oversized == {KEYS.plan("v1"): 1}
        coord.close()


def test_an_agent_counts_an_oversized_relay():
    with InMemoryBus() as bus:
        core = AgentCore(bus, KEYS, AgentSpec("v1", "cv", "N", 0.0, 10.0), Params(), pid=1)
        core.start()
        bus.publish(KEYS.relay("v1"), BIG)
        assert core.stats.dropped == {DropReason.OVERSIZED: 1}
        core.stop()


def test_real_zenoh_counts_it_too():
    with open_router() as router, ZenohBus.open(client_config(router.endpoint)) as sub, \
            ZenohBus.open(client_config(router.endpoint)) as pub:
        got, too_big = [], threading.Event()
        sub.subscribe(KEYS.plan("v1"), lambda k, p: got.append(p),
                      lambda k, n: too_big.set())
        sub.liveliness_token(KEYS.alive("v1"))
        seen = threading.Event()
        pub.watch_liveliness(KEYS.alive("v1"), lambda _: seen.set(), lambda _: None)
        assert seen.wait(20)
        pub.publish(KEYS.plan("v1"), BIG)
        assert too_big.wait(20)
        assert got == [] and sub.oversized == {KEYS.plan("v1"): 1}


def test_the_router_refuses_a_huge_message_and_the_link_goes_on():
    # a 4 MB payload used to stall every link it crossed; the router now drops it on entry
    # (zenoh_config.ROUTER_MAX_MESSAGE_BYTES) and what the sender says next still arrives
    from signalfree.common.zenoh_config import ROUTER_MAX_MESSAGE_BYTES

    with open_router() as router, ZenohBus.open(client_config(router.endpoint)) as sub, \
            ZenohBus.open(client_config(router.endpoint)) as pub:
        got, too_big, after = [], [], threading.Event()

        def on_plan(key, payload):
            got.append(len(payload))
            after.set()

        sub.subscribe(KEYS.plan("v1"), on_plan, lambda k, n: too_big.append(n))
        sub.liveliness_token(KEYS.alive("v1"))
        seen = threading.Event()
        pub.watch_liveliness(KEYS.alive("v1"), lambda _: seen.set(), lambda _: None)
        assert seen.wait(20)
        pub.publish(KEYS.plan("v1"), b"x" * (ROUTER_MAX_MESSAGE_BYTES + 1))
        pub.publish(KEYS.plan("v1"), BIG)  # above the bus's limit, below the router's
        pub.publish(KEYS.plan("v1"), b"ok")
        assert after.wait(20)
        assert got == [2] and too_big == [len(BIG)]
