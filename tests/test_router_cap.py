"""The router's per-sender cap (``zenoh_security.VEHICLE_KEY_HZ``, Zenoh's downsampling; off by
default): the rules it writes. Its effect on a flood is measured by ``benchmarks/attacks.py
--cap-hz``, not tested here: Zenoh's downsampling is a minimum interval per key and session, so
whether a flood is cut below a given share, or another vehicle's back-to-back plans pass, depends
on how fast the machine sends them (docs/security.md, "Limits")."""

from __future__ import annotations

from signalfree.common.keys import RunKeys
from signalfree.common.zenoh_security import downsampling_list

KEYS = RunKeys("cap")
HZ = 1000.0  # [1/s per key]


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


def test_the_router_config_caps_only_when_asked(tmp_path, monkeypatch):
    from signalfree.common import zenoh_security
    from signalfree.common.zenoh_security import create_materials, router_part

    m = create_materials(tmp_path / "creds", KEYS.run_id, ["v1"], tls=False)
    assert "downsampling" not in router_part(m)  # the default: off
    monkeypatch.setattr(zenoh_security, "VEHICLE_KEY_HZ", HZ)
    [item] = router_part(m)["downsampling"]
    assert {r["key_expr"] for r in item["rules"]} >= {KEYS.plan("v1")}
