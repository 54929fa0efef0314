"""Routers linked into a mesh, on loopback only: ``launch/mesh.py``, ``signalfree router
--connect`` and ``signalfree run --routers N``.

Real Zenoh sessions in this process (and a router subprocess); every wait is on an event
(a liveliness token seen, a line printed, a message received) with a generous safety timeout.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading

import pytest

from signalfree.common.errors import ConfigError, MeshError
from signalfree.common.keys import RunKeys
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import client_config, endpoint_for, free_port
from signalfree.launch import cli, mesh
from signalfree.launch.mesh import agent_router, check_router_count, open_mesh

KEYS = RunKeys("rmesh")
TIMEOUT_S = 30.0  # a safety net on waits for events, never a trigger


class Inbox:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        with self.cond:
            self.items.append((key, payload))
            self.cond.notify_all()

    def wait(self, n: int) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: len(self.items) >= n, timeout=TIMEOUT_S)


def subscribed_across(sub_bus: ZenohBus, pub_bus: ZenohBus, key: str, inbox: Inbox,
                      token: str) -> None:
    """Subscribe on ``sub_bus``, then declare a token; return once ``pub_bus`` (on another
    router) sees it: the subscription is routed through the mesh."""
    sub_bus.subscribe(key, inbox)
    seen = threading.Event()
    watch = pub_bus.watch_liveliness(token, lambda _k: seen.set(), lambda _k: None)
    sub_bus.liveliness_token(token)
    assert seen.wait(TIMEOUT_S), "the token never crossed the mesh"
    watch.undeclare()


def resent_until_received(pub_bus: ZenohBus, key: str, inbox: Inbox) -> bool:
    """Publish on ``key`` every 20 ms until ``inbox`` has something (True), or give up at the
    safety timeout (False)."""
    for _ in range(int(TIMEOUT_S / 0.02)):
        pub_bus.publish(key, b"probe")
        with inbox.cond:
            if inbox.cond.wait_for(lambda: inbox.items, timeout=0.02):
                return True
    return False


# -- layout ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, 9, -1, 1.5, True, "3"])
def test_router_count_is_1_to_8(n) -> None:
    with pytest.raises(ConfigError, match="--routers"):
        check_router_count(n)


def test_agents_go_round_robin_over_the_spokes() -> None:
    assert [agent_router(i, 1) for i in range(4)] == [0, 0, 0, 0]
    assert [agent_router(i, 2) for i in range(3)] == [1, 1, 1]
    assert [agent_router(i, 3) for i in range(5)] == [1, 2, 1, 2, 1]
    assert {agent_router(i, 8) for i in range(20)} == set(range(1, 8))


# -- an in-process mesh ---------------------------------------------------------------------
def test_two_linked_routers_deliver_a_message_across() -> None:
    with open_mesh(2, KEYS.run_id) as m:
        assert all(e.startswith("tcp/127.0.0.1:") for e in m.endpoints)
        assert len(set(m.endpoints)) == 2
        assert m.agent_endpoint(0) == m.endpoints[1]
        with ZenohBus.open(client_config(m.hub.endpoint)) as hub_side, \
                ZenohBus.open(client_config(m.endpoints[1])) as far_side:
            inbox = Inbox()
            subscribed_across(hub_side, far_side, KEYS.event(), inbox, KEYS.alive("hub"))
            far_side.publish(KEYS.event(), b"across the mesh")
            assert inbox.wait(1)
            assert inbox.items == [(KEYS.event(), b"across the mesh")]


def test_spoke_to_spoke_through_the_hub() -> None:
    with open_mesh(3, KEYS.run_id) as m:
        with ZenohBus.open(client_config(m.endpoints[1])) as one, \
                ZenohBus.open(client_config(m.endpoints[2])) as two:
            inbox = Inbox()
            subscribed_across(one, two, KEYS.plan("v01"), inbox, KEYS.alive("spoke-1"))
            for i in range(3):
                two.publish(KEYS.plan("v01"), bytes([i]))
            assert inbox.wait(3)
            assert [p for _, p in inbox.items] == [b"\x00", b"\x01", b"\x02"]  # in order


def test_a_mesh_that_does_not_connect_gives_up_with_one_line() -> None:
    with pytest.raises(MeshError) as info:
        open_mesh(3, KEYS.run_id, timeout_s=0.5, link=False)
    text = str(info.value)
    assert "\n" not in text and "did not connect within 0.5 s" in text
    assert "router 1" in text and "router 2" in text


# -- signalfree router --connect ------------------------------------------------------------
@pytest.mark.parametrize("argv, needle", [
    (["--connect", "127.0.0.1:7447"], "does not parse"),
    (["--connect", "tcp/127.0.0.1:notaport"], "does not parse"),
    (["--connect", "tcp/10.0.0.1:7447"], "--allow-remote"),
    (["--connect", "tcp/router-a:7447"], "--allow-remote"),
    (["--listen", "tcp/0.0.0.0:7447"], "--allow-remote"),
    (["--allow-remote", "--connect", "tcp/0.0.0.0:7447"], "listen address"),
    (["--port", "7448", "--connect", "tcp/127.0.0.1:7447",
      "--connect", "tcp/127.0.0.1:7447"], "twice"),
])
def test_bad_router_endpoints_exit_2_with_one_line(capsys, argv, needle) -> None:
    assert cli.main(["router", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and err.startswith("ConfigError:") and "\n" not in err


NODE_ARGV = {
    "agent": ["--run-id", "r1", "--vid", "v01"],
    "coordinator": ["--run-id", "r1"],
    "recorder": ["--run-id", "r1", "--out", "unused.mcap"],
}


@pytest.mark.parametrize("node", sorted(NODE_ARGV))
def test_nodes_reach_off_loopback_only_with_the_opt_in(capsys, node) -> None:
    remote = ["--endpoint", "tcp/hub.example:7447", *NODE_ARGV[node], "--print-config"]
    assert cli.main([node, *remote]) == 2
    err = capsys.readouterr().err.strip()
    assert "--allow-remote" in err and "\n" not in err
    assert cli.main([node, *remote, "--allow-remote"]) == 0  # only prints: nothing connects
    capsys.readouterr()
    assert cli.main([node, "--endpoint", "tcp/127.0.0.1:7447:1", *NODE_ARGV[node],
                     "--print-config", "--allow-remote"]) == 2
    assert "does not parse" in capsys.readouterr().err


class Lines:
    """Every output line of a subprocess (stdout and stderr merged), waited on by content."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.queue: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            self.queue.put(line.rstrip("\n"))

    def wait_for(self, needle: str) -> str:
        while True:
            try:
                line = self.queue.get(timeout=TIMEOUT_S)
            except queue.Empty:
                raise AssertionError(f"no line with {needle!r}; seen: {self.seen}") from None
            self.seen.append(line)
            if needle in line:
                return line


def test_router_retries_an_unreachable_peer_says_so_and_links_once_it_is_up() -> None:
    own, peer = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "signalfree.launch.router", "--port", str(own),
         "--connect", endpoint_for(peer), "--report-every", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        lines = Lines(proc)
        assert lines.wait_for("router ready") == f"router ready {endpoint_for(own)}"
        retry = lines.wait_for("no link to")
        assert endpoint_for(peer) in retry and "retrying" in retry
        with open_router(peer) as far:  # the peer comes up: Zenoh's retry reaches it
            linked = lines.wait_for("router linked")
            assert linked.startswith(f"router linked {endpoint_for(peer)}")
            with ZenohBus.open(client_config(endpoint_for(own))) as near_side, \
                    ZenohBus.open(client_config(far.endpoint)) as far_side:
                inbox = Inbox()
                subscribed_across(near_side, far_side, KEYS.event(), inbox,
                                  KEYS.alive("near"))
                # a fresh link may drop a message until Zenoh's routes settle (launch/mesh.py
                # probes for the same reason): re-sent until one arrives
                assert resent_until_received(far_side, KEYS.event(), inbox)
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(TIMEOUT_S) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()


# -- signalfree run --routers ---------------------------------------------------------------
@pytest.mark.parametrize("value", ["0", "9", "x"])
def test_run_refuses_a_router_count_out_of_range(capsys, value) -> None:
    assert cli.main(["run", "--routers", value, "--print-config"]) == 2
    assert "--routers" in capsys.readouterr().err


def test_run_print_config_shows_the_mesh_on_loopback(capsys) -> None:
    import json

    assert cli.main(["run", "--routers", "3", "--vehicles", "5", "--print-config"]) == 0
    described = json.loads(capsys.readouterr().out)["mesh"]
    assert described["topology"] == "star"
    hub, *spokes = described["routers"]
    assert hub["nodes"] == ["launcher", "recorder", "coordinator"]
    assert [s["nodes"] for s in spokes] == [["v01", "v03", "v05"], ["v02", "v04"]]
    assert hub["config"]["connect"]["endpoints"] == []
    for router in described["routers"]:
        config = router["config"]
        assert config["scouting"]["multicast"]["enabled"] is False
        endpoints = config["listen"]["endpoints"] + config["connect"]["endpoints"]
        assert all(e.startswith("tcp/127.0.0.1:") for e in endpoints)
    for spoke in spokes:
        assert spoke["config"]["connect"]["endpoints"] == hub["config"]["listen"]["endpoints"]


def test_run_gives_up_with_exit_3_when_the_mesh_does_not_connect(tmp_path, capsys,
                                                                 monkeypatch) -> None:
    real = mesh.open_mesh
    monkeypatch.setattr(mesh, "open_mesh", lambda n, run_id, timeout_s: real(
        n, run_id, timeout_s=0.5, link=False))  # the routers never link
    out = tmp_path / "never.mcap"
    assert cli.main(["run", "--routers", "2", "--vehicles", "2", "--out", str(out),
                     "--no-progress"]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("MeshError: the router mesh did not connect") and "\n" not in err
    assert not out.exists()  # nothing was started: no recorder, no agents


@pytest.mark.slow
def test_results_are_bit_identical_whatever_the_number_of_routers(tmp_path) -> None:
    from test_run_e2e import applied, plans_of

    from signalfree.common.params import Params
    from signalfree.common.scenario import generate
    from signalfree.launch.run import RunConfig, main

    params = Params()
    sc = generate(6, 700, 2, "mixed", params.road, params.body)
    results = {}
    for routers in (1, 3):
        out = tmp_path / f"routers{routers}.mcap"
        summary, code = main(RunConfig(sc, params, out, f"tmesh{routers}", progress=False,
                                       timeout_s=300, routers=routers))
        assert code == 0, summary["safety"]["violations"]
        assert len(summary["_stats"]["routers"]) == routers
        results[routers] = applied(plans_of(out))
    assert len(results[1]) == 6
    assert results[1] == results[3]


def test_mesh_keys_live_under_the_run() -> None:
    assert KEYS.mesh_router(2) == "sf/rmesh/mesh/router/2"
    assert KEYS.mesh_probe(2) == "sf/rmesh/mesh/probe/2"
    assert KEYS.mesh_routers() == "sf/rmesh/mesh/router/*"
    assert KEYS.mesh_probes() == "sf/rmesh/mesh/probe/*"
    for bad in (-1, True, "1"):
        with pytest.raises(ConfigError):
            KEYS.mesh_router(bad)
