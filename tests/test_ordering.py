"""Crossing-order policies: the order book, the exchange book and the relay under a reordering
policy, the agent's reassignments, and a whole deterministic run."""

from __future__ import annotations

import math

import pytest
from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import ConfigError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import (
    AnnounceMessage,
    AssignMessage,
    PlanMessage,
    ReassignMessage,
    decode_message,
)
from signalfree.common.params import Params
from signalfree.common.scenario import from_vehicles
from signalfree.coordinator.exchange import ExchangeBook
from signalfree.coordinator.node import Coordinator, CoordinatorConfig
from signalfree.coordinator.ordering import (
    ORDER_POLICIES,
    Arrival,
    CrossingOrder,
    MinDelayPolicy,
    OrderPolicy,
    ZoneModel,
    make_policy,
    predecessors_in,
)
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

P = Params()
KEYS = RunKeys("ord")
# N at 0, E at 0.5, S at 0.6 (same speed): FIFO makes S wait for E; S can cross beside N
ARRIVALS = [Arrival("v1", "N", 0.0, 10.0), Arrival("v2", "E", 0.5, 10.0),
            Arrival("v3", "S", 0.6, 10.0)]


def book_of(policy: OrderPolicy, arrivals=ARRIVALS) -> CrossingOrder:
    book = CrossingOrder(policy)
    for a in arrivals:
        book.admit(a)
    book.finish()
    return book


def test_unknown_policy_is_a_config_error() -> None:
    assert ORDER_POLICIES[0] == "fifo"
    with pytest.raises(ConfigError, match="unknown crossing-order policy 'best'"):
        make_policy("best")
    with pytest.raises(ConfigError, match="unknown crossing-order policy"):
        CoordinatorConfig(endpoint="tcp/127.0.0.1:7447", run_id="r1", order="best")


def test_fifo_keeps_admission_order_and_the_exchange_rule() -> None:
    seq = "NENSWWE"
    arrivals = [Arrival(f"v{i}", d, float(i), 8.0) for i, d in enumerate(seq, start=1)]
    book = book_of(make_policy("fifo"), arrivals)
    assert book.crossing_order() == tuple(a.vid for a in arrivals)
    assert book.take_frozen() == list(book.crossing_order())
    assert book.schedule("v7") == [(7.0, ("v2", "v4", "v6"))]  # docs/coordinator.md's table
    assert book.reordered == 0


def test_mindelay_lets_the_opposite_cav_cross_beside_its_partner() -> None:
    book = book_of(make_policy("mindelay"))
    assert book.crossing_order() == ("v1", "v3", "v2")
    assert book.reordered == 1
    assert [book.order_of(v) for v in ("v1", "v3", "v2")] == [1, 2, 3]
    # v2 was first behind v1 only; from v3's admission on, behind v3 (last N/S) too
    assert book.schedule("v2") == [(0.5, (None, "v1", None)), (0.6, (None, "v3", None))]
    assert book.schedule("v3") == [(0.6, (None, None, "v1"))]


def test_a_frozen_cav_is_never_passed() -> None:
    book = book_of(MinDelayPolicy(ZoneModel(), freeze_lead_s=100.0))
    assert book.crossing_order() == ("v1", "v2", "v3")
    assert book.reordered == 0


def test_a_cav_never_passes_its_lane_leader() -> None:
    # v3 (N) behind v1 (N): only the place after v1 is allowed, whatever the model says
    arrivals = [Arrival("v1", "N", 0.0, 10.0), Arrival("v2", "E", 0.5, 10.0),
                Arrival("v3", "N", 0.6, 10.0), Arrival("v4", "N", 0.7, 14.0)]
    order = book_of(make_policy("mindelay"), arrivals).crossing_order()
    lane = [v for v in order if v in ("v1", "v3", "v4")]
    assert lane == ["v1", "v3", "v4"]


def test_the_zone_model() -> None:
    m = ZoneModel()
    # 10 -> 15 m/s at 3 m/s²: 5/3 s over 20.8 m, then 129.2 m at 15 m/s
    assert m.earliest_entry_s(Arrival("a", "N", 1.0, 10.0)) == pytest.approx(
        1.0 + 5 / 3 + (150 - 125 / 6) / 15)
    assert m.occupancy_s == pytest.approx(1.0)
    order = [Arrival("v1", "N", 0.0, 10.0), Arrival("v2", "E", 0.5, 10.0)]
    assert predecessors_in(order, 1) == (None, "v1", None)


def announce(a: Arrival) -> AnnounceMessage:
    return AnnounceMessage(vid=a.vid, vtype="cv", direction=a.direction, t=a.t_s,
                           v=a.v0_mps, pid=1)


def test_exchange_book_releases_final_orders_with_their_reassignments() -> None:
    book = ExchangeBook([(a.vid, a.t_s) for a in ARRIVALS], policy=make_policy("mindelay"))
    released = []
    for a in ARRIVALS:
        released += book.announce(announce(a)).assigned
    assert [(m.vid, m.order) for m in released] == [("v1", 1), ("v3", 2), ("v2", 3)]
    assert book.changes("v2") == (ReassignMessage("v2", 3, "E", 0.6, None, "v3", None,
                                                  "mindelay"),)
    assert book.assignment("v2").lateral == "v1"
    assert book.sources("v2") == ["v1", "v3"]
    assert book.dependents("v3") == ["v2"]
    assert book.ordering_stats()["reordered"] == 1
    with pytest.raises(ConfigError, match="roster"):
        ExchangeBook(None, policy=make_policy("mindelay"))


def test_the_relay_sends_reassignments_first_then_the_assignment() -> None:
    with InMemoryBus() as bus:
        seen: list = []
        bus.subscribe(KEYS.assign("v2"), lambda k, p: seen.append(decode_message(p)))
        with Coordinator(bus, KEYS, roster=[(a.vid, a.t_s) for a in ARRIVALS],
                         order="mindelay"):
            for a in ARRIVALS:
                bus.publish(KEYS.announce(a.vid), announce(a).encode())
        assert [type(m) for m in seen] == [ReassignMessage, AssignMessage]
        assert seen[-1].order == 3


def plan(vid: str, k: int, t: float) -> PlanMessage:
    return PlanMessage(vid=vid, order=1, direction="N", vtype="cv", k=k, t=t, v=10.0,
                       fuel_g=0.0, elec_J=0.0, soc=None, pred_t=(t,), pred_E=(6e4,),
                       solve_ms=0.0, status="optimal", pid=1)


def test_the_agent_waits_for_a_new_predecessor_only_from_its_time() -> None:
    with InMemoryBus() as bus:
        c = AgentCore(bus, KEYS, AgentSpec("v2", "cv", "E", 0.5, 10.0), P, pid=7)
        c.start()
        bus.publish(KEYS.assign("v2"), ReassignMessage(
            "v2", 3, "E", 0.6, None, "v3", None, "mindelay").encode())
        assert c.assign is None and not c.ready()
        bus.publish(KEYS.assign("v2"), AssignMessage("v2", 3, "E", 0.5, None, "v1",
                                                     None).encode())
        assert set(c.tracks) == {"v1", "v3"}
        assert c.predecessors_at(0.5) == (None, "v1", None)
        assert c.predecessors_at(0.6) == (None, "v3", None)
        bus.publish(KEYS.relay("v2"), plan("v1", 0, 0.0).encode())
        bus.publish(KEYS.relay("v2"), plan("v1", 1, 0.7).encode())
        assert c.ready()  # at t = 0.5 only v1 counts, and its plan current at 0.5 is known
        assert not c.stats.dropped
        bus.publish(KEYS.assign("v2"), ReassignMessage(
            "v2", 3, "E", 0.9, None, "v9", None, "mindelay").encode())
        assert c.stats.dropped == {"out_of_order": 1}  # too late: the schedule is in use
        assert c.predecessors_at(1.0) == (None, "v3", None)


def _small_scenario():
    # two platoons on perpendicular axes whose arrivals interleave
    rows = [("N", 0.0), ("E", 1.2), ("S", 1.6), ("W", 2.9), ("N", 3.4), ("E", 4.4),
            ("S", 4.9), ("N", 6.0)]
    return from_vehicles([{"vid": f"v{i + 1}", "vtype": "cv", "direction": d, "arrival_s": t,
                           "v0_mps": 10.0} for i, (d, t) in enumerate(rows)],
                         P.road, P.body, fleet="cv")


def test_a_reordered_run_is_safe_and_bit_identical_twice() -> None:
    from signalfree.launch.analysis.assessment import assess
    from signalfree.launch.inprocess import run_inprocess

    sc = _small_scenario()
    runs = [run_inprocess(sc, P, order="mindelay") for _ in range(2)]
    assert runs[0].ordering["reordered"] >= 1
    strip = lambda r: {v: [(m.k, m.t, m.v, m.order, m.used) for m in ps]
                       for v, ps in r.plans.items()}
    assert strip(runs[0]) == strip(runs[1])
    a = assess(runs[0].plans, P, scenario=sc)
    assert a.ok, [f.message for f in a.verdict.violations]
    assert len(a.travel) == len(sc.vehicles)
    fifo = assess(run_inprocess(sc, P).plans, P, scenario=sc)
    assert all(math.isfinite(t.total_s) for t in fifo.travel.values())
    # the orders the plans carry are the coordinator's final orders, a permutation of 1..n
    assert sorted(ps[0].order for ps in runs[0].plans.values()) == list(range(1, 9))


def test_run_takes_order_and_records_it(capsys) -> None:
    import json

    from signalfree.launch.cli import main

    assert main(["run", "--order", "mindelay", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["order"] == "mindelay"
    assert main(["run", "--order", "mindelay", "--realtime", "2", "--print-config"]) == 2
    assert "needs the deterministic mode" in capsys.readouterr().err
    assert main(["run", "--order", "best", "--print-config"]) == 2


def test_mindelay_keeps_the_final_prefix_state_and_decides_as_from_scratch() -> None:
    from signalfree.common.scenario import generate
    from signalfree.coordinator.ordering import MinDelayPolicy, zone_schedule

    class FromScratch(MinDelayPolicy):
        def _state_after(self, order, lo, earliest, frozen):
            return zone_schedule(order[:lo], earliest, self.model)[1]

    sc = generate(400, 1200.0, seed=4, road=P.road, body=P.body)
    orders = []
    for policy in (make_policy("mindelay", P.road), FromScratch(make_policy("mindelay").model)):
        book = CrossingOrder(policy)
        for v in sc.vehicles:
            book.admit(Arrival(v.vid, v.direction, v.admit_s, v.v0_mps))
        orders.append((book.crossing_order(), book.reordered))
    assert orders[0] == orders[1] and orders[0][1] > 0
