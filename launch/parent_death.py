"""No orphans: every node of a run dies with the process that started it (issue 11).

On Linux, ``prctl(PR_SET_PDEATHSIG, sig)`` asks the kernel to send ``sig`` to this process
when its parent (the thread that forked it) dies, however it dies (``kill -9`` included). The
launcher's fork server is the parent of every node, and the launcher is the fork server's
parent, so the chain is: launcher dies → the fork server is killed → each node is killed
(or, for the recorder, terminated: it closes its log).

The request must be made before the parent can die unseen. A process whose parent died
before it asked sees that its parent is no longer the one it was forked by and exits at once;
for that it must know that pid *before* its parent can die, so it cannot read it later with
``getppid()`` (by then it may be the reaper's). Hence:

* the fork server arms itself when it imports this module (a ``forkserver`` preload), against
  the launcher's pid in :data:`LAUNCHER_PID_ENV` (set by the launcher before it starts the
  server);
* and it registers an ``os.register_at_fork`` hook that arms every child it forks with
  SIGKILL in the first instant after the fork, against the fork server's own pid — before the
  child runs any of multiprocessing's or our code. (A child armed only in its process target
  raced the launcher's death: the recorder once outlived a killed launcher, armed against the
  reaper.)

:func:`die_with_parent` in a node's process target (``launch/run.py``) changes the signal
(the recorder: SIGTERM) against that same fork-server pid. Elsewhere than Linux it does
nothing (returns False).

Use::

    die_with_parent()                   # SIGKILL when the parent dies (at-fork: already so)
    die_with_parent(signal.SIGTERM)     # the recorder: closes the log on the signal
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

LAUNCHER_PID_ENV = "SIGNALFREE_LAUNCHER_PID"  # the launcher's pid, for its fork server
_PR_SET_PDEATHSIG = 1
_fork_server_pid: int | None = None  # set in the fork server; its children inherit it
_forking_pid: int | None = None  # the pid that last called fork (an at-fork "before" hook)
_forked_by: int | None = None  # in a child of the fork server: its pid, read at the fork


def _prctl_pdeathsig(sig: int) -> bool:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0


def die_with_parent(sig: int = signal.SIGKILL, *, parent_pid: int | None = None) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies; exit at once if the
    parent is already gone. ``parent_pid``: the pid this process was forked by (default: the
    fork server's, in a child of the launcher's fork server; else the current parent). True
    if armed."""
    if not sys.platform.startswith("linux"):
        return False
    expected = parent_pid
    if expected is None:
        expected = _forked_by if _forked_by is not None else os.getppid()
    if not _prctl_pdeathsig(sig):
        return False
    if os.getppid() != expected:
        os._exit(1)  # the parent died before the request: it would never fire
    return True


def _before_fork() -> None:
    global _forking_pid
    _forking_pid = os.getpid()


def _after_fork_in_child() -> None:
    """In a child of the fork server: SIGKILL on the fork server's death. A process forked by
    a node (the hooks are inherited) is not armed here."""
    global _forked_by
    if _forking_pid is not None and _forking_pid == _fork_server_pid:
        _forked_by = _forking_pid
        die_with_parent(signal.SIGKILL, parent_pid=_forked_by)
    else:
        _forked_by = None


def _arm_fork_server() -> None:
    """In the fork server (its parent is the launcher named by the environment): arm it, and
    arm each child it forks at the fork."""
    global _fork_server_pid
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if not (launcher and launcher.isdigit() and os.getpid() != int(launcher)):
        return
    if not die_with_parent(signal.SIGKILL, parent_pid=int(launcher)):
        return
    _fork_server_pid = os.getpid()
    os.register_at_fork(before=_before_fork, after_in_child=_after_fork_in_child)


_arm_fork_server()
