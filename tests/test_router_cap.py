"""The router's per-sender cap (``zenoh_security.VEHICLE_KEY_HZ``, Zenoh's downsampling), on real
Zenoh sessions of a secure router: a flood on one vehicle's plan key is cut where it enters the
router, while another vehicle's plans all arrive. Event-triggered: counts of what arrived, no
timing."""

from __future__ import annotations

import threading

import pytest
import zenoh

from signalfree.common import zenoh_security
from signalfree.common.keys import RunKeys
from signalfree.common.zenoh_bus import ZenohBus
from signalfree.common.zenoh_config import client_config, endpoint_for, free_port, router_config
from signalfree.common.zenoh_security import create_materials, downsampling_list

pytestmark = pytest.mark.slow

KEYS = RunKeys("cap")
HZ = 1000.0  # [1/s per key]
FLOOD_MIN = 50_000  # puts, at least
OTHERS = 30  # the other vehicle's plans


def test_the_downsampling_rules_cover_each_vehicle_key_only():
    from signalfree.common.access import Role

    nodes = {"coordinator": Role.COORDINATOR, "v1": Role.VEHICLE, "v2": Role.VEHICLE}
    [item] = downsampling_list(KEYS.run_id, nodes, HZ)
    assert item["flows"] == ["ingress"] and item["messages"] == ["put"]
    assert {r["key_expr"] for r in item["rules"]} == {
        KEYS.announce(v) for v in ("v1", "v2")} | {KEYS.plan(v) for v in ("v1", "v2")} | {
        KEYS.agent_event(v) for v in ("v1", "v2")} | {KEYS.rejoin(v) for v in ("v1", "v2")}
    assert all(r["freq"] == HZ for r in item["rules"])
    assert downsampling_list(KEYS.run_id, {"coordinator": Role.COORDINATOR}, HZ) == []


def test_a_flood_on_one_vehicle_key_is_capped_at_the_router_and_another_vehicle_gets_through(
        tmp_path, monkeypatch):
    monkeypatch.setattr(zenoh_security, "VEHICLE_KEY_HZ", HZ)
    m = create_materials(tmp_path / "creds", KEYS.run_id, ["v1", "v2"], tls=False)
    port = free_port()
    endpoint = endpoint_for(port)
    flood_plan, flood_done = KEYS.plan("v1"), KEYS.agent_event("v1")
    arrived = {"flood": 0, "other": [], "done": False}
    cond = threading.Condition()

    def seen(key: str, payload: bytes) -> None:
        with cond:
            if key == flood_plan:
                arrived["flood"] += 1
            elif key == flood_done:
                arrived["done"] = True
            else:
                arrived["other"].append(payload)
            cond.notify_all()

    with zenoh.open(router_config(port, security=m)), \
            ZenohBus.open(client_config(endpoint, security=m.node("recorder"))) as sub, \
            ZenohBus.open(client_config(endpoint, security=m.node("v2"))) as other, \
            zenoh.open(client_config(endpoint, security=m.node("v1"))) as flooder:
        sub.subscribe_sequenced(f"sf/{KEYS.run_id}/cav/*/plan", lambda k, p, sn: seen(k, p))
        sub.subscribe_sequenced(flood_done, lambda k, p, sn: seen(k, p))
        pub = flooder.declare_publisher(flood_plan,
                                        congestion_control=zenoh.CongestionControl.DROP)
        # the subscriber is routed once one message of the other vehicle arrives
        other.publish(KEYS.plan("v2"), b"0")
        with cond:
            assert cond.wait_for(lambda: arrived["other"], 60)
        sent = 0
        stop = threading.Event()

        def other_vehicle() -> None:  # one plan after the other has arrived (event-triggered)
            for i in range(1, OTHERS):
                other.publish(KEYS.plan("v2"), str(i).encode())
                with cond:
                    if not cond.wait_for(lambda: len(arrived["other"]) > i, 60):
                        return
            stop.set()

        t = threading.Thread(target=other_vehicle)
        t.start()
        while not (stop.is_set() and sent >= FLOOD_MIN):
            for _ in range(1000):
                pub.put(b"flood")
            sent += 1000
            if not t.is_alive() and not stop.is_set():
                break
        t.join()
        flooder.put(flood_done, b"done")  # after the flood, on the same session
        with cond:
            assert cond.wait_for(lambda: arrived["done"], 60)
            flood, others = arrived["flood"], list(arrived["other"])
    # every plan of the other vehicle arrived, in order, while v1 flooded
    assert others == [str(i).encode() for i in range(OTHERS)]
    # and the flood was cut at the router: some got through, but not one in ten
    assert 1 <= flood < sent // 10, (flood, sent)
