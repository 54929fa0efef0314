"""The coordinator process: assigns identities and relays plans over a :class:`Bus`.

It takes no control decision. It listens to every announcement, plan and agent liveliness
token of one run, keeps the books in an :class:`~signalfree.coordinator.exchange.ExchangeBook`,
and publishes assignments, relayed plans and events. ``docs/coordinator.md`` has the rules.

Use::

    with InMemoryBus() as bus, Coordinator(bus, "r1", roster=[("v1", 0.0)]) as coord:
        ...                                  # the token RunKeys.coordinator_alive() is up: ready
        coord.counters.dropped               # {"undecodable": 1, ...}

or as a process: ``main(CoordinatorConfig(endpoint="tcp/127.0.0.1:7447", run_id="r1"))``,
which runs until SIGTERM/SIGINT.

Threads: bus callbacks may arrive on several threads. One lock guards the books and an outbox;
every decision appends its messages to the outbox while holding the lock, and whichever thread
finds the outbox idle publishes it in FIFO order outside the lock. So what is published to any
key is in decision order (an assignment's history replay always precedes a later plan), and a
publish that re-enters the coordinator (synchronous buses) cannot deadlock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, Callable, Mapping, Protocol, Sequence

from signalfree.common.bus import Bus, Handle
from signalfree.common.drop_tally import DEFAULT_INTERVAL_S, DropTally
from signalfree.common.errors import (
    ConfigError,
    MessageError,
    SchemaVersionError,
    UnknownKeyError,
)
from signalfree.common.keys import RunKeys, check_id, vid_of
from signalfree.common.messages import (
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
    RejoinMessage,
    decode_message,
)
from signalfree.common.params import LimitParams, RoadParams
from signalfree.common.processes import process_running
from signalfree.common.signals import SignalStop
from signalfree.common.vocabulary import DropReason, EventName
from signalfree.common.zenoh_security import NodeSecurity
from signalfree.coordinator.exchange import SOURCE, ExchangeBook
from signalfree.coordinator.ordering import (
    DEFAULT_ORDER,
    ORDER_POLICIES,
    OrderPolicy,
    make_policy,
)
from signalfree.coordinator.plan_check import PlanLimits

log = logging.getLogger(__name__)

# After this node's own link to the router came back, tokens that went are given this many
# reconnect periods of the bus (ZenohBus.reconnect_period_max_s: 0.5 s) before "vanished"
LINK_SETTLE_PERIODS = 10

# Drop reasons found before the books are consulted (the books add theirs: exchange.DROP_*),
# by their old names.
DROP_UNDECODABLE = DropReason.UNDECODABLE
DROP_SCHEMA = DropReason.SCHEMA
DROP_WRONG_KIND = DropReason.WRONG_KIND
DROP_KEY_MISMATCH = DropReason.KEY_MISMATCH
DROP_INTERNAL = DropReason.INTERNAL

_LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")

REBUILD_TIMEOUT_S = 5.0  # [s wall] a restarted coordinator waits this long for the rejoins
MAX_EARLY_PLANS = 1000  # plans of one CAV kept while its rejoin is awaited
# The relay and assignment publishers of a CAV that has left (or vanished) are released
# (Bus.release) once this many more CAVs have left after it: until then their caches still
# serve a restarted recorder's history query; after, an hour of traffic does not leave the
# bus with a publisher per CAV ever seen (each costs the session and the router work)
KEEP_DEPARTED = 32


class PendingCall(Protocol):
    """What a timer factory returns: a call that will happen unless cancelled."""

    def cancel(self) -> None: ...


TimerFactory = Callable[[float, Callable[[], None]], PendingCall]


def thread_timer(delay_s: float, fn: Callable[[], None]) -> PendingCall:
    """The default timer factory: ``fn()`` on a daemon thread after ``delay_s`` [s, wall]."""
    timer = threading.Timer(delay_s, fn)
    timer.daemon = True
    timer.start()
    return timer


@dataclass(frozen=True)
class CoordinatorCounters:
    """A snapshot of what the coordinator has seen and done."""

    dropped: Mapping[str, int]  # reason -> messages dropped for it
    notes: Mapping[str, int]  # anomalies warned about but kept (exchange.NOTE_*)
    events: Mapping[str, int]  # event name -> EventMessages published on RunKeys.event()
    announces: int  # announcements received (decodable or not)
    plans: int  # plan messages received (decodable or not)
    assigned: int  # AssignMessages published (re-sends included)
    relayed: int  # messages published on relay keys (history replays and vanished events too)
    publish_failed: int  # publishes the bus raised on (logged)

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def to_dict(self) -> dict[str, Any]:
        return {"dropped": dict(self.dropped), "notes": dict(self.notes),
                "events": dict(self.events), "announces": self.announces, "plans": self.plans,
                "assigned": self.assigned, "relayed": self.relayed,
                "publish_failed": self.publish_failed}


class Coordinator:
    """Assigns identities and relays plans for the run ``run_id`` on ``bus``.

    ``roster``: the expected (vid, admission time) of every CAV, for deterministic ordering;
    None for real-time mode. ``vanish_grace_s``: how long after a liveliness token goes the
    CAV is declared vanished, in case its exit plan is still on its way (0: at once).
    ``timer``: how the grace is waited for, ``timer(delay_s, fn) -> handle with cancel()``
    (default :func:`thread_timer`; tests pass a fake and fire it themselves). It is called
    under the coordinator's lock, so it must not call ``fn`` before returning.
    ``plan_limits``: the road's limits the plans are checked against (``plan_check``).
    ``process_running``: ``pid -> bool``, whether a CAV's process (the pid it announced) still
    runs, when the CAVs run on this host (``signalfree run``; ``common/processes.py``); None
    (the default): not known. With it, a token that goes while its process still runs (its
    session lost its lease under load and will reconnect) is not a vanishing: the grace is
    waited again, and the CAV vanishes once its process has ended, or once its token has
    been gone ``alive_timeout_s`` [s on ``clock``] (a hung process).
    ``emit_drop_events``: also publish ``EventMessage(event="dropped")`` events, so a drop
    shows in the run's log and not only in this process's counters: at most one per reason
    per ``drop_interval_s`` [s on ``clock``], with the count it stands for
    (``common/drop_tally.py``), so a flood of junk is not echoed as a flood of events. The
    log lines of drops go through the same tally (one per reason per interval, with its count)
    whether or not events are emitted. A message above its sender's rate limit at the bus seam
    (``common/rate_limit.py``) is a drop too, ``rate_limited``.
    """

    def __init__(self, bus: Bus, run_id: str | RunKeys,
                 roster: Sequence[tuple[str, float]] | None = None, *,
                 vanish_grace_s: float = 0.0, roster_tol_s: float = 1e-6,
                 emit_drop_events: bool = True, timer: TimerFactory = thread_timer,
                 order: str | OrderPolicy = DEFAULT_ORDER,
                 road: RoadParams | None = None,
                 lane_margin_s: float | None = None,
                 plan_limits: PlanLimits | None = None,
                 drop_interval_s: float = DEFAULT_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic,
                 restarted: bool = False, finished: Sequence[str] = (),
                 rebuild_timeout_s: float = REBUILD_TIMEOUT_S,
                 process_running: Callable[[int], bool] | None = None,
                 alive_timeout_s: float = 30.0) -> None:
        if not (isinstance(vanish_grace_s, (int, float)) and math.isfinite(vanish_grace_s)
                and vanish_grace_s >= 0):
            raise ConfigError(f"vanish_grace_s must be a number >= 0, got {vanish_grace_s!r}")
        self._bus = bus
        self.keys = run_id if isinstance(run_id, RunKeys) else RunKeys(run_id)
        policy = (order if isinstance(order, OrderPolicy)
                  else make_policy(order, road, lane_margin_s=lane_margin_s))
        self._book = ExchangeBook(roster, roster_tol_s=roster_tol_s, policy=policy,
                                  limits=plan_limits, finished=finished,
                                  rebuilding=restarted)
        # A restart (module docstring, "Restart"): plans of a live CAV that has not rejoined
        # yet wait for its rejoin; in real-time mode new announcements wait for the rebuild.
        self._restarted = restarted
        self._rebuild_timeout_s = float(rebuild_timeout_s)
        self._early_plans: dict[str, list[tuple[str, bytes]]] = {}
        self._held_announces: list[tuple[str, bytes]] = []
        self._rebuilt = not restarted
        self._rebuild_timer: PendingCall | None = None
        self._grace = float(vanish_grace_s)
        self._emit_drops = emit_drop_events
        self._tally = DropTally(drop_interval_s, clock)
        self._lock = threading.Lock()
        # (key, payload) to publish, or (key, None): release the key's publisher (Bus.release)
        self._outbox: deque[tuple[str, bytes | None]] = deque()
        self._departed: deque[str] = deque()  # CAVs gone, publishers not released yet
        self._draining = False
        self._handles: list[Handle] = []
        self._token: Handle | None = None
        self._timer = timer
        self._timers: dict[str, PendingCall] = {}
        self._process_running = process_running
        self._alive_timeout_s = float(alive_timeout_s)
        self._clock = clock
        self._gone_at: dict[str, float] = {}  # vid -> clock() when its token went (pid checks)
        self._alive: set[str] = set()
        self._started = False
        self._closed = False
        self._sim_now = 0.0  # latest sim time seen in an accepted message [s]
        self._dropped: dict[str, int] = {}
        self._events: dict[str, int] = {}
        self._announced: set[str] = set()
        self._n = {"announces": 0, "plans": 0, "assigned": 0, "relayed": 0, "publish_failed": 0}

    # -- life cycle ---------------------------------------------------------------------
    def start(self) -> None:
        """Declare the subscriptions and the liveliness watch, then the readiness token."""
        with self._lock:
            if self._started:
                raise RuntimeError("coordinator already started")
            if self._closed:
                raise RuntimeError("coordinator is closed")
            self._started = True
        k = self.keys
        try:
            too_big, limited = self._guard(self._on_oversized), self._guard(self._on_limited)
            self._handles.append(self._bus.subscribe(
                k.all_announces(), self._guard(self._on_announce), too_big, limited))
            self._handles.append(self._bus.subscribe(
                k.all_plans(), self._guard(self._on_plan), too_big, limited))
            self._handles.append(self._bus.subscribe(
                k.all_rejoins(), self._guard(self._on_rejoin), too_big, limited))
            self._handles.append(self._bus.watch_liveliness(
                k.all_alive(), self._guard(self._on_alive), self._guard(self._on_gone)))
            if self._restarted:  # the rebuild waits for the live CAVs, at most this long
                with self._lock:
                    self._rebuild_timer = self._timer(self._rebuild_timeout_s,
                                                      self._guard(self._rebuild_timed_out))
            # Last: whoever sees this token knows every subscription above is in place.
            self._token = self._bus.liveliness_token(k.coordinator_alive())
        except BaseException:
            self.close()
            raise
        log.info("coordinator ready on run %s (%s mode)", k.run_id,
                 "real-time" if self._book.roster is None
                 else f"roster of {len(self._book.roster)}")

    def close(self) -> None:
        """Withdraw the readiness token, undeclare everything, cancel pending vanish timers."""
        with self._lock:
            if self._closed:
                return
            self._drop_events(self._tally.flush())
            self._closed = True
            timers = list(self._timers.values())
            self._timers.clear()
            if self._rebuild_timer is not None:
                timers.append(self._rebuild_timer)
                self._rebuild_timer = None
        for timer in timers:
            timer.cancel()
        self._flush()
        handles = ([self._token] if self._token is not None else []) + self._handles[::-1]
        self._token, self._handles = None, []
        for handle in handles:
            try:
                handle.undeclare()
            except Exception:  # a closed session may refuse; closing must go on
                log.exception("undeclare failed")

    def __enter__(self) -> "Coordinator":
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what the lead can read ---------------------------------------------------------
    def ordering_stats(self) -> dict:
        """A reordering policy's figures (``ExchangeBook.ordering_stats``); {} under FIFO."""
        with self._lock:
            return self._book.ordering_stats()

    @property
    def counters(self) -> CoordinatorCounters:
        with self._lock:
            return CoordinatorCounters(
                dropped=MappingProxyType(dict(self._dropped)),
                notes=MappingProxyType(dict(self._book.notes)),
                events=MappingProxyType(dict(self._events)),
                announces=self._n["announces"], plans=self._n["plans"],
                assigned=self._n["assigned"], relayed=self._n["relayed"],
                publish_failed=self._n["publish_failed"])

    def crossing_order(self) -> tuple[str, ...]:
        with self._lock:
            return self._book.crossing_order()

    def held(self) -> dict[str, int]:
        """The size of each per-CAV table (the books' ``ExchangeBook.held`` and this node's
        liveliness and vanish-timer tables): bounded by the live CAVs plus a constant."""
        with self._lock:
            return {**self._book.held(), "alive": len(self._alive),
                    "timers": len(self._timers), "gone_at": len(self._gone_at),
                    "departed": len(self._departed)}

    def waiting_for(self) -> tuple[str, ...]:
        """Roster CAVs not yet announced that hold back the next assignment."""
        with self._lock:
            return self._book.waiting_for()

    # -- handlers -----------------------------------------------------------------------
    def _guard(self, fn: Callable[..., None]) -> Callable[..., None]:
        """A bus callback that never raises: a bug is logged, counted, and the run goes on."""
        def handler(*args: Any) -> None:
            try:
                fn(*args)
            except Exception:
                log.exception("coordinator handler %s failed on %r", fn.__name__, args[:1])
                with self._lock:
                    self._count_drop(DROP_INTERNAL)
                self._flush()
        return handler

    def _decode(self, key: str, payload: bytes, cls: type) -> Any:
        """The message in ``payload`` if it is a ``cls`` for the vid in ``key``; else count
        the drop and return None."""
        try:
            msg = decode_message(payload)
        except SchemaVersionError as exc:
            return self._drop_early(key, DROP_SCHEMA, str(exc))
        except MessageError as exc:
            return self._drop_early(key, DROP_UNDECODABLE, str(exc))
        if not isinstance(msg, cls):
            return self._drop_early(key, DROP_WRONG_KIND,
                                    f"a {type(msg).__name__} on a {cls.__name__} key")
        if msg.vid != vid_of(key):
            return self._drop_early(key, DROP_KEY_MISMATCH, f"message vid {msg.vid!r}")
        return msg

    def _drop_early(self, key: str, reason: str, detail: str) -> None:
        with self._lock:
            self._drop(key, vid_of(key) or "", reason, detail, None)
        self._flush()
        return None

    def _on_oversized(self, key: str, size: int) -> None:
        self._drop_early(key, DropReason.OVERSIZED, f"{size} bytes")

    def _on_limited(self, key: str) -> None:
        self._drop_early(key, DropReason.RATE_LIMITED, "above its sender's rate limit")

    def _on_announce(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            self._n["announces"] += 1
        msg = self._decode(key, payload, AnnounceMessage)
        if msg is None:
            return
        with self._lock:
            if self._closed:
                return
            self._announced.add(msg.vid)
            if not self._rebuilt:
                # after a restart: taken once every live CAV is back in the books, so that
                # its predecessors are the right ones; a publisher's cache may also replay
                # the announcement of a CAV that then rejoins (dropped then)
                self._held_announces.append((key, payload))
                return
        if self._held_announces:
            self._release_held()
        self._announce(key, msg)

    def _announce(self, key: str, msg: AnnounceMessage) -> None:
        with self._lock:
            if self._closed:
                return
            decision = self._book.announce(msg)
            if decision.dropped is not None:
                self._drop(key, msg.vid, decision.dropped, decision.detail, msg.t)
            else:
                self._sim_now = max(self._sim_now, msg.t)
                if decision.resend is not None:
                    log.info("%s announced again: assignment re-sent", msg.vid)
                    self._send_assign(decision.resend, replay=False)
                elif not decision.assigned:
                    log.info("%s (t=%.6g s) waits for roster predecessor(s) %s", msg.vid,
                             msg.t, ", ".join(self._book.waiting_for()) or "-")
                for assign in decision.assigned:
                    self._send_assign(assign, replay=True)
        self._flush()

    def _on_plan(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            self._n["plans"] += 1
        plan = self._decode(key, payload, PlanMessage)
        if plan is None:
            return
        with self._lock:
            if self._closed:
                return
            if self._awaits_rejoin(plan.vid):
                self._early_plans.setdefault(plan.vid, []).append((key, payload))
                return
            if self._restarted and self._book.rejoined(plan.vid):
                history = self._book.history(plan.vid)
                if plan.k < len(history) and history[plan.k] == payload:
                    return  # published while its rejoin was made: already in the books
            self._record_plan(key, plan, payload)
        self._flush()

    def _awaits_rejoin(self, vid: str) -> bool:
        """After a restart: a plan of a live CAV the books have not rebuilt yet waits for its
        rejoin (its rejoin and its new plans come on two keys, in either order)."""
        return (self._restarted and not self._book.rejoined(vid)
                and len(self._early_plans.get(vid, ())) < MAX_EARLY_PLANS)

    def _record_plan(self, key: str, plan: PlanMessage, payload: bytes) -> None:
        """Under the lock: a plan into the books, and its relays."""
        decision = self._book.record_plan(plan, payload)
        if decision.dropped is not None:
            self._drop(key, plan.vid, decision.dropped, f"k={plan.k}: {decision.detail}",
                       plan.t)
        else:
            self._sim_now = max(self._sim_now, plan.t)
            if decision.notes:
                log.warning("plan %s k=%d: %s", plan.vid, plan.k, ", ".join(decision.notes))
            for target in decision.targets:
                self._relay(target, payload)
            if decision.left:
                self._drop_events(self._tally.flush())  # before the recorder may stop
                timer = self._timers.pop(plan.vid, None)
                self._gone_at.pop(plan.vid, None)
                if timer is not None:
                    timer.cancel()
                self._event(EventMessage(event=EventName.LEFT, vid=plan.vid, t=plan.t,
                                         source=SOURCE, detail={"k": plan.k}))
                self._departs(plan.vid)

    def _on_rejoin(self, key: str, payload: bytes) -> None:
        msg = self._decode(key, payload, RejoinMessage)
        if msg is None:
            return
        with self._lock:
            if self._closed:
                return
            decision = self._book.rejoin(msg)
            if decision.dropped is not None:
                self._drop(key, msg.vid, decision.dropped,
                           f"rejoin part {msg.part}: {decision.detail}", msg.t)
            else:
                for target, relayed in decision.relays:
                    self._relay(target, relayed)
                for assign in decision.assigned:
                    self._send_assign(assign, replay=True)
                if decision.complete:
                    sent = {}
                    for target, _ in decision.relays:
                        sent[target] = sent.get(target, 0) + 1
                    log.warning("%s rejoined: order %s, %d part(s)", msg.vid, msg.order,
                                msg.parts)
                    # the answer: its assignment again (the agent waits for it before it
                    # ends, if it has exited while no coordinator was there)
                    self._publish(self.keys.assign(msg.vid),
                                  self._book.assignment(msg.vid).encode())
                    last = self._book.last_sim_time(msg.vid)
                    self._event(EventMessage(
                        event=EventName.REJOINED, vid=msg.vid,
                        t=msg.t if last is None else last, source=SOURCE,
                        detail={"order": msg.order, "parts": msg.parts, "relayed": sent}))
                    for early_key, early in self._early_plans.pop(msg.vid, []):
                        plan = PlanMessage.decode(early)
                        if plan.k >= len(self._book.history(msg.vid)):  # else in the rejoin
                            self._record_plan(early_key, plan, early)
                    self._check_rebuilt()
            release = self._rebuilt and bool(self._held_announces)
        self._flush()
        if release:
            self._release_held()

    def _check_rebuilt(self) -> None:
        """Under the lock: the rebuild is done once every live CAV has rejoined or announced."""
        if self._rebuilt:
            return
        if all(self._book.rejoined(v) for v in self._alive):
            self._end_rebuild()

    def _end_rebuild(self) -> None:
        self._rebuilt = True
        self._book.end_rebuild()
        if self._rebuild_timer is not None:
            self._rebuild_timer.cancel()
            self._rebuild_timer = None

    def _rebuild_timed_out(self) -> None:
        with self._lock:
            if self._closed or self._rebuilt:
                return
            waiting = sorted(v for v in self._alive if not self._book.rejoined(v))
            log.warning("rebuild: no rejoin from %s within %.1f s; going on without",
                        ", ".join(waiting), self._rebuild_timeout_s)
            self._end_rebuild()
        self._release_held()

    def _release_held(self) -> None:
        """Process the announcements held during the rebuild in admission-time order (receipt
        order among equal times): they arrive all at once when the coordinator comes back, in
        any order, and a CAV taken before one admitted earlier in its lane would be ordered
        before a car that is already ahead of it."""
        with self._lock:
            held, self._held_announces = self._held_announces, []
            held = [(k, p) for k, p in held if not self._book.rejoined(vid_of(k) or "")]
        announces = [(key, AnnounceMessage.decode(payload)) for key, payload in held]
        for key, msg in sorted(announces, key=lambda km: km[1].t):  # a stable sort
            self._announce(key, msg)

    def _on_alive(self, key: str) -> None:
        vid = vid_of(key)
        if vid is None:
            return
        with self._lock:
            self._alive.add(vid)
            self._gone_at.pop(vid, None)
            timer = self._timers.pop(vid, None)  # the token came back within the grace
        if timer is not None:
            timer.cancel()
            log.warning("%s: liveliness token back within the grace period", vid)

    def _on_gone(self, key: str) -> None:
        vid = vid_of(key)
        if vid is None:
            return
        with self._lock:
            if self._closed:
                return
            self._alive.discard(vid)
            if not self._rebuilt:
                self._check_rebuilt()
                if self._rebuilt and self._held_announces:  # the one it waited for is gone
                    self._rebuild_timer = self._timer(0.0, self._guard(self._release_held))
            if self._process_running is not None:
                self._gone_at.setdefault(vid, self._clock())
            if self._grace > 0:
                if vid not in self._timers:
                    self._schedule_vanish(vid, self._grace)
                return
        self._vanish(vid)

    def _link_settling(self) -> bool:
        """Whether this node's own link to the router is down or newer than the grace: then
        a token that went may be every token going with a crashed router, and coming back
        with the link (``ZenohBus.connected_for_s``; a bus without it is never settling)."""
        connected_for_s = getattr(self._bus, "connected_for_s", None)
        if connected_for_s is None:
            return False
        up = connected_for_s()
        # the other clients reconnect within the bus's reconnect period of the router once
        # they try; a busy one (solving) may try later: LINK_SETTLE_PERIODS of them, and its
        # token arrives within the grace after that
        return up is None or up < self._grace + LINK_SETTLE_PERIODS * \
            self._bus.reconnect_period_max_s

    def _schedule_vanish(self, vid: str, delay_s: float) -> None:
        """Under the lock: call :meth:`_vanish` for ``vid`` after ``delay_s``."""
        vanish = self._guard(self._vanish)
        self._timers[vid] = self._timer(delay_s, lambda: vanish(vid))

    def _still_running(self, vid: str) -> bool:
        """Under the lock: ``vid``'s token is gone but its process runs on, not for longer
        than ``alive_timeout_s``: check again after the grace (at least 0.1 s)."""
        if self._process_running is None or vid not in self._gone_at \
                or self._book.exited(vid):
            return False
        pid = self._book.announced_pid(vid)
        if pid is None or not self._process_running(pid):
            return False
        gone_s = self._clock() - self._gone_at[vid]
        if gone_s >= self._alive_timeout_s:
            log.warning("%s: liveliness token gone for %.1f s while its process %d runs: "
                        "taken as hung", vid, gone_s, pid)
            return False
        if vid not in self._timers:
            log.warning("%s: liveliness token gone but its process %d still runs (a lost "
                        "lease?): not vanished; checking again", vid, pid)
        self._schedule_vanish(vid, max(self._grace, 0.1))
        return True

    def _vanish(self, vid: str) -> None:
        if self._grace > 0 and self._link_settling():
            with self._lock:  # ask again after another grace period
                if self._closed or vid in self._alive or vid not in self._timers:
                    return
                vanish = self._guard(self._vanish)
                self._timers[vid] = self._timer(self._grace, lambda: vanish(vid))
            return
        with self._lock:
            if self._closed:
                return
            if self._grace > 0 and vid in self._alive:  # back meanwhile
                self._timers.pop(vid, None)
                return
            self._timers.pop(vid, None)
            if vid in self._alive or self._still_running(vid):
                return  # its token is back, or its process still runs: not vanished
            self._gone_at.pop(vid, None)
            decision = self._book.vanished(vid)
            if decision is not None:
                log.warning("%s vanished after k=%s (t=%.6g s); telling %s", vid,
                            decision.event.detail.get("k"), decision.event.t,
                            ", ".join(decision.targets) or "nobody")
                self._publish(self.keys.event(), decision.payload)
                self._events[EventName.VANISHED] = self._events.get(EventName.VANISHED, 0) + 1
                for target in decision.targets:
                    self._relay(target, decision.payload)
                for target, pred in decision.inherited:  # its predecessors' sets, history first
                    for payload in self._book.history(pred):
                        self._relay(target, payload)
                self._departs(vid)
            else:
                released = self._book.vanished_unannounced(vid)
                if released is not None:
                    log.warning("%s vanished before announcing: taken off the roster", vid)
                    self._event(EventMessage(event=EventName.VANISHED, vid=vid, t=self._sim_now,
                                             source=SOURCE,
                                             detail={"k": None, "plans": 0, "announced": False,
                                                     "assigned": False}))
                    for assign in released:
                        self._send_assign(assign, replay=True)
        self._flush()

    # -- under the lock: decisions to messages ------------------------------------------
    def _send_assign(self, assign: AssignMessage, *, replay: bool) -> None:
        # a reordering policy's reassignments go first, so that the assignment (the last
        # message on the key) tells the agent its schedule is complete
        for change in self._book.changes(assign.vid):
            self._publish(self.keys.assign(assign.vid), change.encode())
        self._publish(self.keys.assign(assign.vid), assign.encode())
        self._n["assigned"] += 1
        if replay:
            log.info("assigned %s: i=%d d=%s h=%s q=%s p=%s", assign.vid, assign.order,
                     assign.direction, assign.leader, assign.lateral, assign.opposite)
            for pred in self._book.sources(assign.vid):
                for payload in self._book.history(pred):
                    self._relay(assign.vid, payload)

    def _relay(self, target: str, payload: bytes) -> None:
        self._publish(self.keys.relay(target), payload)
        self._n["relayed"] += 1

    def _event(self, event: EventMessage) -> None:
        self._publish(self.keys.event(), event.encode())
        self._events[event.event] = self._events.get(event.event, 0) + 1

    def _count_drop(self, reason: str) -> None:
        self._dropped[reason] = self._dropped.get(reason, 0) + 1

    def _drop(self, key: str, vid: str, reason: str, detail: str, t: float | None) -> None:
        """Count a drop; the log line and the ``dropped`` event go through the tally, so a
        flood is one line and one event per reason per interval, with its count."""
        self._count_drop(reason)
        if not self._closed:
            if t is None or not math.isfinite(t):  # a forged plan's NaN is no event time
                t = self._book.last_sim_time(vid) if vid else None
            self._drop_events(self._tally.add(reason, {
                "vid": vid, "t": self._sim_now if t is None else t,
                "key": self.keys.strip(key), "detail": detail[:500]}))

    def _drop_events(self, due: list[tuple[str, dict]]) -> None:
        for reason, detail in due:
            detail = dict(detail)
            vid, t = detail.pop("vid"), detail.pop("t")
            log.warning("dropped %d message(s) for %s, the last on %s: %s", detail["count"],
                        reason, detail["key"], detail["detail"])
            if self._emit_drops:
                self._event(EventMessage(event=EventName.DROPPED, vid=vid, t=t, source=SOURCE,
                                         detail=detail))

    def _publish(self, key: str, payload: bytes) -> None:
        self._outbox.append((key, payload))

    def _departs(self, vid: str) -> None:
        """``vid`` has left or vanished: release the publishers of the CAV that left
        ``KEEP_DEPARTED`` departures before it (in the outbox, after what is published to
        them before now)."""
        self._departed.append(vid)
        while len(self._departed) > KEEP_DEPARTED:
            old = self._departed.popleft()
            self._outbox.append((self.keys.relay(old), None))
            self._outbox.append((self.keys.assign(old), None))

    # -- outside the lock ---------------------------------------------------------------
    def _flush(self) -> None:
        """Publish the outbox in FIFO order, unless another call is already doing it."""
        with self._lock:
            if self._draining:
                return
            self._draining = True
        try:
            while True:
                with self._lock:
                    if not self._outbox:
                        self._draining = False
                        return
                    key, payload = self._outbox.popleft()
                try:
                    if payload is None:
                        self._bus.release(key)
                    else:
                        self._bus.publish(key, payload)
                except Exception:
                    log.exception("publish on %s failed", key)
                    with self._lock:
                        self._n["publish_failed"] += 1
        except BaseException:
            with self._lock:
                self._draining = False
            raise


@dataclass(frozen=True)
class CoordinatorConfig:
    """What the coordinator process needs."""

    endpoint: str  # the router, tcp/127.0.0.1:<port>
    run_id: str
    # (vid, admission time [s]) of every CAV; None: real-time mode
    roster: tuple[tuple[str, float], ...] | None = None
    log_level: str = "INFO"
    vanish_grace_s: float = 0.5  # [s] wall time between a token going and "vanished"
    roster_tol_s: float = 1e-6  # [s] allowed |announced t - roster t|
    emit_drop_events: bool = True
    allow_remote: bool = False  # the --allow-remote opt-in: an endpoint off 127.0.0.1
    order: str = DEFAULT_ORDER  # crossing-order policy, one of ORDER_POLICIES
    road: dict | None = None  # RoadParams as a dict (the policy's zone model); None: defaults
    # the entry rule's margin over t_δ in a lane (common.scenario.entry_lane_margin_s), for the
    # policy's zone model; None: the paper's rule's
    lane_margin_s: float | None = None
    security: NodeSecurity | None = None  # a secure run's credentials (common/zenoh_security)
    plan_limits: PlanLimits | None = None  # the road's limits for plan_check (None: no params)
    # a restart (docs/coordinator.md, "Restart"): rebuild the books from the agents' rejoins;
    # ``finished``: the CAVs the launcher saw end before it
    restarted: bool = False
    finished: tuple[str, ...] = ()
    limits: LimitParams = field(default_factory=LimitParams)  # the bus's per-sender rate limits
    # the CAVs run on this host (signalfree run): a token gone while its process runs is not
    # a vanishing (Coordinator's process_running); False across hosts or pid namespaces
    local_processes: bool = False
    alive_timeout_s: float = 30.0  # [s wall] token gone, process running: then taken as hung

    def __post_init__(self) -> None:
        if self.order not in ORDER_POLICIES:
            raise ConfigError(f"unknown crossing-order policy {self.order!r}; choose one of "
                              f"{', '.join(ORDER_POLICIES)}")
        if not isinstance(self.endpoint, str) or not self.endpoint:
            raise ConfigError(f"endpoint must be a non-empty string, got {self.endpoint!r}")
        check_id("run id", self.run_id)
        if self.log_level.upper() not in _LOG_LEVELS:
            raise ConfigError(f"log_level must be one of {_LOG_LEVELS}, got {self.log_level!r}")
        if self.roster is not None:
            try:
                roster = tuple((str(v), float(t)) for v, t in self.roster)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"roster must be a list of (vid, t) pairs: {exc}") from None
            object.__setattr__(self, "roster", roster)
        for name in ("vanish_grace_s", "roster_tol_s", "alive_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a number >= 0, got {value!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "CoordinatorConfig":
        """From a plain mapping (a TOML table, parsed CLI options); unknown keys are an error."""
        known = [f.name for f in fields(cls)]
        unknown = [k for k in data if k not in known]
        if unknown:
            raise UnknownKeyError("coordinator configuration", unknown, known)
        return cls(**data)


def _open_bus(endpoint: str, allow_remote: bool = False,
              security: NodeSecurity | None = None, road: RoadParams | None = None,
              limits: LimitParams | None = None) -> Bus:
    # Imported here: the Zenoh bus is not needed (nor imported) by anything else in this module.
    from signalfree.common.zenoh_bus import NODE_CONNECT_RETRY_S, ZenohBus, recovery_for
    from signalfree.common.zenoh_config import client_config

    road = road or RoadParams()
    return ZenohBus.open(client_config(endpoint, allow_remote=allow_remote,
                                       security=security),
                         recovery_for(road.v_max_mps, road.ds_m, road.exit_step + 1),
                         connect_retry_s=NODE_CONNECT_RETRY_S, limits=limits or LimitParams())


def main(config: CoordinatorConfig, *, stop: threading.Event | None = None) -> int:
    """Run the coordinator until SIGTERM/SIGINT (or ``stop`` is set); close everything; 0."""
    level = getattr(logging, config.log_level.upper())
    logging.basicConfig(level=level,
                        format="%(asctime)s coordinator %(levelname)s %(name)s: %(message)s")
    logging.getLogger("signalfree").setLevel(level)
    stop = stop if stop is not None else threading.Event()
    with SignalStop(on_signal=None) as signals:
        road = None if config.road is None else RoadParams(**config.road)
        bus = _open_bus(config.endpoint, config.allow_remote, config.security, road,
                        config.limits)
        try:
            with Coordinator(bus, config.run_id, config.roster,
                             vanish_grace_s=config.vanish_grace_s,
                             roster_tol_s=config.roster_tol_s,
                             emit_drop_events=config.emit_drop_events,
                             order=config.order,
                             road=None if config.road is None else RoadParams(**config.road),
                             lane_margin_s=config.lane_margin_s,
                             plan_limits=config.plan_limits,
                             restarted=config.restarted,
                             finished=config.finished,
                             process_running=process_running if config.local_processes
                             else None,
                             alive_timeout_s=config.alive_timeout_s) as coordinator:
                # a signal ends the wait at once; ``stop`` (a caller's thread) within 0.5 s
                while not signals.wait(0.5) and not stop.is_set():
                    pass
                log.info("coordinator stopping: %s", coordinator.counters.to_dict())
        finally:
            bus.close()
    return 0
