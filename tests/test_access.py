"""The access table (common/access.py) on the in-memory bus: the router's rules, in unit tests.

The same forgeries as tests/test_zenoh_security.py, against the agent and the coordinator.
"""

from __future__ import annotations

import pytest

from signalfree.common.access import Access
from signalfree.common.bus import InMemoryBus
from signalfree.common.keys import RunKeys
from signalfree.common.messages import AnnounceMessage, AssignMessage, PlanMessage
from signalfree.common.params import Params
from signalfree.common.zenoh_security import default_nodes
from signalfree.coordinator.node import Coordinator
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

RUN = "racc"
KEYS = RunKeys(RUN)
ACCESS = Access(RUN, default_nodes(["v1", "v2"]))


@pytest.mark.parametrize("name, key, allowed", [
    ("v1", KEYS.plan("v1"), True), ("v1", KEYS.announce("v1"), True),
    ("v1", KEYS.agent_event("v1"), True),
    ("v1", KEYS.plan("v2"), False), ("v1", KEYS.assign("v1"), False),
    ("v1", KEYS.relay("v1"), False), ("v1", KEYS.event(), False),
    ("coordinator", KEYS.assign("v1"), True), ("coordinator", KEYS.relay("v2"), True),
    ("coordinator", KEYS.event(), True), ("coordinator", KEYS.plan("v1"), False),
    ("recorder", KEYS.plan("v1"), False), ("launcher", KEYS.event(), False),
    ("v1", "sf/other-run/cav/v1/plan", False),
])
def test_who_may_publish_what(name, key, allowed):
    assert ACCESS.may_publish(name, key) is allowed


def test_tokens_and_watches():
    assert ACCESS.may_token("v1", KEYS.alive("v1"))
    assert not ACCESS.may_token("v1", KEYS.alive("v2"))
    assert not ACCESS.may_token("v1", KEYS.coordinator_alive())
    assert ACCESS.may_token("recorder", KEYS.recorder_alive())
    assert ACCESS.may_watch("v1", KEYS.coordinator_alive())
    assert not ACCESS.may_watch("v1", KEYS.alive("v2"))
    assert ACCESS.may_receive("v1", KEYS.assign("v1"))
    assert not ACCESS.may_receive("v1", KEYS.assign("v2"))


def test_a_node_handle_drops_and_counts_what_its_role_may_not_say():
    with InMemoryBus(access=ACCESS) as bus:
        got = []
        bus.node("recorder").subscribe(KEYS.everything(), lambda k, p: got.append((k, p)))
        bus.node("v2").publish(KEYS.plan("v1"), b"forged")
        bus.node("v2").publish(KEYS.plan("v2"), b"own")
        bus.node("v2").liveliness_token(KEYS.coordinator_alive())
        assert got == [(KEYS.plan("v2"), b"own")]
        assert bus.denied == {("v2", KEYS.plan("v1")): 1, ("v2", KEYS.coordinator_alive()): 1}


def test_a_node_is_told_only_what_it_may_receive():
    with InMemoryBus(access=ACCESS) as bus:
        got = []
        bus.node("v1").subscribe("sf/racc/cav/*/assign", lambda k, p: got.append(k))
        bus.node("coordinator").publish(KEYS.assign("v2"), b"x")
        bus.node("coordinator").publish(KEYS.assign("v1"), b"y")
        assert got == [KEYS.assign("v1")]


def test_an_unknown_node_has_no_handle():
    with pytest.raises(ValueError, match="no node"):
        InMemoryBus(access=ACCESS).node("v9")


def test_an_agent_acts_only_on_the_coordinators_assign_and_relays():
    params = Params()
    with InMemoryBus(access=ACCESS) as bus:
        core = AgentCore(bus.node("v1"), KEYS, AgentSpec("v1", "cv", "N", 0.0, 10.0), params,
                         pid=1)
        core.start()
        forged = AssignMessage("v1", 1, "N", 0.0, "v2", None, None).encode()
        bus.node("v2").publish(KEYS.assign("v1"), forged)
        assert core.assign is None
        bus.node("v2").publish(KEYS.relay("v1"), b"junk")
        assert core.stats.dropped == {}  # never delivered, so nothing to drop
        genuine = AssignMessage("v1", 1, "N", 0.0, None, None, None).encode()
        bus.node("coordinator").publish(KEYS.assign("v1"), genuine)
        assert core.assign is not None and core.assign.leader is None
        core.stop()


def test_a_vehicle_cannot_plan_for_another_through_the_coordinator():
    with InMemoryBus(access=ACCESS) as bus:
        relayed = []
        bus.node("recorder").subscribe(KEYS.all_relays(), lambda k, p: relayed.append(k))
        coord = Coordinator(bus.node("coordinator"), KEYS, roster=None)
        coord.start()
        v1 = bus.node("v1")
        v1.publish(KEYS.announce("v1"), AnnounceMessage("v1", "cv", "N", 0.0, 10.0, 1).encode())
        plan = PlanMessage("v1", 1, "N", "cv", 0, 0.0, 10.0, 0.0, 0.0, None, (), (), 0.0,
                           "optimal", 1)
        bus.node("v2").publish(KEYS.plan("v1"), plan.encode())
        assert coord.counters.plans == 0
        v1.publish(KEYS.plan("v1"), plan.encode())
        assert coord.counters.plans == 1
        coord.close()
