"""A restarted coordinator over the in-memory bus: rejoins, plans that come before them, and
announcements held until the live CAVs are back."""

from __future__ import annotations

from test_coordinator_node import KEYS, RUN, Agent, FakeTimers, Tap

from signalfree.common.bus import InMemoryBus
from signalfree.common.messages import PlanMessage, RejoinMessage, decode_message
from signalfree.coordinator.node import Coordinator


def rejoin_parts(agent: Agent, own: list[bytes], sets: dict[str, list[bytes]]):
    a = agent.assign
    sources = [(agent.vid, own)] + list(sets.items())
    return [RejoinMessage(vid=agent.vid, vtype="shev", direction=agent.direction, t=agent.t0,
                          v=8.0, pid=agent.pid, order=a.order, leader=a.leader,
                          lateral=a.lateral, opposite=a.opposite, inherited=(), part=i,
                          parts=len(sources), source=src, plans=tuple(plans)).encode()
            for i, (src, plans) in enumerate(sources)]


def test_real_time_restart_rebuilds_relays_what_was_missed_and_holds_new_cavs():
    with InMemoryBus() as bus:
        tap = Tap(bus)
        old = Coordinator(bus, RUN)
        old.start()
        v1 = Agent(bus, "v1", "N", 0.0).go()
        v2 = Agent(bus, "v2", "N", 1.0).go()
        own1 = [v1.plan(k) for k in range(3)]
        own2 = [v2.plan(0)]
        assert [PlanMessage.decode(p).k for p in tap.relays("v2")] == [0, 1, 2]
        old.close()  # the crash: nobody relays v1's plan 3
        own1.append(v1.make_plan(3).encode())
        bus.publish(KEYS.plan("v1"), own1[-1])
        timers = FakeTimers()
        new = Coordinator(bus, RUN, restarted=True, timer=timers)
        new.start()
        v3 = Agent(bus, "v3", "N", 2.0).go()  # a new CAV: held until v1 and v2 are back
        assert v3.assign is None
        early = v1.plan(4)  # before v1's rejoin: it waits for it
        for part in rejoin_parts(v1, own1, {}):
            bus.publish(KEYS.rejoin("v1"), part)
        assert v3.assign is None  # v2 has not rejoined yet, and lacks v1's plans 3 and 4
        assert [PlanMessage.decode(p).k for p in tap.relays("v2")] == [0, 1, 2]
        for part in rejoin_parts(v2, own2, {"v1": own1[:3]}):
            bus.publish(KEYS.rejoin("v2"), part)
        relayed = [decode_message(p) for p in tap.relays("v2")]
        assert [(m.vid, m.k) for m in relayed] == [("v1", k) for k in range(5)]
        assert tap.relays("v2")[-1] == early  # byte for byte
        # both rejoins answered with their assignment; v3, alive but never rejoining (a new
        # CAV, or one whose announcement a cache replayed?), is taken at the rebuild timeout
        assert [a.order for a in tap.assigns("v1")] == [1, 1]
        assert [a.order for a in tap.assigns("v2")] == [2, 2]
        assert v3.assign is None
        assert timers.fire_due() == 1
        assert (v3.assign.order, v3.assign.leader) == (3, "v2")
        assert [e.vid for e in tap.events("rejoined")] == ["v1", "v2"]
        assert new.counters.dropped_total == 0
        new.close()


def test_the_rebuild_stops_waiting_for_a_cav_that_never_rejoins():
    with InMemoryBus() as bus:
        old = Coordinator(bus, RUN)
        old.start()
        v1 = Agent(bus, "v1", "N", 0.0).go()
        old.close()
        timers = FakeTimers()
        new = Coordinator(bus, RUN, restarted=True, timer=timers)
        new.start()
        v2 = Agent(bus, "v2", "E", 1.0).go()
        assert v2.assign is None and v1.assign.order == 1
        assert timers.fire_due() == 1  # the rebuild timeout: go on without v1
        assert v2.assign is not None
        new.close()


def test_announcements_held_in_the_rebuild_are_ordered_by_admission_time_not_receipt():
    # real time: after a restart the CAVs that were waiting for the coordinator all announce
    # at once, in any order; a later CAV taken first would be ordered before one that is
    # already at the zone ahead of it in its lane (a rear-end at the entry, measured in a
    # 20-CAV --realtime 1 coordinator restart)
    with InMemoryBus() as bus:
        old = Coordinator(bus, RUN)
        old.start()
        v1 = Agent(bus, "v1", "N", 0.0).go()
        old.close()
        timers = FakeTimers()
        new = Coordinator(bus, RUN, restarted=True, timer=timers)
        new.start()
        late = Agent(bus, "v3", "N", 2.0).go()  # received first, admitted last
        early = Agent(bus, "v2", "N", 1.0).go()
        assert late.assign is None and early.assign is None  # held: v1 has not rejoined
        for part in rejoin_parts(v1, [v1.plan(0)], {}):
            bus.publish(KEYS.rejoin("v1"), part)
        assert timers.fire_due() == 1  # the rebuild ends (the new CAVs never rejoin)
        assert (early.assign.order, early.assign.leader) == (2, "v1")
        assert (late.assign.order, late.assign.leader) == (3, "v2")
        new.close()
