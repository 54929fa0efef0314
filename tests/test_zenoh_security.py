"""Credentials, access control and TLS on real Zenoh sessions (one process, loopback).

Readiness without sleeps: a receiver declares its subscriptions, then a liveliness token; a
sender that sees the token knows the subscriptions are routed. Absence of a forged message is
shown by order: the forger sends the forged message, then one on a key it owns, over the same
session and router; when the second arrives the first would have arrived before it.

Forgeries go out with ``session.put`` as an attacker's own client would (no publisher, so no
write-side filtering in the forger's session): what stops them is the router.
"""

from __future__ import annotations

import json
import threading

import pytest

from signalfree.common.errors import ConfigError, CredentialsError
from signalfree.common.keys import RunKeys
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import client_config, client_config_dict, to_zenoh
from signalfree.common.zenoh_security import (
    COORDINATOR,
    LAUNCHER,
    RECORDER,
    Role,
    acl_dict,
    check_node,
    create_materials,
    load_materials,
)

RUN = "rsec"
KEYS = RunKeys(RUN)


@pytest.fixture(scope="module", params=[False, True], ids=["usrpwd", "mtls"])
def secured(request, tmp_path_factory):
    materials = create_materials(tmp_path_factory.mktemp("materials"), RUN, ["v1", "v2"],
                                 tls=request.param)
    with open_router(security=materials) as router:
        yield materials, router


class Inbox:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.got: list[tuple[str, bytes]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        with self.cond:
            self.got.append((key, payload))
            self.cond.notify_all()

    def wait_for(self, key: str, payload: bytes) -> list[tuple[str, bytes]]:
        with self.cond:
            if not self.cond.wait_for(lambda: (key, payload) in self.got, timeout=20.0):
                raise AssertionError(f"{key} {payload!r} never arrived; got {self.got}")
            return list(self.got)


def ready(bus: ZenohBus, token_key: str) -> None:
    seen = threading.Event()
    handle = bus.watch_liveliness(token_key, lambda _: seen.set(), lambda _: None)
    assert seen.wait(20.0), f"{token_key} never appeared"
    handle.undeclare()


def forge(bus: ZenohBus, key: str) -> None:
    bus.session.put(key, b"forged")


def open_as(router, materials, name: str) -> ZenohBus:
    return ZenohBus.open(client_config(router.endpoint, security=materials.node(name)))


def test_no_credentials_is_refused_at_connect(secured):
    materials, router = secured
    with pytest.raises(ConfigError, match="cannot open"):
        ZenohBus.open(client_config(router.endpoint.replace("tls/", "tcp/")))


def test_a_wrong_password_is_refused_at_connect(secured, tmp_path):
    materials, router = secured
    config = client_config_dict(router.endpoint, security=materials.node("v1"))
    config["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    with pytest.raises(ConfigError, match="cannot open"):
        ZenohBus.open(to_zenoh(config))


def test_tls_needs_a_client_certificate(secured):
    materials, router = secured
    if not materials.tls:
        pytest.skip("TLS only")
    config = client_config_dict(router.endpoint, security=materials.node("v1"))
    tls = config["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    with pytest.raises(ConfigError, match="cannot open"):
        ZenohBus.open(to_zenoh(config))


def test_a_vehicle_publishes_its_own_keys_and_no_one_elses(secured):
    materials, router = secured
    with open_as(router, materials, COORDINATOR) as coord, \
            open_as(router, materials, RECORDER) as rec, \
            open_as(router, materials, "v1") as v1, open_as(router, materials, "v2") as v2:
        at_coord, at_recorder, at_v1 = Inbox(), Inbox(), Inbox()
        coord.subscribe(KEYS.all_plans(), at_coord)
        coord.subscribe(KEYS.all_announces(), at_coord)
        rec.subscribe(KEYS.everything(), at_recorder)
        rec.liveliness_token(KEYS.recorder_alive())
        v1.subscribe(KEYS.assign("v1"), at_v1)
        v1.subscribe(KEYS.relay("v1"), at_v1)
        v1.liveliness_token(KEYS.alive("v1"))
        coord.liveliness_token(KEYS.coordinator_alive())
        ready(v2, KEYS.coordinator_alive())  # a vehicle may watch the coordinator's token
        ready(coord, KEYS.alive("v1"))
        with open_as(router, materials, LAUNCHER) as launcher:
            ready(launcher, KEYS.recorder_alive())
        # v2 forges every kind of message for v1 and the coordinator, then says its own
        forged = [KEYS.plan("v1"), KEYS.announce("v1"), KEYS.agent_event("v1"),
                  KEYS.assign("v1"), KEYS.relay("v1"), KEYS.event()]
        for key in forged:
            forge(v2, key)
        v2.publish(KEYS.plan("v2"), b"v2 own")
        v1.publish(KEYS.plan("v1"), b"v1 own")
        coord.publish(KEYS.assign("v1"), b"genuine assign")
        got = at_coord.wait_for(KEYS.plan("v2"), b"v2 own")
        assert (KEYS.plan("v1"), b"forged") not in got
        assert (KEYS.announce("v1"), b"forged") not in got
        assert at_coord.wait_for(KEYS.plan("v1"), b"v1 own")
        seen = at_recorder.wait_for(KEYS.plan("v2"), b"v2 own")
        assert [k for k, p in seen if p == b"forged"] == []
        assert at_v1.wait_for(KEYS.assign("v1"), b"genuine assign") == [
            (KEYS.assign("v1"), b"genuine assign")]


def test_a_vehicle_cannot_publish_coordinator_keys_nor_another_token(secured):
    materials, router = secured
    with open_as(router, materials, RECORDER) as rec, \
            open_as(router, materials, "v2") as v2:
        at_recorder = Inbox()
        rec.subscribe(KEYS.everything(), at_recorder)
        alive: list[str] = []
        rec.watch_liveliness(KEYS.everything(), alive.append, lambda _: None)
        rec.liveliness_token(KEYS.recorder_alive())
        with open_as(router, materials, LAUNCHER) as launcher:
            ready(launcher, KEYS.recorder_alive())
        v2.liveliness_token(KEYS.alive("v1"))  # refused by the router
        v2.liveliness_token(KEYS.coordinator_alive())  # refused
        forge(v2, KEYS.assign("v2"))  # only the coordinator may
        forge(v2, KEYS.relay("v2"))
        v2.liveliness_token(KEYS.alive("v2"))  # its own: allowed, and after the others
        v2.publish(KEYS.plan("v2"), b"marker")
        got = at_recorder.wait_for(KEYS.plan("v2"), b"marker")
        assert [(k, p) for k, p in got if p != b"forged"] == [(KEYS.plan("v2"), b"marker")]
        assert [k for k, p in got if p == b"forged"] == []
        with at_recorder.cond:
            at_recorder.cond.wait_for(lambda: KEYS.alive("v2") in alive, timeout=20.0)
        assert KEYS.alive("v2") in alive
        assert KEYS.alive("v1") not in alive and KEYS.coordinator_alive() not in alive


def test_the_recorder_publishes_nothing(secured):
    materials, router = secured
    with open_as(router, materials, COORDINATOR) as coord, \
            open_as(router, materials, RECORDER) as rec, open_as(router, materials, "v1") as v1:
        at_coord = Inbox()
        coord.subscribe(KEYS.all_plans(), at_coord)
        coord.liveliness_token(KEYS.coordinator_alive())
        ready(rec, KEYS.coordinator_alive())
        ready(v1, KEYS.coordinator_alive())
        forge(rec, KEYS.plan("v1"))
        forge(rec, KEYS.plan("v1"))
        v1.publish(KEYS.plan("v1"), b"v1 own")
        # the recorder's two are sent before v1's is; without the ACL at least the first of
        # them would be there by the time the coordinator has v1's (same router, same wire)
        got = at_coord.wait_for(KEYS.plan("v1"), b"v1 own")
        assert [p for _, p in got] == [b"v1 own"]


# -- the materials, without Zenoh -------------------------------------------------------
def test_materials_round_trip_and_secrets_are_private(tmp_path):
    m = create_materials(tmp_path / "m", RUN, ["v1"], tls=True)
    again = load_materials(tmp_path / "m")
    assert again == m
    assert dict(again.nodes)["v1"] == Role.VEHICLE
    node = m.node("v1")
    assert node.key_file.stat().st_mode & 0o077 == 0
    assert node.credentials_file.stat().st_mode & 0o077 == 0
    with pytest.raises(ConfigError, match="exists"):
        create_materials(tmp_path / "m", RUN, ["v1"], tls=True)


@pytest.mark.parametrize("damage, file, what", [
    (lambda n: n.credentials_file.unlink(), "credentials.json", "missing"),
    (lambda n: n.key_file.unlink(), "key.pem", "missing"),
    (lambda n: n.cert_file.write_bytes(b"junk"), "cert.pem", "not a PEM certificate"),
    (lambda n: n.credentials_file.write_text(json.dumps({"user": "v2", "password": "x"})),
     "credentials.json", "holds the credentials of 'v2'"),
])
def test_missing_or_mismatched_files_name_the_node_and_the_file(tmp_path, damage, file, what):
    m = create_materials(tmp_path / "m", RUN, ["v1", "v2"], tls=True)
    damage(m.node("v1"))
    with pytest.raises(CredentialsError) as err:
        check_node(m.node("v1"))
    assert str(err.value).startswith("v1: ") and f"{file}: {what}" in str(err.value)


def test_a_key_of_another_node_is_a_mismatch(tmp_path):
    m = create_materials(tmp_path / "m", RUN, ["v1", "v2"], tls=True)
    m.node("v1").key_file.write_bytes(m.node("v2").key_file.read_bytes())
    with pytest.raises(CredentialsError, match="does not match"):
        check_node(m.node("v1"))


def test_a_certificate_of_another_run_is_refused(tmp_path):
    m = create_materials(tmp_path / "m", RUN, ["v1"], tls=True)
    other = create_materials(tmp_path / "o", RUN, ["v1"], tls=True)
    for attr in ("cert_file", "key_file"):
        getattr(m.node("v1"), attr).write_bytes(getattr(other.node("v1"), attr).read_bytes())
    with pytest.raises(CredentialsError, match="not issued by the run's CA"):
        check_node(m.node("v1"))


def test_a_missing_manifest_says_how_to_make_one(tmp_path):
    with pytest.raises(CredentialsError, match="signalfree credentials"):
        load_materials(tmp_path, node="v1")


def test_the_acl_denies_by_default_and_names_every_node():
    acl = acl_dict(RUN, {"v1": Role.VEHICLE, "coordinator": Role.COORDINATOR})
    assert acl["default_permission"] == "deny"
    assert [s["usernames"] for s in acl["subjects"]] == [["v1"], ["coordinator"]]
    v1_keys = {k for r in acl["rules"] if r["id"].startswith("s0-publish")
               for k in r["key_exprs"]}
    assert f"sf/{RUN}/cav/v1/plan" in v1_keys and f"sf/{RUN}/cav/v1/assign" not in v1_keys


def test_a_secure_mesh_links_its_routers_and_keeps_the_rules(tmp_path):
    # run --secure --routers N: routers know each other by their certificate's common name
    # (zenoh carries no user name on a router-to-router link); a vehicle on a spoke still
    # says only its own keys
    from signalfree.launch.mesh import open_mesh

    materials = create_materials(tmp_path, RUN, ["v1", "v2"], tls=True)
    with open_mesh(2, RUN, security=materials) as mesh:
        hub, spoke = mesh.routers
        with open_as(hub, materials, COORDINATOR) as coord, \
                open_as(spoke, materials, "v1") as v1, open_as(spoke, materials, "v2") as v2:
            at_coord, at_v1 = Inbox(), Inbox()
            coord.subscribe(KEYS.all_plans(), at_coord)
            v1.subscribe(KEYS.assign("v1"), at_v1)
            v1.liveliness_token(KEYS.alive("v1"))
            coord.liveliness_token(KEYS.coordinator_alive())
            ready(coord, KEYS.alive("v1"))
            ready(v2, KEYS.coordinator_alive())
            forge(v2, KEYS.assign("v1"))
            forge(v2, KEYS.plan("v1"))
            v2.publish(KEYS.plan("v2"), b"v2 own")
            coord.publish(KEYS.assign("v1"), b"genuine assign")
            assert (KEYS.plan("v1"), b"forged") not in at_coord.wait_for(KEYS.plan("v2"),
                                                                         b"v2 own")
            assert at_v1.wait_for(KEYS.assign("v1"), b"genuine assign") == [
                (KEYS.assign("v1"), b"genuine assign")]
