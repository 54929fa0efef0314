"""Integration on real Zenoh in one process: a router, the coordinator, the recorder and three
agents, each with its own loopback session, cross the intersection; the log holds the run."""

from __future__ import annotations

import threading

from signalfree.common.keys import RunKeys
from signalfree.common.params import Params
from signalfree.launch.recording import LogReader, LogWriter
from signalfree.common.scenario import from_vehicles
from signalfree.launch.analysis.assessment import assess
from signalfree.launch.analysis.prices import price
from signalfree.common.messages import decode_message, PlanMessage
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import client_config
from signalfree.coordinator.node import Coordinator
from signalfree.launch.recorder import Recorder
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

P = Params()


def drive(core: AgentCore, errors: list) -> None:
    try:
        while not core.done:
            with core.changed:
                if not core.changed.wait_for(core.ready, timeout=60):
                    raise TimeoutError(f"{core.spec.vid} stalled")
            core.advance()
    except BaseException as exc:  # reported by the test
        errors.append(exc)


def test_three_cavs_over_loopback_zenoh(tmp_path):
    sc = from_vehicles([
        {"arrival_s": 0.0, "v0_mps": 12.0, "direction": "N", "vtype": "shev"},
        {"arrival_s": 1.0, "v0_mps": 9.0, "direction": "E", "vtype": "bev"},
        {"arrival_s": 2.5, "v0_mps": 14.0, "direction": "N", "vtype": "cv"},
    ], P.road, P.body, fleet="mixed", entry_rule="delay")
    keys = RunKeys("itest")
    out = tmp_path / "itest.mcap"
    with open_router() as router:
        buses = [ZenohBus.open(client_config(router.endpoint)) for _ in range(5)]
        try:
            ready = threading.Event()
            buses[0].watch_liveliness(keys.recorder_alive(), lambda k: ready.set(), lambda k: None)
            with LogWriter(out) as writer:
                recorder = Recorder(buses[1], keys, writer, mode="sim")
                recorder.start()
                assert ready.wait(10)
                coordinator = Coordinator(buses[2], keys, roster=sc.roster())
                coordinator.start()
                cores = [AgentCore(bus, keys, AgentSpec(v.vid, v.vtype, v.direction,
                                                        v.admit_s, v.v0_mps), P)
                         for bus, v in zip(buses[2:], sc.vehicles)]
                errors: list = []
                threads = [threading.Thread(target=drive, args=(c, errors)) for c in cores]
                for c in cores:
                    c.start()
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(120)
                assert not errors, errors
                assert recorder.wait_for_exits(3, 30)
                for c in cores:
                    c.stop()
                coordinator.close()
                recorder.stop()
        finally:
            for bus in buses:
                bus.close()
    plans: dict = {}
    with LogReader(out) as reader:
        assert not reader.truncated
        for rec in reader.messages(f"{keys.prefix}/cav/*/plan"):
            msg = decode_message(rec.payload)
            assert isinstance(msg, PlanMessage)
            plans.setdefault(msg.vid, []).append(msg)
        relayed = sum(1 for _ in reader.messages(f"{keys.prefix}/cav/*/relay"))
    assert {v: len(m) for v, m in plans.items()} == {"v01": 81, "v02": 81, "v03": 81}
    assert relayed == 81 * 3  # v02 gets v01's plans; v03 gets v01's (h) and v02's (q)
    assert [m.used for m in plans["v03"]][5][0][0] == "v01"
    assessment = assess(plans, P, scenario=sc, price=price("2022-10"))
    assert assessment.ok, assessment.verdict.to_dict()
