"""When ``signalfree run`` starts each agent process and when it reaps it.

An agent is started shortly before its CAV arrives and reaped once it has left, so at any time
only the CAVs in the control zone (one held at the entry counts) plus a small lead have a
process: memory stays flat over hours of traffic. Agents are started in roster order (the
coordinator's crossing order), so the coordinator never waits for a CAV that has not been
started, and no CAV waits for one either: a CAV waits only for its predecessors, which are
earlier in that order.

The start trigger, per time mode (``lead_s`` [s of sim time]):

- **deterministic** (no global clock): the next CAV, admitted at ``t_a``, is started once every
  live CAV's sim time (the ``t`` of its latest plan; its admission time before its first
  plan) has reached ``t_a − lead_s``, or at once when no CAV is live. The CAVs that are live
  advance whatever is started later, so this cannot deadlock, and starting later cannot change
  a result: each CAV waits for the plans that are current at its own sim time.
- **real time** (``realtime`` = X times real time, sim time 0 at ``wall_epoch_s``): at the
  wall time of ``t_a`` minus ``max(lead_s / X, MIN_WALL_LEAD_S)``, so its process is up before
  its CAV arrives.

A CAV stops counting as live once its exit plan is seen (its process then exits by itself)
or its process has ended (a crash); the process is joined then.

Use::

    sup = AgentSupervisor(scenario.roster(), start=lambda vid: spawn(vid), lead_s=2.0)
    watch.on_stamp = sup.observe          # every plan's PlanStamp, from the bus thread
    while not sup.finished:
        sup.start_due(); sup.reap()
        sup.wait(sup.wake_in_s())          # a start due, a CAV left, or that timeout
    sup.stats()                            # live agents: peak, mean over wall time
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import Callable, Protocol, Sequence

from signalfree.common.errors import ConfigError
from signalfree.common.messages import STATUS_EXIT, PlanStamp

log = logging.getLogger(__name__)

DEFAULT_LEAD_S = 2.0  # [s sim] how far ahead of its admission a CAV's process is started
MIN_WALL_LEAD_S = 1.0  # [s wall] real time: least head start of a process before its arrival
REAP_POLL_S = 0.25  # [s wall] re-check a process whose CAV has left until it has exited
# (it keeps its token AgentConfig.exit_linger_s after its exit plan: polling faster wastes CPU)
IDLE_POLL_S = 0.5  # [s wall] re-check for a crashed process when nothing else happens


class AgentProcess(Protocol):
    """What :class:`AgentSupervisor` needs of a started process (``multiprocessing``'s)."""

    exitcode: int | None
    pid: int | None

    def join(self, timeout: float | None = None) -> None: ...

    def is_alive(self) -> bool: ...


class AgentSupervisor:
    """Starts agents in roster order by the start trigger above and reaps them when done.

    ``roster``: (vid, admission time [s]) in crossing order. ``start(vid)``: starts that CAV's
    process and returns it. ``realtime``/``wall_epoch_s``: real-time mode (None:
    deterministic). ``clock``: the wall clock of real-time mode (tests pass a fake).
    Thread-safe: :meth:`observe` comes from a bus thread, the rest from the launcher's loop.
    """

    def __init__(self, roster: Sequence[tuple[str, float]], start: Callable[[str], AgentProcess],
                 *, lead_s: float = DEFAULT_LEAD_S, realtime: float | None = None,
                 wall_epoch_s: float = 0.0, clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if isinstance(lead_s, bool) or not isinstance(lead_s, (int, float)) \
                or math.isnan(lead_s) or lead_s < 0:  # inf: every agent at once
            raise ConfigError(f"the start lead must be a number of seconds >= 0, got {lead_s!r}")
        self._pending = deque((str(v), float(t)) for v, t in roster)
        self._n = len(self._pending)
        self._start = start
        self.lead_s = float(lead_s)
        self.realtime = realtime
        self._epoch = wall_epoch_s
        self._clock = clock
        self._mono = monotonic
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # a start may be due, or a CAV left
        self._procs: dict[str, AgentProcess] = {}  # started, not reaped
        self._sim_t: dict[str, float] = {}  # live CAVs (no exit plan seen): latest sim time
        self._left: set[str] = set()  # exit plan seen, process not reaped yet
        self.exitcodes: dict[str, int | None] = {}  # reaped: vid -> exit code
        self.started_at_s: dict[str, float] = {}  # vid -> sim time of the frontier at start
        self.served = 0  # exit plans seen
        self.first_admit_s: float | None = None
        self.last_exit_t_s: float | None = None
        # something the loop has not looked at yet: a CAV left, or poke(); wait() clears it
        self._news = False
        self._peak = 0
        self._area = 0.0  # ∫ live processes d(wall time)
        self._t0 = self._mono()
        self._t_last = self._t0

    # -- from the bus ---------------------------------------------------------------------
    def observe(self, stamp: PlanStamp) -> None:
        """A plan was published: its CAV's sim time moves on; an exit plan ends it."""
        with self._lock:
            if stamp.vid not in self._sim_t:
                return
            if stamp.status == STATUS_EXIT:
                del self._sim_t[stamp.vid]
                self._left.add(stamp.vid)
                self.served += 1
                self.last_exit_t_s = stamp.t if self.last_exit_t_s is None \
                    else max(self.last_exit_t_s, stamp.t)
                self._news = True
                self._changed.notify_all()
            else:
                self._sim_t[stamp.vid] = stamp.t
                # wake the loop only when this may start the next CAV (not on every plan)
                if self._pending and self.realtime is None and self._due(self._pending[0][1]):
                    self._changed.notify_all()

    def wait(self, timeout_s: float) -> None:
        """Block until a start may be due, a CAV has left or :meth:`poke` was called since
        the last call, or ``timeout_s`` [s wall]. A CAV that left before the last call and
        whose process has not ended yet does not end the wait (the loop would spin through
        its ``exit_linger_s``): :meth:`wake_in_s` bounds the wait for it."""
        with self._changed:
            if not self._news and not (self._pending and self._due(self._pending[0][1])):
                self._changed.wait(timeout_s)
            self._news = False

    def poke(self) -> None:
        """Wake :meth:`wait` now (a node's token went: the launcher's loop looks at it)."""
        with self._changed:
            self._news = True
            self._changed.notify_all()

    # -- from the launcher's loop ---------------------------------------------------------
    def _due(self, t_admit: float) -> bool:
        if self.realtime is not None:
            lead_wall = max(self.lead_s / self.realtime, MIN_WALL_LEAD_S)
            return self._clock() >= self._epoch + t_admit / self.realtime - lead_wall
        return not self._sim_t or min(self._sim_t.values()) >= t_admit - self.lead_s

    def start_due(self) -> list[str]:
        """Start every CAV the trigger allows now, in roster order; return their vids."""
        started = []
        while True:
            with self._lock:
                if not self._pending or not self._due(self._pending[0][1]):
                    break
                vid, t_admit = self._pending.popleft()
                self._sim_t[vid] = t_admit
                frontier = min(self._sim_t.values())
            proc = self._start(vid)
            with self._lock:
                self._account()
                self._procs[vid] = proc
                self.started_at_s[vid] = frontier
                if self.first_admit_s is None:
                    self.first_admit_s = t_admit
                self._peak = max(self._peak, len(self._procs))
            # at --log-level info, the line a watcher of the run can wait for (the first one
            # also says the recorder and the coordinator are up: they are started before)
            log.info("%s: agent process %s started", vid, getattr(proc, "pid", None))
            started.append(vid)
        return started

    def reap(self) -> list[str]:
        """Join every process that has ended; return their vids. A process that ended
        without an exit plan (a crash) stops counting as live too."""
        with self._lock:
            done = [(v, p) for v, p in self._procs.items() if p.exitcode is not None]
        for vid, proc in done:
            proc.join(0)
        with self._lock:
            self._account()
            for vid, proc in done:
                del self._procs[vid]
                self._sim_t.pop(vid, None)
                self._left.discard(vid)
                self.exitcodes[vid] = proc.exitcode
        return [v for v, _ in done]

    def wake_in_s(self) -> float:
        """How long the loop may wait for a bus event before it must look again [s wall]."""
        with self._lock:
            if self._left:
                return REAP_POLL_S
            if self.realtime is not None and self._pending:
                t_admit = self._pending[0][1]
                lead_wall = max(self.lead_s / self.realtime, MIN_WALL_LEAD_S)
                due = self._epoch + t_admit / self.realtime - lead_wall
                return max(0.0, min(IDLE_POLL_S, due - self._clock()))
            return IDLE_POLL_S

    def _account(self) -> None:
        now = self._mono()
        self._area += len(self._procs) * (now - self._t_last)
        self._t_last = now

    # -- what it has seen -----------------------------------------------------------------
    @property
    def finished(self) -> bool:
        """Every CAV started and every process reaped."""
        with self._lock:
            return not self._pending and not self._procs

    def finished_vids(self) -> tuple[str, ...]:
        """The CAVs whose exit plan was seen or whose process has ended, in roster order of
        start (what a restarted coordinator is told: ``CoordinatorConfig.finished``)."""
        with self._lock:
            done = set(self.exitcodes) | self._left
            return tuple(v for v in self.started_at_s if v in done)

    def running(self) -> dict[str, AgentProcess]:
        with self._lock:
            return dict(self._procs)

    @property
    def live(self) -> int:
        """Agent processes started and not reaped."""
        with self._lock:
            return len(self._procs)

    def frontier_s(self) -> float | None:
        """The least sim time of the live CAVs (the arrivals now being served), or the next
        admission when none is live; None once every CAV is done."""
        with self._lock:
            if self._sim_t:
                return min(self._sim_t.values())
            return self._pending[0][1] if self._pending else None

    def served_rate_veh_h(self) -> float | None:
        """CAVs that have left per hour of sim time since the first admission."""
        with self._lock:
            if not self.served or self.last_exit_t_s is None or self.first_admit_s is None:
                return None
            span = self.last_exit_t_s - self.first_admit_s
            return 3600.0 * self.served / span if span > 0 else None

    def stats(self) -> dict:
        """Live agent processes: ``peak`` and ``mean`` over wall time; ``started``; ``reaped``."""
        with self._lock:
            self._account()
            wall = self._t_last - self._t0
            return {"agents": self._n, "started": self._n - len(self._pending),
                    "reaped": len(self.exitcodes), "live_peak": self._peak,
                    "live_mean": self._area / wall if wall > 0 else float(len(self._procs)),
                    "served": self.served}
