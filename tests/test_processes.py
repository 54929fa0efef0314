"""common/processes.py: a live process runs, an ended one (exited, or a zombie) does not."""

import os
import subprocess
import sys

from signalfree.common.processes import process_running


def test_this_process_runs_and_nonsense_pids_do_not() -> None:
    assert process_running(os.getpid())
    for bad in (0, -1, True, "1"):
        assert not process_running(bad)


def test_a_child_runs_until_it_ends_zombie_or_reaped() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"],
                             stdin=subprocess.PIPE)
    assert process_running(child.pid)
    child.stdin.close()  # it exits; until waited for it is a zombie, which has ended too
    os.waitid(os.P_PID, child.pid, os.WEXITED | os.WNOWAIT)
    assert not process_running(child.pid)
    child.wait()
    assert not process_running(child.pid)
