"""No orphans: every node of a run dies with the process that started it (issue 11).

On Linux, ``prctl(PR_SET_PDEATHSIG, sig)`` asks the kernel to send ``sig`` to this process
when its parent (the thread that forked it) dies, however it dies (``kill -9`` included). The
launcher's fork server is the parent of every node, and the launcher is the fork server's
parent, so the chain is: launcher dies → the fork server is killed → each node is killed
(or, for the recorder, terminated: it closes its log). A process whose parent died before it
could ask (the race between fork and ``prctl``) sees that its parent is no longer the one it
was forked by and exits at once.

:func:`die_with_parent` is called first thing in every node's process target
(``launch/run.py``); importing this module in the fork server (a ``forkserver`` preload)
does it for the fork server, keyed by :data:`LAUNCHER_PID_ENV`, which the launcher sets to
its own pid before it starts the server. Elsewhere than Linux it does nothing (returns False).

Use::

    die_with_parent()                   # SIGKILL when the parent dies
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


def die_with_parent(sig: int = signal.SIGKILL, *, parent_pid: int | None = None) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies; exit at once if the
    parent (``parent_pid``, default the current one) is already gone. True if armed."""
    if not sys.platform.startswith("linux"):
        return False
    expected = os.getppid() if parent_pid is None else parent_pid
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        return False
    if os.getppid() != expected or not _launcher_alive():
        os._exit(1)  # the parent (or the launcher) died before the request: it would never fire
    return True


def _launcher_alive() -> bool:
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if not launcher or not launcher.isdigit():
        return True
    try:
        os.kill(int(launcher), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _arm_fork_server() -> None:
    """In the fork server (its parent is the launcher named by the environment): arm."""
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if launcher and launcher.isdigit() and os.getpid() != int(launcher):
        die_with_parent(signal.SIGKILL, parent_pid=int(launcher))


_arm_fork_server()
