"""The agent core over an in-memory bus: assignment, relays, drops, the race of two subscriptions."""

from signalfree.common.bus import InMemoryBus
from signalfree.common.keys import RunKeys
from signalfree.common.messages import AssignMessage, PlanMessage
from signalfree.common.params import Params
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

P = Params()
KEYS = RunKeys("t")


def plan(vid, k, t):
    return PlanMessage(vid=vid, order=1, direction="N", vtype="cv", k=k, t=t, v=10.0,
                       fuel_g=0.0, elec_J=0.0, soc=None, pred_t=(t,), pred_E=(6e4,),
                       solve_ms=0.0, status="optimal", pid=1)


def core(bus):
    c = AgentCore(bus, KEYS, AgentSpec("v02", "cv", "N", 2.0, 10.0), P, pid=7)
    c.start()
    return c


def test_relays_before_the_assignment_are_kept():
    with InMemoryBus() as bus:
        c = core(bus)
        for k in range(3):  # the relay subscription fires before the assign one
            bus.publish(KEYS.relay("v02"), plan("v01", k, 0.2 * k).encode())
        assert c.tracks == {}
        bus.publish(KEYS.assign("v02"), AssignMessage("v02", 2, "N", 2.0, "v01", None,
                                                      None).encode())
        assert len(c.tracks["v01"].plans) == 3
        assert not c.stats.dropped


def test_bad_relays_are_dropped_and_counted_not_raised():
    with InMemoryBus() as bus:
        c = core(bus)
        bus.publish(KEYS.assign("v02"), AssignMessage("v02", 2, "N", 2.0, "v01", None,
                                                      None).encode())
        bus.publish(KEYS.relay("v02"), b"\x93not a message")
        bus.publish(KEYS.relay("v02"), plan("v09", 0, 0.0).encode())  # not a predecessor
        bus.publish(KEYS.relay("v02"), plan("v01", 5, 1.0).encode())  # k out of order
        bus.publish(KEYS.assign("v02"), b"junk")
        assert c.stats.dropped == {"undecodable": 2, "unexpected_sender": 1, "out_of_order": 1}
        assert not c.ready()  # still waiting for v01's plans, but alive


def test_crash_at_k_is_validated():
    import pytest

    from signalfree.common.errors import ConfigError
    from signalfree.vehicle_agent.agent import AgentConfig

    spec = AgentSpec("v01", "cv", "N", 0.0, 10.0)
    assert AgentConfig("tcp/127.0.0.1:7447", "r1", spec, {}).crash_at_k is None
    assert AgentConfig("tcp/127.0.0.1:7447", "r1", spec, {}, crash_at_k=20).crash_at_k == 20
    for bad in (-1, 1.5, True, "20"):
        with pytest.raises(ConfigError, match="crash_at_k"):
            AgentConfig("tcp/127.0.0.1:7447", "r1", spec, {}, crash_at_k=bad)


def test_a_vanished_predecessors_own_predecessors_are_inherited():
    from signalfree.common.messages import EventMessage

    with InMemoryBus() as bus:
        c = core(bus)
        bus.publish(KEYS.assign("v02"), AssignMessage("v02", 3, "N", 2.0, None, "v01",
                                                      None).encode())
        bus.publish(KEYS.relay("v02"), plan("v01", 0, 0.0).encode())
        bus.publish(KEYS.relay("v02"), EventMessage(
            "vanished", "v01", 0.0, "coordinator",
            {"inherit": {"v02": [["lateral", "v00"]], "v09": [["leader", "v07"]]}}).encode())
        assert c.inherited == {"v00": "lateral"} and c.tracks["v01"].finished
        bus.publish(KEYS.relay("v02"), plan("v00", 0, 0.0).encode())
        assert len(c.tracks["v00"].plans) == 1 and not c.stats.dropped
        assert not c.ready()  # v00's plan current at t = 2 s is not known yet
