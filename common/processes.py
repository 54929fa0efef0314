"""Whether a process on this host is still running, for a node that knows a peer's pid.

The coordinator uses it to tell a CAV whose liveliness token went because its process died
(``kill -9``, a crash) from one whose token went while its process lives on (its Zenoh session
lost its lease under load, and reconnects): only the first has vanished. Only meaningful when
the peers run on this host (``signalfree run``); across hosts or pid namespaces the answer is
not known, and the caller must not ask.

``descendants`` lists a process's children, grandchildren and so on, from ``/proc`` (the
no-orphans test and ``benchmarks/node_faults.py`` watch a launcher's run with it).

Use::

    from signalfree.common.processes import descendants, process_running
    process_running(4242)    # True: exists and is not a zombie; False: gone or a zombie
    descendants(4242)        # [pids] below 4242 (empty without /proc)
"""

from __future__ import annotations

import os


def process_running(pid: int) -> bool:
    """True if process ``pid`` exists on this host and has not ended (a zombie, dead but not
    yet reaped by its parent, has ended)."""
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            state = fh.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):  # no /proc entry: gone (or no /proc: ask with a signal)
        if os.path.isdir("/proc"):
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    return state not in (b"Z", b"X")


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children first, then theirs), read from ``/proc``."""
    children: dict[int, list[int]] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for name in entries:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as fh:
                ppid = int(fh.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out
