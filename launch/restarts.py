"""The launcher's supervision of the recorder and the routers, and the node faults that test it.

``signalfree run`` keeps its recorder alive: :class:`RecorderSupervisor` watches the recorder
process (its sentinel: an event, never a poll) and, when it dies before it has finished (exit
code other than 0), starts a new one, at most ``max_restarts`` (3) times in a run. The new
recorder continues the log as a new part of the same split set (``RecorderConfig.resume``:
same run id, ``run_1.mcap``, ...) and fills what it missed from the publishers' caches (its
Zenoh subscriber's history, ``common/zenoh_bus.py``, *Recovery*); the CAVs whose exit the
launcher has already seen are passed to it as ended, so it never waits for an exit whose
publisher is gone.

A router is restarted by :meth:`launch.mesh.Mesh.restart` on the same endpoint: the launcher
hosts the routers in its own process (``launch/mesh.py``), so a crash is their session closing
under every client, and a restart is a new router session on the same port; the clients
reconnect by themselves and their subscribers recover what they missed from the publishers'
caches (Zenoh's sample-miss detection on the heartbeats, and history for the publishers they
see again).

:class:`NodeFaults` carries out the ``[[fault]]`` entries aimed at nodes (``target =
"recorder"`` or ``"router"``): each once the run's sim time (the latest plan time the
launcher has seen) reaches its ``at_s``; ``restart = false`` leaves the node dead.

Use (as ``launch/run.py`` does)::

    recorders = RecorderSupervisor(ctx, target, rec_cfg, watch, ready_key)
    recorders.start()                  # and wait for its token
    faults = NodeFaults(node_faults, watch, recorders, mesh)
    ...                                # the run
    faults.stop(); recorders.finish(timeout_s)   # no more restarts; join the last recorder
    recorders.report()                 # {"restarts": n, "kills": [...], "exitcodes": [...]}
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import threading
import time
from multiprocessing.connection import wait as wait_for_sentinels

log = logging.getLogger(__name__)

MAX_RESTARTS = 3  # a node that crashes more often than this in a run is left dead
READY_TIMEOUT_S = 30.0  # [s wall] a restarted recorder's token, then it counts as failed


class RecorderSupervisor:
    """Start the recorder and restart it when it crashes (module docstring).

    ``target(cfg)`` is the process entry point; ``config`` the first recorder's
    ``RecorderConfig``; ``watch`` the launcher's view of the bus (``alive`` tokens and
    ``exited`` CAVs, under ``watch.cond``); ``ready_key`` the recorder's liveliness token.
    """

    def __init__(self, ctx, target, config, watch, ready_key: str, *,
                 max_restarts: int = MAX_RESTARTS, restart: bool = True,
                 start_lock=None) -> None:
        self._ctx, self._target, self._config = ctx, target, config
        self._start_lock = start_lock or threading.Lock()  # Mesh.lock: not while it is down
        self._watch, self._ready_key = watch, ready_key
        self.max_restarts = max_restarts
        self.restart_enabled = restart
        self._lock = threading.Lock()
        self._process = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self.restarts = 0
        self.exitcodes: list[int | None] = []  # of every recorder that ended, in order
        self.restart_wall_s: list[float] = []  # [s wall] from a death to the new one's token

    @property
    def process(self):
        with self._lock:
            return self._process

    def start(self) -> bool:
        """Start the first recorder; True once its token is seen (30 s at most)."""
        self._spawn(self._config)
        ok = self._wait_ready()
        self._thread = threading.Thread(target=self._supervise, name="recorder-supervisor",
                                        daemon=True)
        self._thread.start()
        return ok

    def stop_restarting(self) -> None:
        self._stopping.set()

    def finish(self, timeout_s: float) -> bool:
        """No more restarts; wait up to ``timeout_s`` for the current recorder to end by
        itself. True if it did; else it is still running (the caller stops it)."""
        self._stopping.set()
        p = self.process
        if p is not None:
            p.join(timeout_s)
        if self._thread is not None:
            self._thread.join(5.0)
        return p is None or not p.is_alive()

    def report(self) -> dict:
        return {"restarts": self.restarts, "exitcodes": list(self.exitcodes),
                "restart_wall_s": list(self.restart_wall_s)}

    # -- internals ---------------------------------------------------------------------
    def _spawn(self, config) -> None:
        p = self._ctx.Process(target=self._target, args=(config,), name="recorder")
        with self._start_lock:
            p.start()
        with self._lock:
            self._process = p

    def _wait_ready(self) -> bool:
        w = self._watch
        with w.cond:
            return w.cond.wait_for(lambda: self._ready_key in w.alive, READY_TIMEOUT_S)

    def _supervise(self) -> None:
        while True:
            p = self.process
            wait_for_sentinels([p.sentinel])
            p.join()
            self.exitcodes.append(p.exitcode)
            if p.exitcode == 0 or self._stopping.is_set():
                return
            if not self.restart_enabled or self.restarts >= self.max_restarts:
                log.error("the recorder died (exit code %s); not restarted (%d restart(s) "
                          "so far)", p.exitcode, self.restarts)
                return
            t0 = time.perf_counter()
            w = self._watch
            with w.cond:
                # its token goes with it: wait for that, so the new one's is not mistaken
                w.cond.wait_for(lambda: self._ready_key not in w.alive, READY_TIMEOUT_S)
                ended = frozenset(w.exited)
            self.restarts += 1
            log.warning("the recorder died (exit code %s); restarting it (%d of %d), "
                        "continuing %s", p.exitcode, self.restarts, self.max_restarts,
                        self._config.out)
            self._spawn(dataclasses.replace(self._config, resume=True, ended=ended,
                                            overwrite=False))
            if self._wait_ready():
                self.restart_wall_s.append(time.perf_counter() - t0)


class NodeFaults:
    """Carry out the node faults (``launch.faults.Fault`` with ``on_node``) in a thread, each
    once the run's sim time (``watch.t_max``) reaches its ``at_s``; ``kills``: what was done."""

    def __init__(self, faults, watch, recorders: RecorderSupervisor | None, mesh,
                 router_index: int = 0) -> None:
        self._faults = sorted((f for f in faults if f.on_node), key=lambda f: f.at_s)
        self._watch, self._recorders, self._mesh = watch, recorders, mesh
        self._router_index = router_index
        self._stop = threading.Event()
        self.kills: list[dict] = []
        self._thread = None
        if self._faults:
            self._thread = threading.Thread(target=self._run, name="node-faults", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._watch.cond:
            self._watch.cond.notify_all()
        if self._thread is not None:
            self._thread.join(30.0)

    def _run(self) -> None:
        w = self._watch
        for fault in self._faults:
            with w.cond:
                w.cond.wait_for(lambda: w.t_max >= fault.at_s or self._stop.is_set())
                t_run = w.t_max
            if self._stop.is_set():
                return
            try:
                self.kills.append({"target": fault.target, "at_s": fault.at_s,
                                   "run_t_s": t_run, **self._kill(fault)})
            except Exception as exc:  # a fault that fails is reported, never fatal
                log.exception("fault on the %s failed", fault.target)
                self.kills.append({"target": fault.target, "at_s": fault.at_s,
                                   "run_t_s": t_run, "error": str(exc)})

    def _kill(self, fault) -> dict:
        if fault.target == "recorder":
            rec = self._recorders
            rec.restart_enabled = rec.restart_enabled and fault.restart
            p = rec.process
            if p is None or p.exitcode is not None:
                log.warning("fault on the recorder skipped: it has already exited")
                return {"killed": False}
            log.warning("fault: kill -9 the recorder at run time %.3f s", fault.at_s)
            p.kill()
            p.join(10.0)
            return {"killed": p.exitcode == -signal.SIGKILL}
        if fault.target == "router":
            log.warning("fault: the router %d crashes at run time %.3f s%s",
                        self._router_index, fault.at_s, "" if fault.restart else " for good")
            down_s = self._mesh.restart(self._router_index, reopen=fault.restart)
            return {"killed": True, "restarted": fault.restart, "down_wall_s": down_s}
        raise ValueError(f"no node fault for target {fault.target!r}")
