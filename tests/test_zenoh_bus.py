"""ZenohBus and the config builder on real Zenoh sessions, all in this process, on loopback.

A router session and two client sessions, built with ``zenoh_config``. Every wait is on a
threading.Event/Condition with a timeout; readiness comes from liveliness tokens declared after
the subscriber they vouch for.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest

from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.keys import RunKeys
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import (
    check_endpoint,
    client_config,
    client_config_dict,
    config_text,
    endpoint_for,
    free_port,
    peer_listener_dict,
    peer_pair_configs,
    router_config_dict,
)

KEYS = RunKeys("rzb")
TIMEOUT_S = 30.0  # a safety net on waits for events, never a trigger


class Inbox:
    """Collects (key, payload) from a handler; wait for a count with a Condition."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        with self._cond:
            self.items.append((key, payload))
            self._cond.notify_all()

    def wait(self, n: int, timeout_s: float = TIMEOUT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.items) >= n, timeout=timeout_s)


class Liveliness:
    """on_alive/on_gone recorder with per-key events."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str]] = []
        self._cond = threading.Condition()

    def alive(self, key: str) -> None:
        with self._cond:
            self.events.append(("alive", key))
            self._cond.notify_all()

    def gone(self, key: str) -> None:
        with self._cond:
            self.events.append(("gone", key))
            self._cond.notify_all()

    def wait(self, what: str, key: str, timeout_s: float = TIMEOUT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: (what, key) in self.events, timeout=timeout_s)


@pytest.fixture(scope="module")
def router() -> Iterator:
    with open_router() as r:
        yield r


@pytest.fixture
def pair(router) -> Iterator[tuple[ZenohBus, ZenohBus]]:
    with ZenohBus.open(client_config(router.endpoint)) as a, \
            ZenohBus.open(client_config(router.endpoint)) as b:
        yield a, b


def subscribe_ready(sub_bus: ZenohBus, pub_bus: ZenohBus, key_expr: str, handler,
                    token_key: str) -> None:
    """Subscribe on ``sub_bus``, then declare a token; return once ``pub_bus`` sees it."""
    sub_bus.subscribe(key_expr, handler)
    seen = Liveliness()
    watch = pub_bus.watch_liveliness(token_key, seen.alive, seen.gone)
    sub_bus.liveliness_token(token_key)
    assert seen.wait("alive", token_key), "readiness token never seen"
    watch.undeclare()


# -- zenoh_config --------------------------------------------------------------------------
def test_free_port_is_bindable_on_loopback() -> None:
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_configs_are_loopback_only_with_scouting_off() -> None:
    port = free_port()
    for cfg in (router_config_dict(port), client_config_dict(endpoint_for(port)),
                client_config_dict(endpoint_for(port), mode="peer"), peer_listener_dict(port)):
        assert cfg["scouting"]["multicast"]["enabled"] is False
        assert cfg["scouting"]["gossip"]["enabled"] is False
        for ep in cfg["listen"]["endpoints"] + cfg["connect"]["endpoints"]:
            assert ep == f"tcp/127.0.0.1:{port}"
        assert json.loads(config_text(cfg)) == cfg  # printable, and JSON is JSON5
    assert router_config_dict(port)["mode"] == "router"
    assert router_config_dict(port)["connect"]["endpoints"] == []
    assert client_config_dict(endpoint_for(port))["listen"]["endpoints"] == []  # listens nowhere


@pytest.mark.parametrize("endpoint", [
    "tcp/0.0.0.0:7447", "tcp/localhost:7447", "tcp/192.168.1.2:7447", "udp/127.0.0.1:7447",
    "tcp/[::1]:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/127.0.0.1:70000",
    "tcp/127.0.0.1:7447#iface=eth0", "tcp/router:7447", "127.0.0.1:7447", "",
])
def test_non_loopback_endpoints_are_config_errors(endpoint: str) -> None:
    with pytest.raises(ConfigError):
        check_endpoint(endpoint)
    with pytest.raises(ConfigError):
        client_config_dict(endpoint)


def test_the_remote_opt_in_allows_only_what_it_names() -> None:
    # other hosts' addresses and names, for connecting; 0.0.0.0 only as a listen endpoint
    for endpoint in ("tcp/router:7447", "tcp/router-a.example:7447", "tcp/192.168.1.2:7447"):
        assert check_endpoint(endpoint, allow_remote=True) == endpoint
        assert client_config_dict(endpoint, allow_remote=True)["connect"]["endpoints"] \
            == [endpoint]
        assert router_config_dict(7447, connect=[endpoint], allow_remote=True)[
            "connect"]["endpoints"] == [endpoint]
    with pytest.raises(ConfigError, match="listen address"):
        check_endpoint("tcp/0.0.0.0:7447", allow_remote=True)
    with pytest.raises(ConfigError, match="listen address"):
        router_config_dict(7447, connect=["tcp/0.0.0.0:7448"], allow_remote=True)
    for never in ("tcp/224.0.0.224:7447", "tcp/255.255.255.255:7447", "udp/10.0.0.1:7447",
                  "tcp/[::1]:7447", "tcp/localhost:7447", "tcp/10.0.0.1:7447#iface=eth0",
                  "tcp/10.0.0.300:7447", "tcp/-x:7447"):
        with pytest.raises(ConfigError):
            check_endpoint(never, allow_remote=True)
    listen = router_config_dict(listen="tcp/0.0.0.0:7447", allow_remote=True)
    assert listen["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert router_config_dict(listen="tcp/127.0.0.1:7447")["listen"]["endpoints"] \
        == ["tcp/127.0.0.1:7447"]  # a loopback listen endpoint needs no opt-in
    with pytest.raises(ConfigError, match="--allow-remote"):
        router_config_dict(listen="tcp/0.0.0.0:7447")
    with pytest.raises(ConfigError):
        router_config_dict(7447, listen="tcp/127.0.0.1:7447")
    with pytest.raises(ConfigError):
        client_config_dict(endpoint_for(7447), mode="router")


@pytest.mark.parametrize("endpoint", ["tcp/10.0.0.1:7447", "tcp/router:7447"])
def test_a_remote_endpoint_without_the_opt_in_names_the_flag(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="--allow-remote") as info:
        router_config_dict(7447, connect=[endpoint])
    assert "\n" not in str(info.value)


def test_router_links_default_to_none_and_are_retried_for_ever() -> None:
    alone = router_config_dict(7447)["connect"]
    assert alone["endpoints"] == []
    linked = router_config_dict(7448, connect=[endpoint_for(7447), endpoint_for(7449)])
    assert linked["connect"]["endpoints"] == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7449"]
    assert linked["connect"]["timeout_ms"] == -1  # never gives up
    assert linked["connect"]["exit_on_failure"] is False
    assert linked["listen"]["endpoints"] == ["tcp/127.0.0.1:7448"]
    assert linked["scouting"]["multicast"]["enabled"] is False


@pytest.mark.parametrize("connect, needle", [
    (["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447"], "twice"),
    (["tcp/127.0.0.1:7448"], "its own"),
    (["127.0.0.1:7447"], "does not parse"),
    (["tcp/127.0.0.1:99999"], "port"),
    ("tcp/127.0.0.1:7447", "list"),
])
def test_bad_connect_endpoints_are_one_line_config_errors(connect, needle) -> None:
    with pytest.raises(ConfigError, match=needle) as info:
        router_config_dict(7448, connect=connect)
    assert "\n" not in str(info.value)


# -- pub/sub -------------------------------------------------------------------------------
def test_publish_subscribe_across_sessions_in_order(pair) -> None:
    a, b = pair
    inbox = Inbox()
    subscribe_ready(b, a, KEYS.all_plans(), inbox, KEYS.alive("sub-b"))
    payloads = [f"plan {i}".encode() for i in range(300)]
    for i, p in enumerate(payloads):
        a.publish(KEYS.plan(f"v{i % 3}"), p)
    a.publish(KEYS.event(), b"not a plan")  # not matched by the subscription
    assert inbox.wait(300)
    assert [p for _, p in inbox.items] == payloads  # reliable, BLOCK: none lost, in order
    assert {k for k, _ in inbox.items} == {KEYS.plan(f"v{i}") for i in range(3)}


def test_wildcard_everything_and_own_session_delivery(pair) -> None:
    a, b = pair
    remote, local = Inbox(), Inbox()
    subscribe_ready(b, a, KEYS.everything(), remote, KEYS.alive("sub-b2"))
    a.subscribe(KEYS.event(), local)  # same session as the publisher: delivered locally
    a.publish(KEYS.event(), b"e1")
    a.publish(KEYS.assign("v1"), b"a1")
    assert remote.wait(2) and local.wait(1)
    assert remote.items == [(KEYS.event(), b"e1"), (KEYS.assign("v1"), b"a1")]
    assert local.items == [(KEYS.event(), b"e1")]


def test_a_released_key_loses_its_publisher_and_publishes_again(pair) -> None:
    a, b = pair
    inbox = Inbox()
    subscribe_ready(b, a, KEYS.relay("v9"), inbox, KEYS.alive("sub-release"))
    a.publish(KEYS.relay("v9"), b"before")
    assert KEYS.relay("v9") in a._publishers
    a.release(KEYS.relay("v9"))
    a.release(KEYS.relay("v9"))  # nothing left: a no-op
    a.release(KEYS.relay("never-published"))
    assert KEYS.relay("v9") not in a._publishers
    a.publish(KEYS.relay("v9"), b"after")  # a new publisher
    assert inbox.wait(2)
    assert [p for _, p in inbox.items] == [b"before", b"after"]


def test_a_raising_handler_keeps_its_subscription(pair) -> None:
    a, b = pair
    inbox = Inbox()

    def flaky(key: str, payload: bytes) -> None:
        inbox(key, payload)
        if payload == b"boom":
            raise RuntimeError("handler bug")

    subscribe_ready(b, a, KEYS.event(), flaky, KEYS.alive("sub-flaky"))
    a.publish(KEYS.event(), b"boom")
    a.publish(KEYS.event(), b"after")
    assert inbox.wait(2)
    assert [p for _, p in inbox.items] == [b"boom", b"after"]


def test_undeclared_subscriber_stops_receiving(pair) -> None:
    a, b = pair
    first, second = Inbox(), Inbox()
    sub = b.subscribe(KEYS.event(), first)
    subscribe_ready(b, a, KEYS.event(), second, KEYS.alive("sub-undeclare"))
    a.publish(KEYS.event(), b"1")
    assert first.wait(1) and second.wait(1)
    sub.undeclare()
    sub.undeclare()  # idempotent
    # Readiness again: a token after the undeclaration orders it before the next publish.
    seen = Liveliness()
    a.watch_liveliness(KEYS.alive("undeclared"), seen.alive, seen.gone)
    b.liveliness_token(KEYS.alive("undeclared"))
    assert seen.wait("alive", KEYS.alive("undeclared"))
    a.publish(KEYS.event(), b"2")
    assert second.wait(2)
    assert [p for _, p in first.items] == [b"1"]


# -- liveliness ----------------------------------------------------------------------------
def test_liveliness_alive_then_gone_on_undeclare(pair) -> None:
    a, b = pair
    seen = Liveliness()
    b.watch_liveliness(KEYS.all_alive(), seen.alive, seen.gone)
    token = a.liveliness_token(KEYS.alive("v1"))
    assert seen.wait("alive", KEYS.alive("v1"))
    token.undeclare()
    assert seen.wait("gone", KEYS.alive("v1"))


def test_liveliness_history_reports_tokens_already_there(pair) -> None:
    a, b = pair
    a.liveliness_token(KEYS.alive("early"))
    a.liveliness_token(KEYS.coordinator_alive())
    # the token must have reached the router before b asks: readiness through a watcher
    probe = Liveliness()
    b.watch_liveliness(KEYS.coordinator_alive(), probe.alive, probe.gone)
    assert probe.wait("alive", KEYS.coordinator_alive())
    seen = Liveliness()
    b.watch_liveliness(KEYS.all_alive(), seen.alive, seen.gone)
    assert seen.wait("alive", KEYS.alive("early"))
    assert ("alive", KEYS.coordinator_alive()) not in seen.events  # not matched


def test_liveliness_gone_when_the_session_closes(router) -> None:
    seen = Liveliness()
    with ZenohBus.open(client_config(router.endpoint)) as watcher:
        watcher.watch_liveliness(KEYS.all_alive(), seen.alive, seen.gone)
        owner = ZenohBus.open(client_config(router.endpoint))
        owner.liveliness_token(KEYS.alive("v9"))
        assert seen.wait("alive", KEYS.alive("v9"))
        owner.close()  # no undeclare: the session going is enough
        assert seen.wait("gone", KEYS.alive("v9"))
        owner.close()  # idempotent


def test_closed_bus(router) -> None:
    bus = ZenohBus.open(client_config(router.endpoint))
    bus.close()
    assert bus.closed and bus.session.is_closed()
    bus.publish(KEYS.event(), b"dropped")  # a no-op, as on a closed InMemoryBus
    with pytest.raises(SignalfreeError):
        bus.subscribe(KEYS.event(), lambda k, p: None)
    with pytest.raises(SignalfreeError):
        bus.liveliness_token(KEYS.alive("late"))


# -- opening -------------------------------------------------------------------------------
def test_peer_pair_configs_talk_directly() -> None:
    listener, connector = peer_pair_configs()
    with ZenohBus.open(listener) as a, ZenohBus.open(connector) as b:
        inbox = Inbox()
        subscribe_ready(b, a, KEYS.event(), inbox, KEYS.alive("peer-b"))
        a.publish(KEYS.event(), b"peer")
        assert inbox.wait(1)


def test_client_without_router_fails_at_once() -> None:
    with pytest.raises(ConfigError, match="cannot open"):
        ZenohBus.open(client_config(endpoint_for(free_port())))


def test_router_on_a_taken_port_is_a_config_error(router) -> None:
    with pytest.raises(ConfigError, match="cannot open a router"):
        open_router(router.port)


def test_router_process_ready_line_and_sigterm(tmp_path) -> None:
    """``python -m signalfree.launch.router``: ready line, clients connect, SIGTERM -> 0."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "signalfree.launch.router", "--port",
                             str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        line = read_line(proc, TIMEOUT_S)
        assert line == f"router ready tcp/127.0.0.1:{port}"
        with ZenohBus.open(client_config(endpoint_for(port))) as a, \
                ZenohBus.open(client_config(endpoint_for(port))) as b:
            inbox = Inbox()
            subscribe_ready(b, a, KEYS.event(), inbox, KEYS.alive("through-router"))
            a.publish(KEYS.event(), b"via process")
            assert inbox.wait(1)
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(TIMEOUT_S) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_router_process_refuses_a_foreign_listen_address() -> None:
    proc = subprocess.run([sys.executable, "-m", "signalfree.launch.router", "--listen",
                           "tcp/10.1.2.3:7447"], capture_output=True, text=True,
                          timeout=TIMEOUT_S * 2, start_new_session=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("ConfigError:")


def read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The first stdout line of ``proc``, or fail after ``timeout_s``."""
    box: list[str] = []
    done = threading.Event()

    def reader() -> None:
        box.append(proc.stdout.readline().strip())
        done.set()

    threading.Thread(target=reader, daemon=True).start()
    assert done.wait(timeout_s), "no ready line"
    return box[0]


CHILD_WITH_TOKEN = """
import sys
from signalfree.common.zenoh_bus import ZenohBus
from signalfree.common.zenoh_config import client_config
bus = ZenohBus.open(client_config(sys.argv[1]))
bus.liveliness_token(sys.argv[2])
print("ready", flush=True)
sys.stdin.read()  # until killed
"""


def test_liveliness_gone_when_the_owning_process_is_killed(router) -> None:
    key = KEYS.alive("killed")
    seen = Liveliness()
    with ZenohBus.open(client_config(router.endpoint)) as watcher:
        watcher.watch_liveliness(key, seen.alive, seen.gone)
        proc = subprocess.Popen([sys.executable, "-c", CHILD_WITH_TOKEN, router.endpoint, key],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            assert read_line(proc, TIMEOUT_S) == "ready"
            assert seen.wait("alive", key)
            os.killpg(proc.pid, signal.SIGKILL)
            assert seen.wait("gone", key)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            proc.stdin.close()
            proc.stdout.close()
