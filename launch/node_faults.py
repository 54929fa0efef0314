"""The ``[[fault]]`` entries aimed at nodes (``launch/faults.py``), carried out during a run.

A fault on the coordinator or the recorder kills -9 its process through the node's
:class:`~signalfree.launch.node_supervisor.NodeSupervisor` (``kill(injected=True)``), which
then restarts it, or gives up (``restart = false``, or its third crash). A router has no
process: a fault on it is :meth:`launch.mesh.Mesh.restart` (its session closes under every
client; with ``restart`` true a new router opens on the same endpoint at once).

Each fault is carried out once the run's sim time (``now_s()``: the latest plan time the
launcher has seen) reaches its ``at_s``, from the launcher's loop: :meth:`NodeFaults.inject`
on every turn, and the loop wakes every :data:`FAULT_POLL_S` while one is pending. A second
fault on a node waits until the node has been restarted after the first. ``injected`` lists
what was done (the summary's ``run.node_faults``).

Use (as ``launch/run.py`` does)::

    faults = NodeFaults(config.faults, {"coordinator": coord_sup, "recorder": rec_sup}, mesh,
                        now_s=lambda: watch.t_max)
    while running:
        faults.inject()
        ...
    faults.injected   # [{"target", "at_s", "run_s", "killed", ...}, ...]
"""

from __future__ import annotations

import logging
from typing import Callable, Mapping

log = logging.getLogger(__name__)

FAULT_POLL_S = 0.02  # [s wall] how often a node fault that is not due yet is looked at
ROUTER = "router"


class NodeFaults:
    """Carry out the node faults of ``faults`` (those with ``on_node``). ``nodes``: the
    supervised node processes by name; ``mesh``: the run's routers (a router fault restarts
    router ``router_index``, the hub by default); ``now_s()``: the run's sim time [s]."""

    def __init__(self, faults, nodes: Mapping, mesh, now_s: Callable[[], float], *,
                 router_index: int = 0) -> None:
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

    @property
    def pending(self) -> bool:
        return bool(self._pending)

    def inject(self) -> None:
        """Carry out every fault that is due (in ``at_s`` order)."""
        while self._pending:
            now = self._now_s()
            fault = self._pending[0]
            if now < fault.at_s:
                return
            if fault.target != ROUTER:
                node = self._nodes[fault.target]
                if self._killed.get(fault.target) == node.attempt and not node.gave_up \
                        and not node.finished:
                    return  # the last kill is not handled yet: this one waits for the restart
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
        self._killed[fault.target] = node.attempt
        node.restart = node.restart and fault.restart
        killed = node.kill(injected=True)
        if not killed:
            log.warning("fault on the %s at %.3f s skipped: it is not running",
                        fault.target, fault.at_s)
        return {"killed": killed}

    def _router(self, fault) -> dict:
        log.warning("fault: the router %d crashes at run time %.3f s%s", self._router_index,
                    fault.at_s, "" if fault.restart else " for good")
        down_s = self._mesh.restart(self._router_index, reopen=fault.restart)
        return {"killed": True, "restarted": fault.restart, "down_wall_s": down_s}
