"""NodeSupervisor (launch/node_supervisor.py): restart on crash, give up at the third; the
recorder's own end (exit code 0) is not a crash; NodeFaults (launch/node_faults.py) kills the
supervised nodes and restarts the router."""

from __future__ import annotations

import threading

import pytest

from signalfree.launch.node_supervisor import MAX_CRASHES, NodeSupervisor


class FakeProcess:
    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.exitcode: int | None = None

    def join(self, timeout=None) -> None:
        pass

    def is_alive(self) -> bool:
        return self.exitcode is None

    def kill(self) -> None:
        self.exitcode = -9


def make(name="coordinator", **kw):
    started: list[FakeProcess] = []

    def start(attempt: int) -> FakeProcess:
        assert attempt == len(started)
        started.append(FakeProcess(100 + attempt))
        return started[-1]

    return NodeSupervisor(name, start, **kw), started


def test_a_crash_is_restarted_and_recorded():
    sup, started = make()
    sup.start()
    assert not sup.poll()  # running: nothing to do
    assert sup.kill(injected=True)
    assert sup.poll()
    assert len(started) == 2 and sup.proc is started[1]
    assert sup.restarts[0]["exitcode"] == -9 and sup.restarts[0]["injected"]
    assert sup.restarts[0]["attempt"] == 1 and not sup.gave_up


def test_the_third_crash_is_not_restarted():
    sup, started = make()
    sup.start()
    for i in range(MAX_CRASHES):
        started[-1].exitcode = 1  # a crash of its own, not a fault
        assert sup.poll()
    assert len(started) == MAX_CRASHES  # two restarts, not a third
    assert sup.gave_up and "crashed 3 times" in sup.reason
    assert [r["injected"] for r in sup.restarts] == [False, False]
    assert not sup.poll() and not sup.kill()


def test_restart_false_gives_up_at_the_first_crash():
    sup, started = make(restart=False)
    sup.start()
    sup.kill()
    assert sup.poll() and sup.gave_up and len(started) == 1
    assert "may not be restarted" in sup.reason


def test_an_exit_after_stop_is_not_a_crash():
    sup, started = make()
    sup.start()
    sup.stop()
    started[0].exitcode = 0
    assert not sup.poll() and sup.crashes == 0 and not sup.kill()
    assert sup.to_dict() == {"node": "coordinator", "crashes": 0, "restarts": [],
                             "gave_up": False, "finished": False, "reason": None,
                             "exitcodes": [0]}


def test_max_crashes_must_be_positive():
    with pytest.raises(ValueError):
        NodeSupervisor("x", lambda a: FakeProcess(1), max_crashes=0)


def test_the_recorder_gives_up_at_its_third_crash_and_its_own_end_is_no_crash():
    sup, started = make("recorder", may_finish=True)
    sup.start()
    started[0].exitcode = 0  # every CAV's end recorded: it ended by itself
    assert not sup.poll() and sup.finished and sup.crashes == 0 and len(started) == 1
    assert not sup.kill()  # nothing left to kill

    sup, started = make("recorder", may_finish=True)
    sup.start()
    for crash in range(1, MAX_CRASHES + 1):
        assert sup.kill(injected=True) and sup.poll()
        assert sup.crashes == crash and sup.gave_up == (crash == MAX_CRASHES)
    assert len(started) == MAX_CRASHES and len(sup.restarts) == MAX_CRASHES - 1
    assert sup.reason.startswith("the recorder crashed 3 times (last exit code -9)")
    assert sup.to_dict()["exitcodes"] == [-9, -9, -9] and not sup.finished


class EndsWhenJoined(FakeProcess):
    """A process that ends with ``exitcode`` as soon as it is waited for."""

    def __init__(self, pid: int, exitcode: int) -> None:
        super().__init__(pid)
        self._code = exitcode

    def join(self, timeout=None) -> None:
        self.exitcode = self._code


def test_wait_finished_restarts_a_recorder_that_crashes_while_it_is_waited_for():
    codes = [-9, 0]  # the first crashes, the restarted one finishes
    sup = NodeSupervisor("recorder", lambda attempt: EndsWhenJoined(attempt, codes[attempt]),
                         may_finish=True)
    sup.start()
    assert sup.wait_finished(60.0)
    assert sup.attempt == 1 and sup.crashes == 1 and sup.finished
    assert sup.to_dict()["exitcodes"] == [-9, 0]
    assert [r["exitcode"] for r in sup.restarts] == [-9] and not sup.restarts[0]["injected"]


def test_wait_finished_gives_up_with_the_node():
    sup = NodeSupervisor("recorder", lambda attempt: EndsWhenJoined(attempt, 1),
                         may_finish=True)
    sup.start()
    assert not sup.wait_finished(60.0)
    assert sup.gave_up and sup.crashes == MAX_CRASHES and sup.attempt == MAX_CRASHES - 1


class FakeMesh:
    def __init__(self) -> None:
        self.restarted: list[tuple[int, bool]] = []
        self.done = threading.Event()

    def restart(self, i: int, *, reopen: bool = True) -> float:
        self.restarted.append((i, reopen))
        self.done.set()
        return 0.1


def test_node_faults_kill_the_supervised_nodes_and_restart_the_router():
    from signalfree.launch.faults import Fault
    from signalfree.launch.node_faults import NodeFaults

    rec, rec_started = make("recorder", may_finish=True)
    coord, _ = make("coordinator")
    rec.start()
    coord.start()
    mesh, now = FakeMesh(), [0.0]
    faults = NodeFaults([Fault("kill", "recorder", 2.0, True), Fault("kill", "v01", 1.0),
                         Fault("kill", "recorder", 2.5, False), Fault("kill", "router", 3.0,
                                                                      True)],
                        {"recorder": rec, "coordinator": coord}, mesh, now_s=lambda: now[0])
    faults.inject()
    assert faults.pending and faults.injected == []  # nothing due (the CAV's is not a node's)
    now[0] = 3.0
    faults.inject()  # the first recorder kill; the second waits for its restart
    assert [f["target"] for f in faults.injected] == ["recorder"] and faults.injected[0]["killed"]
    assert rec.poll() and rec.attempt == 1
    faults.inject()  # restart = false: the next crash gives up; then the router
    assert [f["target"] for f in faults.injected] == ["recorder", "recorder", "router"]
    assert not faults.pending and mesh.restarted == [(0, True)]
    assert faults.injected[2] == {"target": "router", "at_s": 3.0, "run_s": 3.0, "killed": True,
                                  "restarted": True, "down_wall_s": 0.1}
    assert rec.poll() and rec.gave_up and "may not be restarted" in rec.reason
    assert len(rec_started) == 2 and [r["injected"] for r in rec.restarts] == [True]
    assert not coord.crashes


def test_a_node_fault_without_a_supervised_node_is_refused():
    from signalfree.launch.faults import Fault
    from signalfree.launch.node_faults import NodeFaults

    with pytest.raises(ValueError, match="coordinator"):
        NodeFaults([Fault("kill", "coordinator", 1.0, True)], {}, FakeMesh(), now_s=lambda: 0.0)


def test_the_node_fault_thread_acts_when_the_run_time_is_notified():
    from signalfree.launch.faults import Fault
    from signalfree.launch.node_faults import NodeFaults

    mesh, now, cond = FakeMesh(), [0.0], threading.Condition()
    faults = NodeFaults([Fault("kill", "router", 6.0, False)], {}, mesh, now_s=lambda: now[0])
    faults.start(cond)
    with cond:
        now[0] = 6.0  # the plan that makes the run's sim time reach the fault's
        cond.notify_all()
    assert mesh.done.wait(30.0)  # a safety net: the notify is the trigger
    faults.stop()
    assert mesh.restarted == [(0, False)] and not faults.pending
    assert faults.injected[0]["restarted"] is False
