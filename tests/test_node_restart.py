"""Node crashes in a multi-process run (issue 11, item 5): a killed coordinator is restarted
and rebuilds its books from the agents; its third crash (or the recorder's) ends the run with
exit code 3; a killed launcher leaves no process of its run behind.

Marked slow: each test runs real processes on loopback Zenoh.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys

import pytest
from signalfree.common.params import Params
from signalfree.common.processes import descendants, process_running
from signalfree.common.scenario import generate
from signalfree.launch.faults import Fault
from signalfree.launch.recording import LogReader
from signalfree.launch.run import RunConfig, main
from test_run_e2e import applied, plans_of

pytestmark = pytest.mark.slow
P = Params()
N = 6


def run(tmp_path, name, faults=()):
    sc = generate(N, 700, 1, "mixed", P.road, P.body)
    out = tmp_path / f"{name}.mcap"
    summary, code = main(RunConfig(sc, P, out, f"nr{name}", progress=False, timeout_s=300,
                                   faults=tuple(faults)))
    return out, summary, code


def topics(path) -> dict[str, int]:
    counts: dict[str, int] = {}
    with LogReader(path) as reader:
        for rec in reader.messages():
            kind = rec.topic.rsplit("/", 1)[-1]
            counts[kind] = counts.get(kind, 0) + 1
    return counts


def test_a_restarted_coordinator_rebuilds_and_the_run_is_bit_identical(tmp_path):
    out, summary, code = run(tmp_path, "kill", [Fault("kill", "coordinator", 4.0, True)])
    assert code == 0, summary["safety"]["violations"]
    assert summary["safety"]["ok"] and summary["completed"] == N
    restarts = summary["run"]["restarts"]
    assert len(restarts) == 1 and restarts[0]["injected"] and restarts[0]["exitcode"] == -9
    assert topics(out).get("rejoin", 0) >= 1  # the rejoins are in the log
    free, _, free_code = run(tmp_path, "free")
    assert free_code == 0
    # deterministic: the outage costs no sim time at all, every CAV drives as without it
    assert applied(plans_of(out)) == applied(plans_of(free))


def test_the_third_coordinator_crash_ends_the_run_with_exit_code_3(tmp_path):
    faults = [Fault("kill", "coordinator", t, True) for t in (2.0, 3.0, 4.0)]
    out, summary, code = run(tmp_path, "thrice", faults)
    assert code == 3
    assert "crashed 3 times" in summary["run"]["node_failure"]
    assert len(summary["run"]["restarts"]) == 2


def test_the_third_recorder_crash_ends_the_run_with_exit_code_3(tmp_path):
    # the same rule as the coordinator's, by the same NodeSupervisor; each fault waits for the
    # restart after the previous one
    faults = [Fault("kill", "recorder", t, True) for t in (2.0, 3.0, 4.0)]
    out, summary, code = run(tmp_path, "recorder3", faults)
    assert code == 3
    assert summary["run"]["node_failure"].startswith("the recorder crashed 3 times")
    assert [r["node"] for r in summary["run"]["restarts"]] == ["recorder", "recorder"]
    recorder = {n["node"]: n for n in summary["run"]["nodes"]}["recorder"]
    assert recorder["gave_up"] and recorder["exitcodes"] == [-9, -9, -9]
    assert [f["killed"] for f in summary["run"]["node_faults"]] == [True, True, True]
    assert summary["log_parts"] == 3


def test_a_router_crashed_for_good_ends_the_run_with_exit_code_3(tmp_path):
    # restart = false: the hub closes once the run's sim time reaches 1 s and stays closed;
    # the launcher ends the run (it does not wait for CAVs that cannot be served)
    out, summary, code = run(tmp_path, "router", [Fault("kill", "router", 1.0, False)])
    assert code == 3
    failure = summary["run"]["node_failure"]
    assert failure.startswith("the router 0 crashed and may not be restarted"), failure
    assert summary["run"]["router_restarts"] == 0
    [fault] = summary["run"]["node_faults"]
    assert fault["target"] == "router" and fault["killed"] and not fault["restarted"]
    assert summary["completed"] < N  # the run ended before every CAV was done
    assert summary["safety"]["ok"], summary["safety"]["violations"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG, /proc")
def test_a_killed_launcher_leaves_no_process_of_its_run(tmp_path):
    launcher = subprocess.Popen(
        [sys.executable, "-m", "signalfree.launch.cli", "--log-level", "info", "run",
         "--vehicles", str(N), "--realtime", "1", "--out", str(tmp_path / "o.mcap"),
         "--no-progress"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # the event: the first agent's start, logged once the fork server, the recorder and
        # the coordinator are up (the resource tracker too): five processes at least
        for line in launcher.stderr:
            if "agent process" in line and "started" in line:
                break
        else:
            raise AssertionError("the run ended before its first agent started")
        nodes = descendants(launcher.pid)
        assert len(nodes) >= 5
        # the events: each node's exit, seen on its pidfd (readable once the process ends);
        # the timeout only ends a hung test, the figure itself is measured by a benchmark
        pidfds = {}
        for p in nodes:
            try:
                pidfds[p] = os.pidfd_open(p)
            except ProcessLookupError:
                pass  # already gone
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait(30)
        try:
            pending = set(pidfds.values())
            while pending:
                ready, _, _ = select.select(list(pending), [], [], 60.0)
                if not ready:
                    break
                pending -= set(ready)
        finally:
            for fd in pidfds.values():
                os.close(fd)
        assert [p for p in nodes if process_running(p)] == []
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
        launcher.stderr.close()
