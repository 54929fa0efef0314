"""The recorder: logic over InMemoryBus, and the process over a real router."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import ConfigError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import AnnounceMessage, AssignMessage, EventMessage, PlanMessage
from signalfree.launch.recording import LogReader, LogWriter, metadata_values, scenario_metadata
from signalfree.common.zenoh_bus import ZenohBus, open_router
from signalfree.common.zenoh_config import client_config
from signalfree.common.vocabulary import EventName
from signalfree.coordinator.exchange import SOURCE as COORDINATOR
from signalfree.launch.recorder import UNDECODABLE, Recorder, RecorderConfig

KEYS = RunKeys("rrc")
TIMEOUT_S = 30.0  # a safety net on waits for events, never a trigger


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def plan(vid: str, k: int, t: float, status: str = "optimal") -> PlanMessage:
    empty = status == "exit"
    return PlanMessage(vid=vid, order=1, direction="N", vtype="bev", k=k, t=t, v=10.0,
                       fuel_g=0.0, elec_J=1e3 * k, soc=0.6, pred_t=() if empty else (t,),
                       pred_E=() if empty else (6e4,), solve_ms=2.0, status=status, pid=9)


def ns(t: float) -> int:
    return int(round(t * 1e9))


def run_recorder(tmp_path: Path, publish, *, mode: str = "sim", wall=None):
    """Record whatever ``publish(bus)`` sends; return (recorder, LogReader-ready path)."""
    path = tmp_path / "rec.mcap"
    kwargs = {} if wall is None else {"wall_clock_ns": wall}
    with InMemoryBus() as bus, LogWriter(path, clock=FakeClock()) as writer:
        with Recorder(bus, KEYS, writer, mode=mode, **kwargs) as rec:
            publish(bus)
    return rec, path


def test_records_every_message_with_sim_times(tmp_path: Path) -> None:
    announce = AnnounceMessage(vid="v1", vtype="bev", direction="N", t=0.0, v=10.0, pid=9)
    assign = AssignMessage(vid="v1", order=1, direction="N", t=0.0, leader=None,
                           lateral=None, opposite=None)
    p1, p2 = plan("v1", 0, 0.0), plan("v1", 1, 0.2)
    left = EventMessage(event="left", vid="v1", t=16.0, source="coordinator")

    def publish(bus: InMemoryBus) -> None:
        bus.publish(KEYS.announce("v1"), announce.encode())
        bus.publish(KEYS.assign("v1"), assign.encode())
        bus.publish(KEYS.plan("v1"), p1.encode())
        bus.publish(KEYS.plan("v1"), p2.encode())
        bus.publish(KEYS.relay("v2"), p2.encode())  # a relayed copy is recorded too
        bus.publish(KEYS.plan("v1"), b"\xc1 not msgpack")
        bus.publish(KEYS.event(), left.encode())
        bus.publish(RunKeys("other").plan("v1"), p1.encode())  # another run: not recorded

    rec, path = run_recorder(tmp_path, publish)
    assert rec.counts == {"announce": 1, "assign": 1, "plan": 3, "event": 1, UNDECODABLE: 1}
    assert rec.total == 7 and rec.undecodable == 1
    with LogReader(path) as log:
        assert not log.truncated
        assert log.topics() == {KEYS.announce("v1"): 1, KEYS.assign("v1"): 1,
                                KEYS.plan("v1"): 3, KEYS.relay("v2"): 1, KEYS.event(): 1}
        got = [(m.topic, m.publish_time_ns, m.log_time_ns, m.payload) for m in log.messages()]
        assert got == [
            (KEYS.announce("v1"), 0, 0, announce.encode()),
            (KEYS.assign("v1"), 0, 0, assign.encode()),
            (KEYS.plan("v1"), 0, 0, p1.encode()),
            (KEYS.plan("v1"), ns(0.2), ns(0.2), p2.encode()),
            (KEYS.relay("v2"), ns(0.2), ns(0.2), p2.encode()),
            # undecodable: raw, at the latest sim time so far, publish_time = log_time
            (KEYS.plan("v1"), ns(0.2), ns(0.2), b"\xc1 not msgpack"),
            (KEYS.event(), ns(16.0), ns(16.0), left.encode()),
        ]
        assert [m.KIND for _, m in log.decoded()] == ["announce", "assign", "plan", "plan",
                                                       "plan", "event"]
        assert log.undecodable == 1


def test_sim_mode_log_is_in_sim_time_order_whatever_the_arrival(tmp_path: Path) -> None:
    def publish(bus: InMemoryBus) -> None:
        for vid, t in (("v2", 0.4), ("v1", 0.2), ("v2", 0.6), ("v1", 0.0)):
            bus.publish(KEYS.plan(vid), plan(vid, int(t * 10), t).encode())

    _, path = run_recorder(tmp_path, publish)
    with LogReader(path) as log:
        assert [m.log_time_ns for m in log.messages()] == [ns(t) for t in (0.0, 0.2, 0.4, 0.6)]


def test_wall_mode_uses_receipt_time(tmp_path: Path) -> None:
    walls = iter([1_000, 2_000, 3_000])

    def publish(bus: InMemoryBus) -> None:
        bus.publish(KEYS.plan("v1"), plan("v1", 5, 1.0).encode())
        bus.publish(KEYS.plan("v1"), plan("v1", 6, 1.2).encode())
        bus.publish(KEYS.event(), b"junk")

    rec, path = run_recorder(tmp_path, publish, mode="wall", wall=lambda: next(walls))
    with LogReader(path) as log:
        got = [(m.publish_time_ns, m.log_time_ns) for m in log.messages()]
    assert got == [(ns(1.0), 1_000), (ns(1.2), 2_000), (3_000, 3_000)]
    assert rec.undecodable == 1


def test_unusable_sim_time_is_recorded_as_undecodable(tmp_path: Path) -> None:
    def publish(bus: InMemoryBus) -> None:
        bus.publish(KEYS.plan("v1"), plan("v1", 1, 2.0).encode())
        bus.publish(KEYS.plan("v1"), plan("v1", 2, -1.0).encode())  # before the epoch
        bus.publish(KEYS.plan("v1"), plan("v1", 3, float("inf")).encode())

    rec, path = run_recorder(tmp_path, publish)
    assert rec.counts == {"plan": 1, UNDECODABLE: 2}
    with LogReader(path) as log:
        assert [m.log_time_ns for m in log.messages()] == [ns(2.0)] * 3


def test_token_comes_after_the_subscriber(tmp_path: Path) -> None:
    """Whoever reacts to the recorder's token at once is recorded (InMemoryBus is synchronous:
    a token declared before the subscriber would lose this message)."""
    def on_alive(key: str) -> None:
        bus.publish(KEYS.event(), EventMessage("admitted", "v1", 0.5, "coordinator").encode())

    path = tmp_path / "rec.mcap"
    with InMemoryBus() as bus, LogWriter(path, clock=FakeClock()) as writer:
        bus.watch_liveliness(KEYS.recorder_alive(), on_alive, lambda k: None)
        with Recorder(bus, KEYS, writer) as rec:
            assert rec.counts == {"event": 1}
        bus.publish(KEYS.event(), b"after stop")  # unsubscribed: not recorded
        assert rec.total == 1


def test_wait_for_exits(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    with InMemoryBus() as bus, LogWriter(path, clock=FakeClock()) as writer, \
            Recorder(bus, KEYS, writer) as rec:
        assert not rec.wait_for_exits(1, timeout_s=0.01)
        bus.publish(KEYS.plan("v1"), plan("v1", 80, 16.0, "exit").encode())
        bus.publish(KEYS.relay("v2"), plan("v1", 80, 16.0, "exit").encode())  # a copy
        bus.publish(KEYS.plan("v1"), plan("v1", 80, 16.0, "exit").encode())  # a repeat
        assert rec.exits == 1 and rec.exited == {"v1"}
        assert rec.wait_for_exits(1, timeout_s=0)
        assert not rec.wait_for_exits(2, timeout_s=0.01)

        other = threading.Thread(target=lambda: bus.publish(
            KEYS.plan("v2"), plan("v2", 80, 17.0, "exit").encode()))
        other.start()
        assert rec.wait_for_exits(2, timeout_s=TIMEOUT_S)
        other.join()
        assert rec.exited == {"v1", "v2"}

        threading.Thread(target=rec.interrupt).start()
        assert not rec.wait_for_exits(3, timeout_s=TIMEOUT_S)  # woken, not satisfied
    with LogReader(path) as log:
        assert log.topics()[KEYS.plan("v1")] == 2


def test_a_vanished_cav_ends_like_an_exit(tmp_path: Path) -> None:
    def vanished(vid: str, source: str = COORDINATOR) -> bytes:
        return EventMessage(event=EventName.VANISHED, vid=vid, t=2.0, source=source,
                            detail={"k": 3}).encode()

    path = tmp_path / "rec.mcap"
    with InMemoryBus() as bus, LogWriter(path, clock=FakeClock()) as writer, \
            Recorder(bus, KEYS, writer) as rec:
        bus.publish(KEYS.plan("v1"), plan("v1", 80, 16.0, "exit").encode())
        bus.publish(KEYS.relay("v3"), vanished("v2"))  # a relayed copy does not count
        bus.publish(KEYS.event(), vanished("v2", source="v3"))  # nor an agent's report
        assert rec.ends == 1 and not rec.wait_for_ends(2, timeout_s=0)
        bus.publish(KEYS.event(), vanished("v2"))
        assert rec.vanished == {"v2"} and rec.exited == {"v1"}
        assert rec.wait_for_ends(2, timeout_s=0) and not rec.wait_for_exits(2, timeout_s=0)


def test_recorder_rejects_an_unknown_mode(tmp_path: Path) -> None:
    with InMemoryBus() as bus, LogWriter(tmp_path / "x.mcap", clock=FakeClock()) as writer:
        with pytest.raises(ConfigError):
            Recorder(bus, KEYS, writer, mode="fast")


@pytest.mark.parametrize("kwargs", [
    {"endpoint": "tcp/10.0.0.1:7447"}, {"endpoint": "tcp/router:7447"}, {"run_id": "a/b"},
    {"mode": "fast"}, {"expected_exits": -1}, {"expected_exits": 1.5}, {"timeout_s": 0},
    {"scenario": {"n": 3}}, {"params": {"road": {"ds_m": 2.0}}},
])
def test_recorder_config_validation(tmp_path: Path, kwargs) -> None:
    base = {"endpoint": "tcp/127.0.0.1:7447", "run_id": "r1", "out": tmp_path / "r.mcap"}
    with pytest.raises(ConfigError):
        RecorderConfig(**{**base, **kwargs})
    RecorderConfig(**base)  # the base is fine
    RecorderConfig(**{**base, "endpoint": "tcp/router:7447", "allow_remote": True})


# -- the process ---------------------------------------------------------------------------
def spawn_recorder(endpoint: str, out: Path, *extra: str) -> subprocess.Popen:
    scenario = json.dumps(scenario_metadata({"name": "t", "n_cavs": 2}))
    return subprocess.Popen(
        [sys.executable, "-m", "signalfree.launch.recorder", "--endpoint", endpoint,
         "--run-id", KEYS.run_id, "--out", str(out), "--scenario-json", scenario,
         "--params-json", json.dumps({"road": '{"ds_m": 2.0}'}), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"recorder did not exit: {out}\n{err}")
    return proc.returncode, out, err


def wait_alive(bus: ZenohBus, key: str) -> None:
    alive = threading.Event()
    watch = bus.watch_liveliness(key, lambda k: alive.set(), lambda k: None)
    assert alive.wait(TIMEOUT_S), f"{key} never appeared"
    watch.undeclare()


def test_process_stops_by_itself_once_every_exit_is_recorded(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    with open_router() as router, ZenohBus.open(client_config(router.endpoint)) as bus:
        proc = spawn_recorder(router.endpoint, out, "--expected-exits", "2", "--timeout", "20")
        try:
            wait_alive(bus, KEYS.recorder_alive())  # readiness: nothing published is lost
            for k in range(5):
                bus.publish(KEYS.plan("v1"), plan("v1", k, 0.2 * k).encode())
            bus.publish(KEYS.plan("v1"), plan("v1", 5, 1.0, "exit").encode())
            bus.publish(KEYS.plan("v2"), plan("v2", 5, 1.5, "exit").encode())
            rc, stdout, stderr = finish(proc, TIMEOUT_S)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    assert rc == 0, stderr
    assert stdout.splitlines()[0].startswith("recorder ready")
    assert "all exits recorded" in stdout
    with LogReader(out) as log:
        assert not log.truncated
        assert log.topics() == {KEYS.plan("v1"): 6, KEYS.plan("v2"): 1}
        meta = log.metadata()
        assert meta["recording"] == {"run_id": KEYS.run_id, "mode": "sim"}
        assert metadata_values(meta["scenario"]) == {"name": "t", "n_cavs": 2}
        assert meta["params"] == {"road": '{"ds_m": 2.0}'}
        assert [m.log_time_ns for m in log.messages(KEYS.plan("v1"))] == \
            [ns(0.2 * k) for k in range(6)]


def test_process_closes_the_log_cleanly_on_sigterm(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    with open_router() as router, ZenohBus.open(client_config(router.endpoint)) as bus:
        proc = spawn_recorder(router.endpoint, out, "--mode", "wall")
        try:
            wait_alive(bus, KEYS.recorder_alive())
            gone = threading.Event()
            bus.watch_liveliness(KEYS.recorder_alive(), lambda k: None, lambda k: gone.set())
            os.killpg(proc.pid, signal.SIGTERM)
            rc, stdout, stderr = finish(proc, TIMEOUT_S)
            assert gone.wait(TIMEOUT_S)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    assert rc == 0, stderr
    assert "signal" in stdout
    with LogReader(out) as log:
        assert not log.truncated
        assert log.metadata()["recording"]["mode"] == "wall"


def test_process_times_out_waiting_for_exits(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    with open_router() as router:
        proc = spawn_recorder(router.endpoint, out, "--expected-exits", "1", "--timeout",
                              "0.3")
        rc, stdout, _ = finish(proc, TIMEOUT_S)
    assert rc == 1 and "timed out" in stdout
    with LogReader(out) as log:
        assert not log.truncated and log.message_count() == 0


def test_process_without_a_router_fails_with_config_error(tmp_path: Path) -> None:
    from signalfree.common.zenoh_config import endpoint_for, free_port

    proc = spawn_recorder(endpoint_for(free_port()), tmp_path / "run.mcap")
    rc, _, stderr = finish(proc, TIMEOUT_S)
    assert rc == 2 and stderr.startswith("ConfigError:")
    assert not (tmp_path / "run.mcap").exists()  # the bus opens before the log


def test_relayed_copies_are_stamped_without_a_full_decode(tmp_path: Path, monkeypatch) -> None:
    """A relay's kind and t come from those two fields alone; an exit plan relayed does not
    end its CAV (only its own plan key does); junk on a relay key is still undecodable."""
    import signalfree.launch.recorder as recorder_module

    full = []
    real = recorder_module.decode_payload
    monkeypatch.setattr(recorder_module, "decode_payload",
                        lambda data: full.append(data) or real(data))
    out = plan("v1", 80, 15.0, status="exit").encode()
    gone = EventMessage(event=EventName.VANISHED, vid="v3", t=4.0, source=COORDINATOR).encode()

    def publish(bus: InMemoryBus) -> None:
        bus.publish(KEYS.relay("v2"), out)
        bus.publish(KEYS.relay("v4"), gone)
        bus.publish(KEYS.relay("v2"), b"junk")

    rec, path = run_recorder(tmp_path, publish)
    assert full == [b"junk"]  # the two well-formed relays were never fully decoded
    assert rec.counts == {"plan": 1, "event": 1, UNDECODABLE: 1}
    assert rec.exits == 0 and rec.vanished == frozenset()
    with LogReader(path) as log:
        got = sorted((m.log_time_ns, m.topic, m.payload) for m in log.messages())
    assert got == [(ns(4.0), KEYS.relay("v4"), gone), (ns(15.0), KEYS.relay("v2"), b"junk"),
                   (ns(15.0), KEYS.relay("v2"), out)]


def test_a_forged_exit_from_another_pid_does_not_end_the_trip(tmp_path):
    # a compromised vehicle's second process says it has left: the recorder must keep
    # recording until the announced process's own exit plan
    from signalfree.common.bus import InMemoryBus
    from signalfree.common.keys import RunKeys
    from signalfree.common.messages import AnnounceMessage, PlanMessage
    from signalfree.launch.recorder import Recorder
    from signalfree.launch.recording import LogWriter

    keys = RunKeys("fx")

    def exit_plan(pid):
        return PlanMessage("v1", 1, "N", "cv", 80, 20.0, 10.0, 1.0, 0.0, None, (), (), 1.0,
                           "exit", pid).encode()

    with InMemoryBus() as bus, LogWriter(tmp_path / "x.mcap") as log, \
            Recorder(bus, keys, log) as rec:
        bus.publish(keys.announce("v1"),
                    AnnounceMessage("v1", "cv", "N", 0.0, 10.0, 7).encode())
        bus.publish(keys.plan("v1"), exit_plan(8))
        assert rec.exits == 0
        bus.publish(keys.plan("v1"), exit_plan(7))
        assert rec.exits == 1
