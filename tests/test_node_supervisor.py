"""NodeSupervisor (launch/node_supervisor.py): restart on crash, give up at the third."""

from __future__ import annotations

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


def make(**kw):
    started: list[FakeProcess] = []

    def start(attempt: int) -> FakeProcess:
        assert attempt == len(started)
        started.append(FakeProcess(100 + attempt))
        return started[-1]

    return NodeSupervisor("coordinator", start, **kw), started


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
                             "gave_up": False, "reason": None}


def test_max_crashes_must_be_positive():
    with pytest.raises(ValueError):
        NodeSupervisor("x", lambda a: FakeProcess(1), max_crashes=0)
