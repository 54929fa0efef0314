"""launch/parent_death: a fork server's child dies with it, even when the server dies in the
instant between the fork and the child's first line of code (the race that once left a
recorder running after its launcher was killed)."""

import os
import select
import subprocess
import sys
import textwrap

import pytest

from signalfree.common.processes import process_running

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="PR_SET_PDEATHSIG, pidfd")

# The "fork server": arms itself against this test process (the launcher's role), forks a
# child, prints the child's pid and kills itself. ``GATE``: an at-fork hook registered before
# parent_death's, so it runs first in the child, holds the child until the server has died:
# parent_death's own hook then finds its parent gone.
SERVER = textwrap.dedent("""
    import os, signal, sys, time
    gate, pid_file = sys.argv[1] == "gate", sys.argv[2]
    r, w = os.pipe()
    def hold_until_server_died():
        os.close(w)
        while os.read(r, 1):
            pass
    if gate:
        os.register_at_fork(after_in_child=hold_until_server_died)
    import signalfree.launch.parent_death  # arms this process and its future children
    pid = os.fork()
    if pid == 0:
        while True:  # the child of a server that is gone: only its armed death ends it
            time.sleep(3600)
    with open(pid_file, "w") as fh:
        fh.write(str(pid))
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _child_of_killed_server(mode: str, tmp_path) -> int:
    from signalfree.launch.parent_death import LAUNCHER_PID_ENV

    env = dict(os.environ, **{LAUNCHER_PID_ENV: str(os.getpid())})
    pid_file = tmp_path / "child.pid"
    # the child's output is not captured: a pipe it holds would keep run() waiting
    server = subprocess.run([sys.executable, "-c", SERVER, mode, str(pid_file)], env=env,
                            stdout=subprocess.DEVNULL, timeout=120)
    assert server.returncode == -9
    return int(pid_file.read_text())


def _ends(pid: int) -> bool:
    """Wait for ``pid``'s exit on its pidfd (the event); the timeout only ends a hung test."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        select.select([fd], [], [], 60.0)
    finally:
        os.close(fd)
    return not process_running(pid)


@pytest.mark.parametrize("mode", ["plain", "gate"])
def test_a_child_of_the_fork_server_dies_with_it(mode, tmp_path):
    child = _child_of_killed_server(mode, tmp_path)
    try:
        assert _ends(child)
    finally:
        if process_running(child):
            os.kill(child, 9)


def test_a_process_forked_by_a_node_is_not_armed_against_the_fork_server():
    # a node's own child (the at-fork hooks are inherited) keeps the default: not killed, and
    # not made to exit because its parent is not the fork server
    code = textwrap.dedent("""
        import os, sys
        import signalfree.launch.parent_death as pd
        node = os.fork()
        if node == 0:  # the node
            grandchild = os.fork()
            if grandchild == 0:
                os._exit(0 if pd._forked_by is None else 5)
            _, status = os.waitpid(grandchild, 0)
            os._exit(os.waitstatus_to_exitcode(status))
        _, status = os.waitpid(node, 0)
        sys.exit(os.waitstatus_to_exitcode(status))
    """)
    from signalfree.launch.parent_death import LAUNCHER_PID_ENV

    env = dict(os.environ, **{LAUNCHER_PID_ENV: str(os.getpid())})
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=120).returncode == 0
