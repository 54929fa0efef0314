"""The agent start/reap trigger (launch/supervisor.py) with stand-in processes and clocks."""

from __future__ import annotations

import pytest

from signalfree.common.errors import ConfigError
from signalfree.common.messages import PlanStamp
from signalfree.launch.supervisor import MIN_WALL_LEAD_S, AgentSupervisor


class FakeProcess:
    def __init__(self) -> None:
        self.exitcode: int | None = None
        self.pid = 1
        self.joined = False

    def join(self, timeout: float | None = None) -> None:
        self.joined = True

    def is_alive(self) -> bool:
        return self.exitcode is None


class Launcher:
    """Starts fake processes and tells which are running."""

    def __init__(self) -> None:
        self.procs: dict[str, FakeProcess] = {}

    def start(self, vid: str) -> FakeProcess:
        self.procs[vid] = FakeProcess()
        return self.procs[vid]


def plan(vid: str, k: int, t: float, exit: bool = False) -> PlanStamp:
    return PlanStamp(vid=vid, k=k, t=t, status="exit" if exit else "optimal")


def test_deterministic_start_waits_for_every_live_cav_to_reach_the_lead() -> None:
    roster = [(f"v{i}", float(i)) for i in range(6)]  # admitted at 0, 1, ..., 5 s
    launcher = Launcher()
    sup = AgentSupervisor(roster, launcher.start, lead_s=1.5)
    assert sup.start_due() == ["v0", "v1"]  # v1: 1 − 1.5 ≤ 0; v2: 0.5 > v0's 0
    assert sup.start_due() == []
    sup.observe(plan("v0", 0, 0.4))
    assert sup.start_due() == []  # v0 at 0.4 < 0.5
    sup.observe(plan("v0", 1, 0.6))
    assert sup.start_due() == ["v2"]  # min(0.6, v1 at its admission 1.0) ≥ 0.5
    sup.observe(plan("v0", 2, 3.0))
    assert sup.start_due() == []  # v1 (1.0) holds back v3 (needs 1.5)
    sup.observe(plan("v1", 0, 1.6))
    assert sup.start_due() == ["v3"]
    # v0 leaves: it no longer counts; its process is reaped once it has exited
    sup.observe(plan("v0", 3, 4.0, exit=True))
    assert sup.reap() == [] and sup.live == 4
    launcher.procs["v0"].exitcode = 0
    assert sup.reap() == ["v0"] and launcher.procs["v0"].joined and sup.live == 3
    assert sup.served == 1 and sup.exitcodes == {"v0": 0}
    # a crash (exit code without an exit plan) also ends a CAV
    launcher.procs["v1"].exitcode = -9
    assert sup.reap() == ["v1"] and sup.exitcodes["v1"] == -9
    sup.observe(plan("v2", 0, 2.6))
    sup.observe(plan("v3", 0, 3.6))
    assert sup.start_due() == ["v4"]  # min 2.6 ≥ 4 − 1.5, but < 5 − 1.5 for v5
    sup.observe(plan("v2", 1, 3.5))
    assert sup.start_due() == ["v5"]
    for vid in ("v2", "v3", "v4", "v5"):
        sup.observe(plan(vid, 9, 9.0, exit=True))
        launcher.procs[vid].exitcode = 0
    assert not sup.finished
    sup.reap()
    assert sup.finished
    stats = sup.stats()
    assert stats["live_peak"] == 4 < len(roster) and stats["reaped"] == 6 and stats["served"] == 5


def test_nothing_live_starts_the_next_cav_at_once_whatever_its_time() -> None:
    launcher = Launcher()
    sup = AgentSupervisor([("a", 0.0), ("b", 100.0)], launcher.start, lead_s=0.0)
    assert sup.start_due() == ["a"]
    sup.observe(plan("a", 0, 14.0, exit=True))
    assert sup.start_due() == ["b"]  # a has left: nobody holds b back


def test_a_plan_of_an_unknown_or_finished_cav_changes_nothing() -> None:
    launcher = Launcher()
    sup = AgentSupervisor([("a", 0.0), ("b", 5.0)], launcher.start, lead_s=1.0)
    sup.start_due()
    sup.observe(plan("zz", 0, 99.0))
    sup.observe(plan("a", 0, 3.0, exit=True))
    sup.observe(plan("a", 1, 0.0))  # after its exit: ignored
    assert sup.served == 1 and sup.start_due() == ["b"]


def test_realtime_start_follows_the_wall_clock() -> None:
    now = [1000.0]
    launcher = Launcher()
    # 2x real time, sim 0 at wall 1000: b (sim 10 s) is due at wall 1005 − its wall lead
    sup = AgentSupervisor([("a", 0.0), ("b", 10.0)], launcher.start, lead_s=4.0, realtime=2.0,
                          wall_epoch_s=1000.0, clock=lambda: now[0])
    assert sup.start_due() == ["a"]
    lead_wall = max(4.0 / 2.0, MIN_WALL_LEAD_S)
    now[0] = 1005.0 - lead_wall - 0.01
    assert sup.start_due() == [] and 0 < sup.wake_in_s() <= 0.5
    now[0] = 1005.0 - lead_wall
    assert sup.start_due() == ["b"]


def test_a_negative_lead_is_a_config_error() -> None:
    with pytest.raises(ConfigError):
        AgentSupervisor([], Launcher().start, lead_s=-1.0)


class CountingCondition:
    """Stands in for the supervisor's condition: counts the waits that would block."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.waits: list[float] = []

    def __enter__(self):
        return self.inner.__enter__()

    def __exit__(self, *exc) -> None:
        self.inner.__exit__(*exc)

    def wait(self, timeout: float) -> bool:
        self.waits.append(timeout)
        return False

    def notify_all(self) -> None:
        self.inner.notify_all()


def test_a_cav_that_left_ends_one_wait_not_every_wait_until_it_is_reaped() -> None:
    """While a CAV's process outlives its exit plan (its exit linger), the launcher's loop
    waits for the reap poll instead of spinning: only news (an exit, a poke) ends a wait."""
    launcher = Launcher()
    sup = AgentSupervisor([("a", 0.0)], launcher.start, lead_s=1.0)
    cond = CountingCondition(sup._changed)
    sup._changed = cond
    assert sup.start_due() == ["a"]
    sup.observe(plan("a", 0, 0.0))
    sup.wait(0.5)
    assert cond.waits == [0.5]  # nothing new: it waits
    sup.observe(plan("a", 1, 1.0, exit=True))
    sup.wait(0.5)
    assert cond.waits == [0.5]  # the exit is news: at once
    assert sup.reap() == [] and sup.wake_in_s() > 0  # still lingering
    sup.wait(sup.wake_in_s())
    assert cond.waits == [0.5, sup.wake_in_s()]  # not news any more: it waits
    sup.poke()
    sup.wait(0.5)
    assert len(cond.waits) == 2  # a poke is news
    launcher.procs["a"].exitcode = 0
    assert sup.reap() == ["a"] and sup.finished
