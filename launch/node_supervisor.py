"""Supervision of one long-lived node process of a run (coordinator, recorder): restart on crash.

A :class:`NodeSupervisor` owns the current process of one node. The launcher's loop calls
:meth:`NodeSupervisor.poll` on every turn (and whenever the node's liveliness token goes);
a process that has ended while the node is supervised is a *crash*, whatever its exit code,
except exit code 0 of a node that finishes by itself (``may_finish``: the recorder, once
every CAV's end is recorded), which is its end: :attr:`finished`.
After a crash the node is started again by the same ``start`` callable (same credentials,
same configuration; ``start(attempt)`` may add what the launcher has seen since, e.g. the
CAVs that have finished) unless it may not be: ``restart=False`` (a ``[[fault]]`` entry's
``restart = false``) or this was its ``max_crashes``-th crash (default 3, issue 11). Then the
supervisor has *given up*: :attr:`gave_up` is set and :attr:`reason` is one line saying why;
the launcher ends the run with exit code 3. The routers have no process: their faults are
carried out by ``launch/node_faults.py`` through ``launch/mesh.py``.

Every restart is recorded in :attr:`restarts` (the summary lists them): the crash's exit code
(``-9`` for ``kill -9``), wall time of the crash seen and of the new process started,
relative to the supervisor's creation, and whether the crash was injected (a fault).

Use::

    sup = NodeSupervisor("coordinator", start=lambda attempt: fork_coordinator(attempt),
                         ready=lambda proc: token_seen_or_dead(proc))
    sup.start()                      # the first process; waits for ``ready`` if given
    while running:
        sup.poll()                   # restarts a crashed node, or gives up
        if sup.gave_up: print(sup.reason); return 3
    sup.kill(injected=True)          # fault injection: SIGKILL the current process
    sup.wait_finished(60.0)          # may_finish: until it ends by itself (restarted meanwhile)
    sup.stop()                       # the end of the run: no longer a crash when it exits
    sup.to_dict()                    # {"node", "crashes", "restarts": [...], "gave_up", ...}

Thread-safe: ``poll`` and ``kill`` may come from different threads.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable, Protocol

log = logging.getLogger(__name__)

MAX_CRASHES = 3  # a node that crashes this many times in a run is not restarted again


class NodeProcess(Protocol):
    """What :class:`NodeSupervisor` needs of a process (``multiprocessing``'s)."""

    exitcode: int | None
    pid: int | None

    def join(self, timeout: float | None = None) -> None: ...

    def is_alive(self) -> bool: ...

    def kill(self) -> None: ...


class NodeSupervisor:
    """The supervised life of one node. ``start(attempt)`` starts process number ``attempt``
    (0 for the first) and returns it; ``ready(proc)``, if given, blocks until that process is
    ready (its liveliness token) and returns whether it is; ``restart``: whether a crashed
    node may be started again at all; ``max_crashes``: the crash at which it gives up;
    ``may_finish``: exit code 0 is the node's own end, not a crash."""

    def __init__(self, name: str, start: Callable[[int], NodeProcess], *,
                 ready: Callable[[NodeProcess], bool] | None = None, restart: bool = True,
                 max_crashes: int = MAX_CRASHES, may_finish: bool = False,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if max_crashes < 1:
            raise ValueError(f"max_crashes must be >= 1, got {max_crashes}")
        self.name = name
        self._start = start
        self._ready = ready
        self.restart = restart
        self.max_crashes = max_crashes
        self.may_finish = may_finish
        self._mono = monotonic
        self._t0 = monotonic()
        self._lock = threading.RLock()
        self.proc: NodeProcess | None = None
        self.attempt = -1
        self.crashes = 0
        self.restarts: list[dict] = []
        self.gave_up = False
        self.finished = False  # may_finish: the node ended by itself (exit code 0)
        self.reason: str | None = None
        self._crash_exitcodes: list[int | None] = []
        self._crashed: NodeProcess | None = None  # the last process seen crash
        self._stopped = False
        self._injected: set[int] = set()  # pids killed by a fault

    def start(self) -> NodeProcess:
        """Start the first process (or the next one) and wait for it to be ready."""
        with self._lock:
            self.attempt += 1
            proc = self._start(self.attempt)
            self.proc = proc
        if self._ready is not None and not self._ready(proc):
            log.error("%s (attempt %d) did not become ready", self.name, self.attempt)
        return proc

    def kill(self, *, injected: bool = True) -> bool:
        """SIGKILL the current process (a fault); False if there is none alive."""
        with self._lock:
            proc = self.proc
            if proc is None or proc.exitcode is not None or self._stopped or self.finished:
                return False
            if injected and proc.pid is not None:
                self._injected.add(proc.pid)
            try:
                proc.kill()
            except ProcessLookupError:
                return False
            log.warning("%s: kill -9 (pid %s)%s", self.name, proc.pid,
                        " (fault)" if injected else "")
            return True

    def poll(self) -> bool:
        """Look at the current process: restart it if it crashed and may be restarted, or give
        up. Returns True if it crashed since the last look."""
        with self._lock:
            proc = self.proc
            if (proc is None or self._stopped or self.gave_up or self.finished
                    or proc.exitcode is None):
                return False
            proc.join(0)
            if self.may_finish and proc.exitcode == 0:
                self.finished = True
                log.info("%s finished (exit code 0)", self.name)
                return False
            self.crashes += 1
            self._crash_exitcodes.append(proc.exitcode)
            self._crashed = proc
            t_crash = self._mono() - self._t0
            injected = proc.pid in self._injected
            record = {"node": self.name, "crash": self.crashes, "exitcode": proc.exitcode,
                      "injected": injected, "crash_wall_s": round(t_crash, 3)}
            if not self.restart or self.crashes >= self.max_crashes:
                self.gave_up = True
                why = ("crashed and may not be restarted (restart = false)" if not self.restart
                       else f"crashed {self.crashes} times")
                self.reason = (f"the {self.name} {why} (last exit code {proc.exitcode}): not "
                               "restarted; the CAVs are left in their safe state")
                log.error("%s", self.reason)
                return True
            log.warning("%s crashed (exit code %s, crash %d of at most %d): restarting",
                        self.name, proc.exitcode, self.crashes, self.max_crashes - 1)
        self.start()
        with self._lock:
            record["restarted_wall_s"] = round(self._mono() - self._t0, 3)
            record["attempt"] = self.attempt
            self.restarts.append(record)
        return True

    def wait_finished(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s wall] for a node that finishes by itself (``may_finish``)
        to end, restarting it if it crashes meanwhile (woken by its exit, never a poll). True
        once it has finished; False if it gave up, was stopped or is still running then."""
        deadline = self._mono() + timeout_s
        while True:
            self.poll()
            with self._lock:
                if self.finished or self.gave_up or self._stopped:
                    return self.finished
                proc = self.proc
            left = deadline - self._mono()
            if proc is None or left <= 0:
                return False
            proc.join(left)
            if proc.exitcode is None:  # the time is out
                return False

    def stop(self) -> None:
        """From now on an exit of the node is the end of the run, not a crash."""
        with self._lock:
            self._stopped = True

    def to_dict(self) -> dict:
        """What the summary says of this node: crashes, restarts, whether it gave up or
        finished, and the exit code of each of its processes that has ended, in order."""
        with self._lock:
            exitcodes = list(self._crash_exitcodes)
            proc = self.proc
            if proc is not None and proc is not self._crashed and proc.exitcode is not None:
                exitcodes.append(proc.exitcode)
            return {"node": self.name, "crashes": self.crashes, "restarts": list(self.restarts),
                    "gave_up": self.gave_up, "finished": self.finished, "reason": self.reason,
                    "exitcodes": exitcodes}
