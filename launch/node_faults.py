"""The ``[[fault]]`` entries aimed at nodes (``launch/faults.py``), carried out during a run.

A fault on the coordinator or the recorder kills -9 its process through the node's
:class:`~signalfree.launch.node_supervisor.NodeSupervisor` (``kill(injected=True)``), which
then restarts it, or gives up (``restart = false``, or its third crash). A router has no
process: a fault on it is :meth:`launch.mesh.Mesh.restart` (its session closes under every
client; with ``restart`` true a new router opens on the same endpoint at once).

Each fault is carried out once the run's sim time (``now_s()``: the latest plan time the
launcher has seen) reaches its ``at_s``: at the very plan that makes it so, by a thread
(:meth:`NodeFaults.start`) woken by ``cond``, the condition the launcher notifies on every
plan and liveliness change. A second fault on a node waits until the node has been restarted
after the first (its new process's token notifies ``cond``). :meth:`NodeFaults.inject` is one
step of it (what is due now), for tests without threads. ``injected`` lists what was done
(the summary's ``run.node_faults``). A router crashed with ``restart = false`` is a node given
up: :attr:`NodeFaults.failure` is then the one line that says so, and ``on_failure`` is called
(the launcher ends the run with exit code 3, as for a coordinator or a recorder given up).

Use (as ``launch/run.py`` does)::

    faults = NodeFaults(config.faults, {"coordinator": coord_sup, "recorder": rec_sup}, mesh,
                        now_s=watch.run_time_s)
    faults.start(watch.cond)   # a thread
    ...                        # the run
    faults.stop()
    faults.injected            # [{"target", "at_s", "run_s", "killed", ...}, ...]
    faults.failure             # None, or why the run must end (a router closed for good)
"""

from __future__ import annotations

import logging
import threading
from typing import Callable, Mapping

log = logging.getLogger(__name__)

SAFETY_POLL_S = 0.5  # [s wall] the thread looks again this often even if not woken
ROUTER = "router"


class NodeFaults:
    """Carry out the node faults of ``faults`` (those with ``on_node``). ``nodes``: the
    supervised node processes by name; ``mesh``: the run's routers (a router fault restarts
    router ``router_index``, the hub by default); ``now_s()``: the run's sim time [s]."""

    def __init__(self, faults, nodes: Mapping, mesh, now_s: Callable[[], float], *,
                 router_index: int = 0, on_failure: Callable[[], None] | None = None) -> None:
        self._pending = sorted((f for f in faults if f.on_node), key=lambda f: f.at_s)
        for f in self._pending:
            if f.target != ROUTER and f.target not in nodes:
                raise ValueError(f"no supervised node for the fault on {f.target!r}")
        self._nodes = nodes
        self._mesh = mesh
        self._now_s = now_s
        self._router_index = router_index
        self._killed: dict[str, int] = {}  # node -> the attempt (process number) last killed
        self.injected: list[dict] = []
        self.failure: str | None = None  # a router closed for good: why the run must end
        self._on_failure = on_failure
        self._stop = threading.Event()
        self._cond: threading.Condition | None = None
        self._thread: threading.Thread | None = None

    @property
    def pending(self) -> bool:
        return bool(self._pending)

    def start(self, cond: threading.Condition) -> None:
        """Carry out the faults in a thread, woken whenever ``cond`` is notified."""
        if not self._pending:
            return
        self._cond = cond
        self._thread = threading.Thread(target=self._run, name="node-faults", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """No more faults; join the thread."""
        self._stop.set()
        if self._cond is not None:
            with self._cond:
                self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(30.0)

    def _run(self) -> None:
        while self._pending and not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._stop.is_set() or self._due(), SAFETY_POLL_S)
            if not self._stop.is_set():
                self.inject()  # outside the lock: a router's close calls back into it

    def _due(self) -> bool:
        """Whether the first pending fault may be carried out now."""
        fault = self._pending[0]
        if self._now_s() < fault.at_s:
            return False
        if fault.target == ROUTER:
            return True
        node = self._nodes[fault.target]
        # a node killed by the last fault and not restarted (and ready) yet: this one waits
        killed = self._killed.get(fault.target)
        restarted = killed is None or any(r["attempt"] > killed for r in list(node.restarts))
        return restarted or node.gave_up or node.finished

    def inject(self) -> None:
        """Carry out every fault that is due now (in ``at_s`` order)."""
        while self._pending and self._due():
            now = self._now_s()
            fault = self._pending[0]
            self._pending.pop(0)
            record = {"target": fault.target, "at_s": fault.at_s, "run_s": now}
            try:
                record.update(self._router(fault) if fault.target == ROUTER
                              else self._kill(fault))
            except Exception as exc:  # a fault that fails is reported, never fatal
                log.exception("fault on the %s failed", fault.target)
                record["error"] = str(exc)
            self.injected.append(record)

    def _kill(self, fault) -> dict:
        node = self._nodes[fault.target]
        node.restart = node.restart and fault.restart
        attempt = node.attempt
        killed = node.kill(injected=True)
        if killed:
            self._killed[fault.target] = attempt
        else:
            log.warning("fault on the %s at %.3f s skipped: it is not running",
                        fault.target, fault.at_s)
        return {"killed": killed}

    def _router(self, fault) -> dict:
        log.warning("fault: the router %d crashes at run time %.3f s%s", self._router_index,
                    fault.at_s, "" if fault.restart else " for good")
        down_s = self._mesh.restart(self._router_index, reopen=fault.restart)
        if not fault.restart:
            self.failure = (f"the router {self._router_index} crashed and may not be restarted "
                            "(restart = false): the CAVs are left in their safe state")
            log.error("%s", self.failure)
            if self._on_failure is not None:
                self._on_failure()
        return {"killed": True, "restarted": fault.restart, "down_wall_s": down_s}
