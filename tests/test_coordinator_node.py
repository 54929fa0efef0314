"""The coordinator over the in-memory bus: agents are simulated by publishing on their keys."""

from __future__ import annotations

import os
import signal
import sys
import threading
import types

import msgpack
import pytest

from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import (
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
    decode_message,
)
from signalfree.coordinator import exchange as ex
from signalfree.coordinator import node
from signalfree.coordinator.node import Coordinator, CoordinatorConfig

RUN = "rtest"
KEYS = RunKeys(RUN)


class Tap:
    """Everything published under the run, in order, by key."""

    def __init__(self, bus: InMemoryBus) -> None:
        self.log: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = bus.subscribe(KEYS.everything(), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.log.append((key, payload))

    def on(self, key: str) -> list[bytes]:
        with self._lock:
            return [p for k, p in self.log if k == key]

    def relays(self, vid: str) -> list[bytes]:
        return self.on(KEYS.relay(vid))

    def assigns(self, vid: str) -> list[AssignMessage]:
        return [AssignMessage.decode(p) for p in self.on(KEYS.assign(vid))]

    def events(self, name: str | None = None) -> list[EventMessage]:
        out = [EventMessage.decode(p) for p in self.on(KEYS.event())]
        return [e for e in out if name is None or e.event == name]


class Agent:
    """A stand-in for a vehicle agent: announces, holds a token, publishes plans."""

    def __init__(self, bus: InMemoryBus, vid: str, direction: str, t: float,
                 pid: int | None = None) -> None:
        self.bus, self.vid, self.direction, self.t0 = bus, vid, direction, t
        self.pid = pid if pid is not None else 1000 + sum(map(ord, vid))
        self.assign: AssignMessage | None = None
        self.token = None

    def go(self) -> "Agent":
        self.token = self.bus.liveliness_token(KEYS.alive(self.vid))
        sub = self.bus.subscribe(KEYS.assign(self.vid), self._on_assign)
        self.bus.publish(KEYS.announce(self.vid), AnnounceMessage(
            vid=self.vid, vtype="shev", direction=self.direction, t=self.t0, v=8.0,
            pid=self.pid).encode())
        self._sub = sub
        return self

    def _on_assign(self, key: str, payload: bytes) -> None:
        self.assign = AssignMessage.decode(payload)

    def make_plan(self, k: int, status: str = "optimal", **over) -> PlanMessage:
        a = self.assign
        fields = dict(
            vid=self.vid, order=a.order if a else 1, direction=self.direction, vtype="shev",
            k=k, t=self.t0 + 0.25 * k, v=8.0, fuel_g=0.01 * k, elec_J=0.0, soc=0.6,
            pred_t=() if status == "exit" else tuple(self.t0 + 0.25 * (k + j) for j in range(3)),
            pred_E=() if status == "exit" else (3e4, 3.1e4, 3.2e4), solve_ms=2.0,
            status=status, pid=self.pid)
        fields.update(over)
        return PlanMessage(**fields)

    def plan(self, k: int, status: str = "optimal", **over) -> bytes:
        data = self.make_plan(k, status, **over).encode()
        self.bus.publish(KEYS.plan(self.vid), data)
        return data

    def vanish(self) -> None:
        self.token.undeclare()


@pytest.fixture
def bus():
    with InMemoryBus() as b:
        yield b


def start(bus: InMemoryBus, **kw) -> tuple[Coordinator, Tap]:
    tap = Tap(bus)
    coordinator = Coordinator(bus, RUN, **kw)
    coordinator.start()
    return coordinator, tap


def test_readiness_token_comes_after_the_subscriptions(bus) -> None:
    ready = threading.Event()
    answers: list[bytes] = []
    bus.subscribe(KEYS.assign("v1"), lambda k, p: answers.append(p))

    def on_ready(key: str) -> None:
        # Announce the moment the coordinator says it is ready: it must already listen.
        ready.set()
        bus.publish(KEYS.announce("v1"), AnnounceMessage(
            vid="v1", vtype="cv", direction="N", t=0.0, v=3.0, pid=1).encode())

    bus.watch_liveliness(KEYS.coordinator_alive(), on_ready, lambda k: ready.clear())
    with Coordinator(bus, RUN):
        assert ready.is_set() and len(answers) == 1
    assert not ready.is_set()  # the token is withdrawn on close


def test_relays_follow_the_exchange_rule(bus) -> None:
    coordinator, tap = start(bus)
    agents = [Agent(bus, f"v{i}", d, float(i)).go() for i, d in enumerate("NENSWWE", start=1)]
    for a in agents:
        assert a.assign is not None and a.assign.order == int(a.vid[1:])
    sent = {a.vid: [a.plan(k) for k in range(2)] for a in agents}
    expected_sources = {"v1": [], "v2": ["v1"], "v3": ["v1", "v2"], "v4": ["v2", "v3"],
                        "v5": ["v4", "v2"], "v6": ["v5", "v4", "v2"], "v7": ["v2", "v4", "v6"]}
    for a in agents:
        got = tap.relays(a.vid)
        # The same bytes, each sender's plans in k order.
        want = {src: sent[src] for src in expected_sources[a.vid]}
        assert sorted(got) == sorted(p for ps in want.values() for p in ps)
        for src, plans in want.items():
            assert [p for p in got if p in plans] == plans
    c = coordinator.counters
    assert c.dropped == {} and c.assigned == 7 and c.announces == 7 and c.plans == 14
    assert c.relayed == sum(2 * len(v) for v in expected_sources.values())
    assert coordinator.crossing_order() == tuple(a.vid for a in agents)


def test_late_dependent_gets_the_history_first(bus) -> None:
    coordinator, tap = start(bus)
    a = Agent(bus, "a", "N", 0.0).go()
    history = [a.plan(k) for k in range(3)]
    b = Agent(bus, "b", "N", 1.0).go()
    assert b.assign.leader == "a"
    assert tap.relays("b") == history
    new = a.plan(3)
    assert tap.relays("b") == history + [new]
    # The assignment is published before the replay.
    keys = [k for k, _ in tap.log]
    assert keys.index(KEYS.assign("b")) < keys.index(KEYS.relay("b"))
    assert coordinator.counters.relayed == 4


def test_roster_mode_orders_out_of_order_announcements(bus) -> None:
    roster = [("a", 0.0), ("b", 0.5), ("c", 1.0)]
    coordinator, tap = start(bus, roster=roster)
    c = Agent(bus, "c", "N", 1.0).go()
    b = Agent(bus, "b", "N", 0.5).go()
    assert c.assign is None and b.assign is None
    assert coordinator.waiting_for() == ("a",)
    a = Agent(bus, "a", "N", 0.0).go()
    assert (a.assign.order, b.assign.order, c.assign.order) == (1, 2, 3)
    assert (b.assign.leader, c.assign.leader) == ("a", "b")
    order = [k for k, _ in tap.log if k.endswith("/assign")]
    assert order == [KEYS.assign("a"), KEYS.assign("b"), KEYS.assign("c")]
    Agent(bus, "zz", "E", 0.7).go()
    Agent(bus, "d", "E", 9.0)  # never announced: nothing happens
    assert coordinator.counters.dropped == {ex.DROP_NOT_IN_ROSTER: 1}
    dropped = tap.events("dropped")
    assert dropped[0].vid == "zz" and dropped[0].detail["reason"] == ex.DROP_NOT_IN_ROSTER


def test_left_event_on_exit_and_no_vanish_afterwards(bus) -> None:
    coordinator, tap = start(bus)
    a = Agent(bus, "a", "N", 0.0).go()
    b = Agent(bus, "b", "N", 1.0).go()
    a.plan(0)
    exit_bytes = a.plan(1, status="exit")
    assert tap.relays("b")[-1] == exit_bytes  # the exit plan itself tells b
    left = tap.events("left")
    assert len(left) == 1 and (left[0].vid, left[0].t, left[0].source) == ("a", 0.25,
                                                                              "coordinator")
    a.vanish()  # the process ends after its exit plan: not a vanishing
    assert tap.events("vanished") == []
    assert coordinator.counters.events == {"left": 1}
    b.plan(0)


def test_vanished_event_is_relayed_to_dependents(bus) -> None:
    coordinator, tap = start(bus)
    a = Agent(bus, "a", "N", 0.0).go()
    Agent(bus, "b", "E", 1.0).go()  # q = a; b is only a dependent here
    c = Agent(bus, "c", "E", 2.0).go()  # h = b, q = a
    c.plan(0)
    a.plan(0)
    a.plan(1)
    a.vanish()
    on_event = tap.on(KEYS.event())
    assert len(on_event) == 1
    ev = decode_message(on_event[0])
    assert (ev.event, ev.vid, ev.t, ev.source) == ("vanished", "a", 0.25, "coordinator")
    assert ev.detail["k"] == 1
    assert tap.relays("b")[-1] == on_event[0]  # the same bytes
    assert tap.relays("c")[-1] == on_event[0]
    assert len(tap.relays("b")) == 3 and len(tap.relays("c")) == 3  # a's two plans + event
    a.plan(2)  # a zombie's plan after it was declared vanished
    assert coordinator.counters.dropped == {ex.DROP_AFTER_VANISHED: 1}
    # A dependent assigned later learns it from the history replay.
    d = Agent(bus, "d", "S", 3.0).go()  # p = a (the last N), q = c
    assert (d.assign.opposite, d.assign.lateral) == ("a", "c")
    c_plan = tap.on(KEYS.plan("c"))[0]
    # Replayed in the order h, q, p: c's history, then a's (its two plans and the event).
    assert tap.relays("d") == [c_plan] + tap.relays("b")


class FakeTimers:
    """A timer factory for the vanish grace: nothing fires until the test says so."""

    class Pending:
        def __init__(self, delay_s: float, fn) -> None:
            self.delay_s, self.fn, self.cancelled = delay_s, fn, False

        def cancel(self) -> None:
            self.cancelled = True

    def __init__(self) -> None:
        self.started: list[FakeTimers.Pending] = []

    def __call__(self, delay_s: float, fn) -> "FakeTimers.Pending":
        pending = self.Pending(delay_s, fn)
        self.started.append(pending)
        return pending

    def fire_due(self) -> int:
        """Run every pending call that was not cancelled (the grace has passed); how many."""
        due = [p for p in self.started if not p.cancelled]
        self.started = []
        for p in due:
            p.fn()
        return len(due)


def test_vanish_grace_lets_a_late_exit_plan_win(bus) -> None:
    timers = FakeTimers()
    coordinator, tap = start(bus, vanish_grace_s=0.05, timer=timers)
    a = Agent(bus, "a", "N", 0.0).go()
    b = Agent(bus, "b", "N", 1.0).go()
    a.plan(0)
    a.vanish()
    a.plan(1, status="exit")  # arrives after the token went, within the grace
    b.plan(0)
    b.vanish()  # no exit plan: vanished after the grace
    assert [(p.delay_s, p.cancelled) for p in timers.started] == [(0.05, True), (0.05, False)]
    assert tap.events("vanished") == []  # the grace has not passed yet
    assert timers.fire_due() == 1
    assert [e.vid for e in tap.events("vanished")] == ["b"]
    assert [e.vid for e in tap.events("left")] == ["a"]
    coordinator.close()


def test_a_token_back_within_the_grace_cancels_the_vanishing(bus) -> None:
    timers = FakeTimers()
    coordinator, tap = start(bus, vanish_grace_s=0.5, timer=timers)
    a = Agent(bus, "a", "N", 0.0).go()
    a.plan(0)
    a.vanish()
    a.token = bus.liveliness_token(KEYS.alive("a"))  # back, e.g. a reconnected session
    assert timers.fire_due() == 0
    a.plan(1)
    assert tap.events("vanished") == []
    assert coordinator.counters.dropped == {}
    coordinator.close()


def test_a_token_gone_while_its_process_runs_is_not_a_vanishing(bus) -> None:
    """A lost lease under load takes the token while the process lives on: the CAV is not
    vanished until its process has ended (kill -9: as soon as the pid is gone), or until its
    token has stayed away ``alive_timeout_s`` (a hung process)."""
    timers = FakeTimers()
    now = [0.0]
    running = {}
    coordinator, tap = start(bus, vanish_grace_s=0.5, timer=timers, clock=lambda: now[0],
                             process_running=lambda pid: running.get(pid, False),
                             alive_timeout_s=30.0)
    a = Agent(bus, "a", "N", 0.0, pid=11).go()
    b = Agent(bus, "b", "E", 1.0, pid=12).go()
    c = Agent(bus, "c", "S", 2.0, pid=13).go()
    running.update({11: True, 12: True, 13: True})
    for agent in (a, b, c):
        agent.plan(0)
        agent.vanish()
    assert timers.fire_due() == 3  # the grace has passed: every process still runs
    assert tap.events("vanished") == []
    assert coordinator.held()["gone_at"] == 3
    running[11] = False  # a is killed: it vanishes at the next check
    b_back = bus.liveliness_token(KEYS.alive("b"))  # b's session reconnected
    now[0] = 10.0
    timers.fire_due()
    assert [e.vid for e in tap.events("vanished")] == ["a"]
    now[0] = 31.0  # c's token has been gone for 31 s and its process still runs: hung
    timers.fire_due()
    assert [e.vid for e in tap.events("vanished")] == ["a", "c"]
    assert timers.started == [] and coordinator.held()["gone_at"] == 0
    b.plan(1)  # b never vanished: its plans are still relayed and recorded
    assert coordinator.counters.dropped == {}
    b_back.undeclare()
    coordinator.close()


def test_a_token_gone_after_the_exit_plan_is_no_news_whatever_the_process(bus) -> None:
    timers = FakeTimers()
    coordinator, tap = start(bus, vanish_grace_s=0.5, timer=timers,
                             process_running=lambda pid: True)
    a = Agent(bus, "a", "N", 0.0, pid=11).go()
    a.plan(0)
    a.plan(1, status="exit")
    a.vanish()  # its process is still closing its session
    assert timers.fire_due() == 1
    assert timers.started == [] and tap.events("vanished") == []
    assert coordinator.held()["gone_at"] == 0
    coordinator.close()


def test_close_cancels_a_pending_vanishing(bus) -> None:
    timers = FakeTimers()
    coordinator, tap = start(bus, vanish_grace_s=0.5, timer=timers)
    Agent(bus, "a", "N", 0.0).go().vanish()
    coordinator.close()
    assert [p.cancelled for p in timers.started] == [True]
    assert tap.events("vanished") == []


def test_malformed_messages_are_counted_not_fatal(bus) -> None:
    coordinator, tap = start(bus)
    a = Agent(bus, "a", "N", 0.0).go()
    b = Agent(bus, "b", "N", 1.0).go()
    bus.publish(KEYS.plan("a"), b"\xc1 not msgpack")
    bus.publish(KEYS.announce("x"), msgpack.packb({"kind": "announce", "schema": 1}))
    bus.publish(KEYS.announce("x"), msgpack.packb([1, 2, 3]))
    newer = a.make_plan(0).to_dict() | {"schema": 99}
    bus.publish(KEYS.plan("a"), msgpack.packb(newer))
    bus.publish(KEYS.plan("a"), b.make_plan(0).encode())  # b's plan on a's key
    bus.publish(KEYS.announce("a"), a.make_plan(0).encode())  # a plan on an announce key
    a.plan(0, pid=4242)  # wrong pid
    a.plan(0)
    a.plan(0)  # duplicate k
    bus.publish(KEYS.plan("ghost"), Agent(bus, "ghost", "S", 5.0).make_plan(0).encode())
    bus.publish(KEYS.announce("b"), AnnounceMessage(
        vid="b", vtype="shev", direction="N", t=1.0, v=8.0, pid=1).encode())  # other pid
    c = coordinator.counters
    assert dict(c.dropped) == {
        node.DROP_UNDECODABLE: 3, node.DROP_SCHEMA: 1, node.DROP_KEY_MISMATCH: 1,
        node.DROP_WRONG_KIND: 1, ex.DROP_WRONG_PID: 1, ex.DROP_DUPLICATE_K: 1,
        ex.DROP_UNASSIGNED: 1, ex.DROP_DUPLICATE_ANNOUNCE: 1}
    # one event per reason at once; the two more undecodable ones wait for the interval
    assert c.dropped_total == 10 and c.events == {"dropped": 8}
    assert len(tap.relays("b")) == 1  # only the good plan got through
    assert all(e.source == "coordinator" for e in tap.events("dropped"))
    b.plan(0)  # still working
    assert c.to_dict()["dropped"] == dict(c.dropped)
    coordinator.close()  # flushes what is pending
    assert sum(e.detail["count"] for e in tap.events("dropped")) == 10


def test_a_flood_of_junk_is_one_event_per_reason_per_interval(bus) -> None:
    now = [0.0]
    coordinator, tap = start(bus, drop_interval_s=1.0, clock=lambda: now[0])
    for i in range(1000):
        bus.publish(KEYS.plan("a"), b"junk")
        now[0] += 0.0015  # 1000 messages in 1.5 s
    assert coordinator.counters.dropped == {node.DROP_UNDECODABLE: 1000}
    counts = [e.detail["count"] for e in tap.events("dropped")]
    assert counts == [1, 667]  # the first at once, then the ones of the next interval
    coordinator.close()
    counts = [e.detail["count"] for e in tap.events("dropped")]
    assert len(counts) == 3 and sum(counts) == 1000


def test_repeated_announcement_resends_the_assignment(bus) -> None:
    coordinator, tap = start(bus)
    a = Agent(bus, "a", "N", 0.0).go()
    a.plan(0)
    a.go()
    assert len(tap.assigns("a")) == 2 and tap.assigns("a")[0] == tap.assigns("a")[1]
    assert coordinator.counters.notes == {ex.NOTE_REANNOUNCE: 1}
    assert coordinator.counters.dropped == {}


def test_drop_events_can_be_switched_off(bus) -> None:
    coordinator, tap = start(bus, emit_drop_events=False)
    bus.publish(KEYS.plan("a"), b"junk")
    assert coordinator.counters.dropped == {node.DROP_UNDECODABLE: 1}
    assert tap.on(KEYS.event()) == []


def test_concurrent_senders_keep_per_sender_order(bus) -> None:
    coordinator, tap = start(bus)
    senders = [Agent(bus, f"s{i}", d, float(i)).go() for i, d in enumerate("NESW")]
    listener = Agent(bus, "z", "N", 10.0).go()  # h = s0, q = s3, p = s2
    n = 200

    def run(agent: Agent) -> None:
        for k in range(n):
            agent.plan(k)

    threads = [threading.Thread(target=run, args=(s,)) for s in senders]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    got = [decode_message(p) for p in tap.relays(listener.vid)]
    for src in ("s0", "s2", "s3"):
        assert [m.k for m in got if m.vid == src] == list(range(n))
    assert {m.vid for m in got} == {"s0", "s2", "s3"}
    assert coordinator.counters.dropped == {} and coordinator.counters.plans == 4 * n


def test_reentrant_publish_from_a_relay_handler(bus) -> None:
    coordinator, tap = start(bus)
    a = Agent(bus, "a", "N", 0.0).go()
    b = Agent(bus, "b", "N", 1.0).go()
    c = Agent(bus, "c", "N", 2.0).go()
    ks = iter(range(100))
    # b answers each relayed plan with its own plan, synchronously, inside the delivery.
    bus.subscribe(KEYS.relay("b"), lambda key, payload: b.plan(next(ks)))
    for k in range(3):
        a.plan(k)
    assert [decode_message(p).k for p in tap.relays("c")] == [0, 1, 2]
    assert coordinator.counters.relayed == 6
    del c


def test_publish_failures_are_counted(bus) -> None:
    coordinator, _ = start(bus)
    real = bus.publish

    def flaky(key: str, payload: bytes) -> None:
        if key.endswith("/assign"):
            raise RuntimeError("link down")
        real(key, payload)

    coordinator._bus = types.SimpleNamespace(publish=flaky)  # only publish is used after start
    Agent(bus, "a", "N", 0.0).go()
    assert coordinator.counters.publish_failed == 1 and coordinator.counters.assigned == 1


def test_handler_bug_is_caught_and_counted(bus, monkeypatch) -> None:
    coordinator, _ = start(bus)

    def boom(*args):
        raise ZeroDivisionError

    monkeypatch.setattr(coordinator._book, "record_plan", boom)
    a = Agent(bus, "a", "N", 0.0).go()
    a.plan(0)
    assert coordinator.counters.dropped == {node.DROP_INTERNAL: 1}


def test_closed_coordinator_ignores_traffic(bus) -> None:
    coordinator, tap = start(bus)
    coordinator.close()
    coordinator.close()
    Agent(bus, "a", "N", 0.0).go()
    assert tap.assigns("a") == []
    with pytest.raises(RuntimeError):
        coordinator.start()


def test_config_validation() -> None:
    cfg = CoordinatorConfig(endpoint="tcp/127.0.0.1:7447", run_id="r1",
                            roster=[["a", 0], ["b", 1.5]])
    assert cfg.roster == (("a", 0.0), ("b", 1.5))
    assert CoordinatorConfig.from_mapping({"endpoint": "tcp/127.0.0.1:1", "run_id": "r"}).roster \
        is None
    with pytest.raises(UnknownKeyError):
        CoordinatorConfig.from_mapping({"endpoint": "e", "run_id": "r", "speed": 1})
    for bad in ({"run_id": "bad/id"}, {"log_level": "LOUD"}, {"vanish_grace_s": -1.0},
                {"roster": [("a",)]}, {"endpoint": ""}):
        with pytest.raises(ConfigError):
            CoordinatorConfig(**({"endpoint": "tcp/127.0.0.1:1", "run_id": "r"} | bad))
    with pytest.raises(ConfigError):
        Coordinator(InMemoryBus(), RUN, vanish_grace_s=float("inf"))


def test_main_runs_until_sigterm_and_closes_everything(monkeypatch) -> None:
    """``main`` with the Zenoh bus replaced by an in-memory one."""
    shared = InMemoryBus()
    opened: list[object] = []

    class FakeZenohBus:
        def __init__(self, config: object) -> None:
            opened.append(config)
            self.closed = False

        @classmethod
        def open(cls, config: object, recovery: object = None,
                 connect_retry_s: float = 0.0, limits: object = None) -> "FakeZenohBus":
            assert limits is not None  # the node's rate limits reach its bus
            return cls(config)

        def __getattr__(self, name: str):
            return getattr(shared, name)

        def close(self) -> None:
            self.closed = True
            opened.append("closed")

    monkeypatch.setitem(sys.modules, "signalfree.common.zenoh_bus",
                        types.SimpleNamespace(ZenohBus=FakeZenohBus, NODE_CONNECT_RETRY_S=0,
                                              recovery_for=lambda *args: None))
    monkeypatch.setitem(sys.modules, "signalfree.common.zenoh_config",
                        types.SimpleNamespace(client_config=lambda ep, **kw: ("config", ep)))
    if threading.current_thread() is not threading.main_thread():  # pragma: no cover
        pytest.skip("signal handlers need the main thread")

    def on_ready(key: str) -> None:
        # Readiness seen: assign works, then ask the process to stop.
        Agent(shared, "a", "N", 0.0).go()
        os.kill(os.getpid(), signal.SIGTERM)

    shared.watch_liveliness(KEYS.coordinator_alive(), lambda k: threading.Thread(
        target=on_ready, args=(k,)).start(), lambda k: None)
    got: list[bytes] = []
    shared.subscribe(KEYS.assign("a"), lambda k, p: got.append(p))
    before = signal.getsignal(signal.SIGTERM)
    rc = node.main(CoordinatorConfig(endpoint="tcp/127.0.0.1:7447", run_id=RUN,
                                     log_level="WARNING"))
    assert rc == 0
    assert opened == [("config", "tcp/127.0.0.1:7447"), "closed"]
    assert len(got) == 1
    assert signal.getsignal(signal.SIGTERM) == before


def test_over_real_zenoh_on_loopback() -> None:
    """The same coordinator on a real Zenoh router, in this process: callbacks on Zenoh threads."""
    zenoh_bus = pytest.importorskip("signalfree.common.zenoh_bus")
    from signalfree.common.zenoh_config import client_config

    got: dict[str, list[bytes]] = {}
    cond = threading.Condition()

    def rec(key: str, payload: bytes) -> None:
        with cond:
            got.setdefault(key, []).append(payload)
            cond.notify_all()

    def wait_for(key: str, n: int) -> list[bytes]:
        with cond:
            assert cond.wait_for(lambda: len(got.get(key, [])) >= n, 10), (key, got.get(key))
            return list(got[key])

    with zenoh_bus.open_router() as router, \
            zenoh_bus.ZenohBus.open(client_config(router.endpoint)) as coord_bus, \
            zenoh_bus.ZenohBus.open(client_config(router.endpoint)) as agents:
        ready = threading.Event()
        agents.subscribe(KEYS.everything(), rec)
        agents.watch_liveliness(KEYS.coordinator_alive(), lambda k: ready.set(), lambda k: None)
        with Coordinator(coord_bus, RUN, roster=[("a", 0.0), ("b", 1.0)]) as coordinator:
            assert ready.wait(10)
            token = agents.liveliness_token(KEYS.alive("a"))
            for vid, t in (("b", 1.0), ("a", 0.0)):  # out of roster order
                agents.publish(KEYS.announce(vid), AnnounceMessage(
                    vid=vid, vtype="bev", direction="N", t=t, v=5.0, pid=7).encode())
            assert AssignMessage.decode(wait_for(KEYS.assign("b"), 1)[0]).leader == "a"
            plans = [PlanMessage(vid="a", order=1, direction="N", vtype="bev", k=k, t=0.3 * k,
                                 v=5.0, fuel_g=0.0, elec_J=0.0, soc=0.5,
                                 pred_t=(0.3 * k, 0.3 * k + 0.3), pred_E=(1e4, 1e4),
                                 solve_ms=1.0, status="optimal", pid=7).encode()
                     for k in range(5)]
            for p in plans:
                agents.publish(KEYS.plan("a"), p)
            assert wait_for(KEYS.relay("b"), 5) == plans
            token.undeclare()
            vanished = EventMessage.decode(wait_for(KEYS.relay("b"), 6)[-1])
            assert (vanished.event, vanished.vid, vanished.detail["k"]) == ("vanished", "a", 4)
            assert coordinator.counters.dropped == {}


def test_state_stays_bounded_over_many_cavs(bus) -> None:
    """400 CAVs, at most 6 alive at once (each started as an earlier one leaves): the books
    hold the live CAVs, the last one per direction and a constant, never the whole run."""
    import random

    rng = random.Random(7)
    n, window = 400, 6
    dirs = [rng.choice("NESW") for _ in range(n)]
    roster = [(f"c{i:03d}", float(i)) for i in range(n)]
    released: list[str] = []
    bus.release = released.append  # what the coordinator lets go of (Bus.release)
    coordinator, tap = start(bus, roster=roster)
    live: list[Agent] = []
    peak: dict[str, int] = {}
    last_of: dict[str, str] = {}
    for i, (vid, t) in enumerate(roster):
        if len(live) == window:  # the oldest leaves: plans, exit, token gone
            old = live.pop(0)
            old.plan(1)
            old.plan(2, status="exit")
            old.vanish()
        agent = Agent(bus, vid, dirs[i], t).go()
        assert agent.assign is not None and agent.assign.order == i + 1
        # its lane leader was forgotten by nobody: the leader's whole history is replayed
        leader = last_of.get(dirs[i])
        assert agent.assign.leader == leader
        if leader is not None:
            assert len([p for p in tap.relays(vid)
                        if decode_message(p).vid == leader]) >= 1
        agent.plan(0)
        last_of[dirs[i]] = vid
        live.append(agent)
        for name, size in coordinator.held().items():
            peak[name] = max(peak.get(name, 0), size)
        tap.log.clear()  # the test's own tap must not be what grows
    bound = window + 4 + 1  # live, one last per direction, one not yet collected
    assert peak["cavs"] <= bound and peak["order"] <= bound, peak
    assert peak["alive"] <= window + 1 and peak["timers"] == 0, peak
    assert peak["history"] <= 3 * bound and peak["dependents"] <= 3 * bound, peak
    assert peak["gone"] <= ex.GONE_WINDOW, peak
    assert peak["departed"] <= node.KEEP_DEPARTED, peak
    # the relay and assignment publishers of every CAV but the last KEEP_DEPARTED that left
    # are released, in the order they left, and never those of a CAV still live
    gone = [v for v, _ in roster[:n - window]]
    assert released == [key for v in gone[:len(gone) - node.KEEP_DEPARTED]
                        for key in (KEYS.relay(v), KEYS.assign(v))]
    assert coordinator.counters.dropped == {}
    # a late plan from a forgotten CAV is still dropped for what it is
    j = n - 3 * window
    vid, t = roster[j]
    assert vid not in coordinator.crossing_order()  # forgotten
    late = Agent(bus, vid, dirs[j], t)
    late.assign = AssignMessage(vid=vid, order=j + 1, direction=dirs[j], t=t, leader=None,
                                lateral=None, opposite=None)
    late.plan(5)
    assert coordinator.counters.dropped == {ex.DROP_AFTER_EXIT: 1}
