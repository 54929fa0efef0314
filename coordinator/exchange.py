"""The relay's bookkeeping: crossing order, predecessors, information sets. No I/O.

The intersection: four single lanes, each named by its direction of travel. N and S are
opposite, E and W are opposite, N/S are perpendicular to E/W. Each lane runs through a control
zone of length L, then the merging zone MZ of length S, shared by all four::

                       S |   ^ N
                         v   |
                      +---------+
          W <-------  |   MZ    |  <-------
          E ------->  |  (S m)  |  ------->
                      +---------+
                       S |   ^ N
                         v   |

For CAV i (crossing order i = 1, 2, ... FIFO by admission time into the control zone), the CAVs
admitted before it fall into three sets (paper, section 2):

    C_i  same direction           -> h = the last of C_i: the CAV directly ahead in the lane
    L_i  perpendicular directions -> q = the last of L_i
    O_i  opposite direction       -> p = the last of O_i

Example, arrivals N E N S W W E (orders 1..7)::

    i  d   h  q  p
    1  N   -  -  -
    2  E   -  1  -
    3  N   1  2  -
    4  S   -  2  3
    5  W   -  4  2
    6  W   5  4  2
    7  E   2  4  6

Exchange rule: the information set I_X(k) is every plan X has published up to its step k. CAV Y
receives I_h, I_q and I_p; so every plan of X goes to each Y that has X as its h, q or p (X's
*dependents*). A dependent assigned late first gets X's history so far, in k order, then every
new plan: it never misses one. If X vanishes (its liveliness token goes before its exit plan),
the "vanished" event is appended to I_X and sent to the dependents, so none of them waits
forever.

Forgetting (FIFO, the default order). The book holds what a future CAV can still need, not
the whole run: a CAV that has finished (exited or vanished), is no longer the last assigned
CAV of any direction and has no dependent that is still on the road (which could vanish and
hand it on: the inheritance above) can never again be named h, q or p, and its dependents
have had all of its plans, so it is forgotten at the next call that changes the book (not at once: its history
may still be replayed to the CAV just assigned). So the per-CAV tables hold the CAVs announced
and not finished, at most four last CAVs (one per direction), and a bounded window of forgotten
vids (:data:`GONE_WINDOW`, kept to name the drop of a late message from one):
:meth:`ExchangeBook.held` counts them. The roster itself (the schedule given up front) is not
state and is kept. A reordering policy keeps every CAV (its order book may still name any).

Ordering. With a roster (the expected (vid, t) of every CAV, from the scenario), a CAV is
assigned only once every roster CAV with an earlier t has announced; assignments are then made
in t order, however the announcements interleave in wall-clock time. Without a roster
(real-time mode) a CAV is assigned on receipt, which in real time is sim-time order.

Rebuild (a restarted coordinator, issue 11). A new book starts empty; each live agent sends a
rejoin (``RejoinMessage``, in parts): its announcement, its assignment, its own plans, and the
plans it holds of each source (h, q, p, and those inherited from a vanished CAV), byte for
byte. From these the book restores every CAV with its crossing order (``rejoin``), including
recently exited or vanished ones that only a dependent's cache still holds, and remembers what
each dependent has of each source. Once a dependent's parts are all in, it is sent what it
lacks (the plans published while no coordinator relayed), then relayed as usual. In roster
mode the cursor does not move past a roster CAV that is neither rebuilt nor known to have
finished (``finished``: the CAVs the launcher saw end before the restart), so no new CAV is
assigned before the ones ahead of it are back in the books; a finished CAV no cache holds is
counted as assigned (so orders stay unique and increasing) and is not named again. Reordering
policies are not rebuilt (the order book is not in the rejoins). Nothing is forgotten during
the rebuild (``rebuilding`` until ``end_rebuild``): an exited CAV's full plans may come from
its own rejoin before the dependent that lacks them has rejoined.

Use::

    book = ExchangeBook(roster=[("v1", 0.0), ("v2", 1.3)])
    decision = book.announce(announce_msg)      # AnnounceDecision: assigned, dropped
    for assign in decision.assigned:
        ...                                      # publish assign, then the predecessors' history
    relay = book.record_plan(plan_msg, payload)  # RelayDecision: targets or a drop reason
    gone = book.vanished("v1")                   # VanishDecision or None

All methods are plain bookkeeping; the caller (``coordinator.node``) serialises calls, logs
and publishes.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from signalfree.common.errors import ConfigError, MessageError
from signalfree.common.messages import (
    STATUS_EXIT,
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
    ReassignMessage,
    RejoinMessage,
)
from signalfree.common.vocabulary import DropReason, EventName
from signalfree.coordinator.ordering import (
    OPPOSITE,
    PERPENDICULAR,
    Arrival,
    CrossingOrder,
    OrderPolicy,
)
from signalfree.coordinator.plan_check import PlanLimits, check_plan

log = logging.getLogger(__name__)


SOURCE = "coordinator"  # EventMessage.source of everything the coordinator reports

# Drop reasons (also the keys of the coordinator's ``dropped`` counter), by their old names.
DROP_NOT_IN_ROSTER = DropReason.NOT_IN_ROSTER
DROP_ROSTER_TIME = DropReason.ROSTER_TIME
DROP_DUPLICATE_ANNOUNCE = DropReason.DUPLICATE_ANNOUNCE
DROP_CONFLICTING_ANNOUNCE = DropReason.CONFLICTING_ANNOUNCE
DROP_UNASSIGNED = DropReason.UNASSIGNED
DROP_WRONG_PID = DropReason.WRONG_PID
DROP_IDENTITY = DropReason.IDENTITY
DROP_DUPLICATE_K = DropReason.DUPLICATE_K
DROP_OUT_OF_ORDER_K = DropReason.OUT_OF_ORDER_K
DROP_AFTER_EXIT = DropReason.AFTER_EXIT
DROP_AFTER_VANISHED = DropReason.AFTER_VANISHED

# Anomalies that are warned about and counted but do not drop anything.
NOTE_EQUAL_TIMES = "equal_admission_times"  # Assumption 2 violated; tie broken by vid
NOTE_TIME_INVERSION = "admission_time_inversion"  # real-time mode: receipt order != t order
NOTE_K_GAP = "k_gap"  # a sender skipped steps; the plan is kept
NOTE_REANNOUNCE = "reannounce"  # the same announcement again: the assignment is re-sent

GONE_WINDOW = 256  # forgotten vids remembered, to drop a late message from one by its reason


@dataclass(frozen=True)
class Predecessors:
    """Whose information sets a CAV receives (each None when the set is empty)."""

    h: str | None  # leader: directly ahead in the same lane
    q: str | None  # lateral: the last perpendicular CAV before it
    p: str | None  # opposite: the last opposite CAV before it

    def __iter__(self) -> Iterator[str]:
        """The predecessors that exist, in the order h, q, p."""
        return iter([v for v in (self.h, self.q, self.p) if v is not None])


@dataclass(frozen=True)
class AnnounceDecision:
    """What an announcement leads to: assignments released now, or a drop."""

    vid: str
    assigned: tuple[AssignMessage, ...] = ()  # possibly several (roster mode), in order
    resend: AssignMessage | None = None  # a repeated announcement: send its assignment again
    dropped: str | None = None  # a DROP_* reason
    detail: str = ""
    notes: tuple[str, ...] = ()  # NOTE_* anomalies seen (warned, not dropped)

    @property
    def ok(self) -> bool:
        return self.dropped is None


@dataclass(frozen=True)
class RelayDecision:
    """Where a plan goes: to ``targets`` (the sender's current dependents), or dropped."""

    vid: str
    k: int
    targets: tuple[str, ...] = ()
    dropped: str | None = None
    detail: str = ""
    left: bool = False  # an exit plan: the CAV has left (emit a "left" event)
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.dropped is None


@dataclass(frozen=True)
class VanishDecision:
    """A CAV that went away before its exit plan: the event, its bytes and who gets them."""

    vid: str
    event: EventMessage
    payload: bytes  # event.encode(), also appended to the CAV's history
    targets: tuple[str, ...]  # current dependents
    # (dependent, predecessor of the vanished CAV) pairs: the dependent now gets that
    # predecessor's information set too (send its history after the event)
    inherited: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class RejoinDecision:
    """What one part of a CAV's rejoin leads to (a restarted coordinator's rebuild)."""

    vid: str
    relays: tuple[tuple[str, bytes], ...] = ()  # (target, payload): what a dependent lacks
    assigned: tuple[AssignMessage, ...] = ()  # assignments this releases (roster mode)
    restored: tuple[str, ...] = ()  # CAVs this part restored or extended (itself, a source)
    complete: bool = False  # the CAV's last part: its rejoin is done
    dropped: str | None = None
    detail: str = ""


@dataclass
class _Cav:
    announce: AnnounceMessage
    assign: AssignMessage | None = None
    preds: Predecessors | None = None
    dependents: list[str] = field(default_factory=list)
    history: list[bytes] = field(default_factory=list)  # plans (and a vanished event), in order
    last_k: int | None = None
    last_t: float | None = None
    last_plan: PlanMessage | None = None  # the last accepted plan (plan_check compares to it)
    n_plans: int = 0
    exited: bool = False
    vanished: bool = False
    extra: list[str] = field(default_factory=list)  # rejoin: sources inherited from vanished


class ExchangeBook:
    """Crossing order, predecessors and information sets of one run.

    ``roster``: the expected ``(vid, admission time t)`` of every CAV, or None for real-time
    mode. ``roster_tol_s``: how far an announced t may differ from the roster's [s].
    Not thread-safe: the caller holds one lock around every call.
    """

    def __init__(self, roster: Sequence[tuple[str, float]] | None = None, *,
                 roster_tol_s: float = 1e-6, policy: OrderPolicy | None = None,
                 limits: PlanLimits | None = None, finished: Sequence[str] = (),
                 rebuilding: bool = False) -> None:
        policy = policy or OrderPolicy()
        if policy.reorders and roster is None:
            raise ConfigError(f"crossing-order policy {policy.name!r} reorders CAVs: it needs "
                              "the deterministic (roster) mode")
        self.policy = policy
        # a reordering policy: the order book, and each CAV's reassignments
        self._crossing = CrossingOrder(policy) if policy.reorders else None
        self._changes: dict[str, tuple[ReassignMessage, ...]] = {}
        if not (roster_tol_s >= 0.0 and math.isfinite(roster_tol_s)):
            raise ConfigError(f"roster_tol_s must be a finite number >= 0, got {roster_tol_s!r}")
        self._tol = float(roster_tol_s)
        self._limits = limits  # plan_check's road limits (None: the parameter-free checks)
        self._cavs: dict[str, _Cav] = {}  # accepted announcements not forgotten yet
        self._order: dict[str, int] = {}  # assigned vids held -> crossing order (in order)
        self._n_assigned = 0  # assignments made (FIFO: the crossing order of the last one)
        self._last: dict[str, str] = {}  # direction -> last assigned vid of it
        self._last_t: float | None = None  # admission time of the last assigned CAV
        self._last_vid: str | None = None
        self._finished: set[str] = set()  # assigned vids that finished: forget when unnamed
        self._gone: OrderedDict[str, str] = OrderedDict()  # forgotten vid -> how it ended
        self._roster: list[tuple[str, float]] | None = None
        self._roster_t: dict[str, float] = {}
        self._cursor = 0  # roster index of the next CAV to assign
        self._skipped: set[str] = set()  # roster vids that vanished before announcing
        self.notes: dict[str, int] = {}  # NOTE_* -> count
        # A restarted coordinator's rebuild (module docstring, "Rebuild"): the roster CAVs
        # known to have finished before the restart, what each rejoined dependent holds of
        # each source, the parts seen of each rejoin, and the rejoins complete.
        self._finished_hint = frozenset(finished)
        self._rebuilding = rebuilding  # nothing is forgotten until end_rebuild()
        self._have: dict[tuple[str, str], int] = {}  # (dependent, source) -> entries it has
        self._parts: dict[str, set[int]] = {}
        self._n_parts: dict[str, int] = {}
        self._complete: set[str] = set()
        self._walk = (-1, 0)  # (roster index, order) of the last assigned CAV the cursor passed
        if roster is not None:
            self._roster = self._check_roster(roster)
            self._roster_t = dict(self._roster)

    # -- forgetting ---------------------------------------------------------------------
    def held(self) -> dict[str, int]:
        """The size of each per-CAV table (tests bound them: live CAVs plus a constant)."""
        return {"cavs": len(self._cavs), "order": len(self._order),
                "finished": len(self._finished), "gone": len(self._gone),
                "dependents": sum(len(c.dependents) for c in self._cavs.values()),
                "history": sum(len(c.history) for c in self._cavs.values())}

    def _collect(self) -> None:
        """Forget every finished CAV that no direction names as its last any more (module
        docstring, "Forgetting"). Called first by each method that changes the book."""
        if not self._finished or self._crossing is not None or self._rebuilding:
            return
        named = set(self._last.values())
        # a rebuild: a set is kept until every rejoining dependent has had what it lacks
        named.update(x for (dep, x) in self._have if dep not in self._complete)
        # a dependent that may still vanish would hand vid on to its own dependents (the
        # inheritance of ``vanished``), who then need vid's history: keep vid until none may
        inheritable = {v for v in self._finished
                       if any(d in self._cavs and d not in self._finished
                              for d in self._cavs[v].dependents)}
        for vid in [v for v in self._finished if v not in named and v not in inheritable]:
            self._finished.discard(vid)
            cav = self._cavs.pop(vid)
            self._order.pop(vid, None)
            if self._have:
                for key in [key for key in self._have if vid in key]:
                    del self._have[key]
            for pred in [*(cav.preds or ()), *cav.extra]:  # a predecessor held no longer relays
                held = self._cavs.get(pred)
                if held is not None and vid in held.dependents:
                    held.dependents.remove(vid)
            self._gone[vid] = "vanished" if cav.vanished else "exited"
            while len(self._gone) > GONE_WINDOW:
                self._gone.popitem(last=False)

    def _finish(self, vid: str) -> None:
        if self._cavs[vid].assign is not None:
            self._finished.add(vid)

    def _forgotten(self, vid: str) -> str | None:
        """How a forgotten CAV ended ("exited", "vanished", "assigned": roster mode, past the
        window), or None if ``vid`` was never forgotten."""
        if vid in self._gone:
            return self._gone[vid]
        if self._roster is not None and vid in self._roster_t and vid not in self._cavs \
                and vid not in self._skipped:
            nxt = self._roster[self._cursor] if self._cursor < len(self._roster) else None
            if nxt is None or (self._roster_t[vid], vid) < (nxt[1], nxt[0]):
                return "assigned"  # the cursor is past it: assigned, then forgotten
        return None

    # -- roster -------------------------------------------------------------------------
    def _check_roster(self, roster: Sequence[tuple[str, float]]) -> list[tuple[str, float]]:
        entries: list[tuple[str, float]] = []
        for item in roster:
            try:
                vid, t = item
            except (TypeError, ValueError):
                raise ConfigError(f"roster entries must be (vid, t) pairs, got {item!r}") from None
            if not isinstance(vid, str) or not vid or any(c in vid for c in "/*$"):
                raise ConfigError(f"bad vehicle id {vid!r} in roster")
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
                raise ConfigError(f"roster time of {vid!r} must be a finite number, got {t!r}")
            entries.append((vid, float(t)))
        seen: set[str] = set()
        for vid, _ in entries:
            if vid in seen:
                raise ConfigError(f"vehicle id {vid!r} appears twice in the roster")
            seen.add(vid)
        entries.sort(key=lambda e: (e[1], e[0]))
        for (a, ta), (b, tb) in zip(entries, entries[1:]):
            if ta == tb:
                self._note(NOTE_EQUAL_TIMES)
                log.warning("roster: %s and %s are admitted at the same t=%.6g s "
                            "(Assumption 2); %s crosses first (tie broken by vid)", a, b, ta, a)
        return entries

    @property
    def roster(self) -> tuple[tuple[str, float], ...] | None:
        """The roster in crossing order, or None in real-time mode."""
        return None if self._roster is None else tuple(self._roster)

    def waiting_for(self) -> tuple[str, ...]:
        """Roster CAVs not announced yet that hold back the next assignment (in order)."""
        if self._roster is None:
            return ()
        out = []
        for vid, _ in self._roster[self._cursor:]:
            if vid in self._cavs:
                break
            if vid not in self._skipped:
                out.append(vid)
                break
        return tuple(out)

    def pending(self) -> tuple[str, ...]:
        """Announced but not assigned yet (waiting for roster predecessors)."""
        return tuple(v for v, c in self._cavs.items() if c.assign is None)

    # -- announcements ------------------------------------------------------------------
    def announce(self, msg: AnnounceMessage) -> AnnounceDecision:
        """Record an admission; return the assignments it releases (maybe none, maybe several)."""
        self._collect()
        vid = msg.vid
        known = self._cavs.get(vid)
        if known is not None:
            return self._repeat(msg, known)
        ended = self._forgotten(vid)
        if ended is not None:
            reason = DROP_NOT_IN_ROSTER if self._roster is not None else DROP_DUPLICATE_ANNOUNCE
            return AnnounceDecision(vid, dropped=reason, detail=f"already {ended} (forgotten)")
        if self._roster is not None:
            if vid not in self._roster_t or vid in self._skipped:
                why = "vanished before announcing" if vid in self._skipped else "not in the roster"
                return AnnounceDecision(vid, dropped=DROP_NOT_IN_ROSTER, detail=why)
            expected = self._roster_t[vid]
            if abs(msg.t - expected) > self._tol:
                return AnnounceDecision(
                    vid, dropped=DROP_ROSTER_TIME,
                    detail=f"announced t={msg.t!r}, roster t={expected!r}")
            self._cavs[vid] = _Cav(msg)
            return AnnounceDecision(vid, assigned=self._release())
        notes = []
        if self._last_t is not None and msg.t <= self._last_t:
            note = NOTE_EQUAL_TIMES if msg.t == self._last_t else NOTE_TIME_INVERSION
            notes.append(note)
            self._note(note)
            log.warning("%s announced t=%.6g s after %s with t=%.6g s (%s); assigned in "
                        "receipt order", vid, msg.t, self._last_vid, self._last_t, note)
        self._cavs[vid] = _Cav(msg)
        return AnnounceDecision(vid, assigned=(self._assign(vid),), notes=tuple(notes))

    def _repeat(self, msg: AnnounceMessage, known: _Cav) -> AnnounceDecision:
        first = known.announce
        if msg.pid != first.pid:
            return AnnounceDecision(
                msg.vid, dropped=DROP_DUPLICATE_ANNOUNCE,
                detail=f"already announced by pid {first.pid}, now pid {msg.pid}")
        if msg != first:
            return AnnounceDecision(msg.vid, dropped=DROP_CONFLICTING_ANNOUNCE,
                                    detail=f"first {first}, now {msg}")
        self._note(NOTE_REANNOUNCE)
        return AnnounceDecision(msg.vid, resend=known.assign, notes=(NOTE_REANNOUNCE,))

    def _release(self) -> tuple[AssignMessage, ...]:
        if self._roster is None:
            return ()
        out = []
        while self._cursor < len(self._roster):
            vid, _ = self._roster[self._cursor]
            if vid in self._skipped:
                self._cursor += 1
                continue
            if vid not in self._cavs:
                if vid in self._gone:  # rebuilt, then forgotten
                    self._cursor += 1
                    continue
                if vid in self._finished_hint:  # finished before a restart, known to nobody
                    index, order = self._walk
                    self._n_assigned = max(self._n_assigned, order + self._cursor - index)
                    self._walk = (self._cursor, self._n_assigned)
                    self._cursor += 1
                    continue
                break
            cav = self._cavs[vid]
            if cav.assign is not None:  # rebuilt from its rejoin or a cache
                if not (vid in self._complete or cav.exited or cav.vanished
                        or vid in self._finished_hint):
                    break  # alive, known only from a cache: wait for its own rejoin
                self._walk = (self._cursor, cav.assign.order)
                self._cursor += 1
                continue
            if self._crossing is None:
                out.append(self._assign(vid))
                self._walk = (self._cursor, self._n_assigned)
            else:
                a = self._cavs[vid].announce
                self._crossing.admit(Arrival(vid, a.direction, a.t, a.v))
            self._cursor += 1
        if self._crossing is not None:
            if self._cursor >= len(self._roster):
                self._crossing.finish()
            out.extend(self._assign_final(v) for v in self._crossing.take_frozen())
        return tuple(out)

    def _assign_final(self, vid: str) -> AssignMessage:
        """A reordering policy's CAV whose order is final: its assignment (its predecessors
        at admission) and its reassignments (later predecessors, from when they hold)."""
        cav = self._cavs[vid]
        crossing = self._crossing
        order = crossing.order_of(vid)  # type: ignore[union-attr]
        sched = crossing.schedule(vid)  # type: ignore[union-attr]
        d = cav.announce.direction
        (h, q, p) = sched[0][1]
        preds = Predecessors(h=h, q=q, p=p)
        assign = AssignMessage(vid=vid, order=order, direction=d, t=cav.announce.t,
                               leader=h, lateral=q, opposite=p)
        self._changes[vid] = tuple(
            ReassignMessage(vid=vid, order=order, direction=d, t=t, leader=hh, lateral=qq,
                            opposite=pp, policy=self.policy.name)
            for t, (hh, qq, pp) in sched[1:])
        return self._record(vid, order, assign, preds)

    def _assign(self, vid: str) -> AssignMessage:
        cav = self._cavs[vid]
        d = cav.announce.direction
        a, b = PERPENDICULAR[d]
        lateral = max((self._last[x] for x in (a, b) if x in self._last),
                      key=lambda v: self._cavs[v].assign.order,  # type: ignore[union-attr]
                      default=None)
        preds = Predecessors(h=self._last.get(d), q=lateral, p=self._last.get(OPPOSITE[d]))
        order = self._n_assigned + 1
        assign = AssignMessage(vid=vid, order=order, direction=d, t=cav.announce.t,
                               leader=preds.h, lateral=preds.q, opposite=preds.p)
        return self._record(vid, order, assign, preds)

    def _record(self, vid: str, order: int, assign: AssignMessage,
                preds: Predecessors) -> AssignMessage:
        """The bookkeeping of an assignment, whichever policy made it: the CAV's order and
        predecessors, it as a dependent of every CAV it needs (``sources``), its lane's last."""
        cav = self._cavs[vid]
        self._n_assigned += 1
        self._order[vid] = order
        cav.assign = assign
        cav.preds = preds
        for x in self.sources(vid):
            self._cavs[x].dependents.append(vid)
            if self._parts or self._rebuilding:  # after a restart: sent I_x as it is now
                self._have[(vid, x)] = len(self._cavs[x].history)
        if self._parts or self._rebuilding:
            self._complete.add(vid)
        self._last[assign.direction] = vid
        self._last_t, self._last_vid = cav.announce.t, vid
        if cav.exited or cav.vanished:  # vanished while it waited for the roster
            self._finish(vid)
        return assign

    # -- queries ------------------------------------------------------------------------
    def is_assigned(self, vid: str) -> bool:
        cav = self._cavs.get(vid)
        return cav is not None and cav.assign is not None

    def assignment(self, vid: str) -> AssignMessage:
        """The AssignMessage of an assigned CAV (KeyError otherwise)."""
        cav = self._cavs.get(vid)
        if cav is None or cav.assign is None:
            raise KeyError(vid)
        return cav.assign

    def predecessors(self, vid: str) -> Predecessors:
        """(h, q, p) of an assigned CAV (KeyError otherwise)."""
        cav = self._cavs.get(vid)
        if cav is None or cav.preds is None:
            raise KeyError(vid)
        return cav.preds

    def ordering_stats(self) -> dict:
        """Reordering policy only: how many arrivals were reordered, and the CPU time of each
        order decision [s]; empty under FIFO."""
        if self._crossing is None:
            return {}
        return {"policy": self.policy.name, "reordered": self._crossing.reordered,
                "decision_cpu_s": list(self._crossing.decision_cpu_s)}

    def changes(self, vid: str) -> tuple[ReassignMessage, ...]:
        """The reassignments of an assigned CAV, in time order (empty under FIFO)."""
        return self._changes.get(vid, ())

    def sources(self, vid: str) -> list[str]:
        """Every CAV whose plans ``vid`` needs: its predecessors at admission (h, q, p), then
        those of its reassignments, each once (KeyError if not assigned)."""
        out = list(self.predecessors(vid))
        for change in self._changes.get(vid, ()):
            for x in (change.leader, change.lateral, change.opposite):
                if x is not None and x not in out:
                    out.append(x)
        return out

    def dependents(self, vid: str) -> list[str]:
        """The CAVs that have ``vid`` as h, q or p, in crossing order (empty if unknown)."""
        cav = self._cavs.get(vid)
        return [] if cav is None else list(cav.dependents)

    def history(self, vid: str) -> list[bytes]:
        """I_vid: the bytes of every accepted plan of ``vid`` in k order (and its vanished
        event last, if it vanished). Empty if unknown."""
        cav = self._cavs.get(vid)
        return [] if cav is None else list(cav.history)

    def crossing_order(self) -> tuple[str, ...]:
        """The assigned CAVs the book still holds, in crossing order (every assigned CAV
        while none has been forgotten)."""
        return tuple(sorted(self._order, key=self._order.__getitem__))

    def exited(self, vid: str) -> bool:
        cav = self._cavs.get(vid)
        return cav is not None and cav.exited

    def is_vanished(self, vid: str) -> bool:
        cav = self._cavs.get(vid)
        return cav is not None and cav.vanished

    def announced_pid(self, vid: str) -> int | None:
        """The pid ``vid`` announced itself with (None if not held)."""
        cav = self._cavs.get(vid)
        return None if cav is None else cav.announce.pid

    def last_sim_time(self, vid: str) -> float | None:
        """Sim time of the last message known from ``vid`` (plan, else announcement)."""
        cav = self._cavs.get(vid)
        if cav is None:
            return None
        return cav.last_t if cav.last_t is not None else cav.announce.t

    # -- plans --------------------------------------------------------------------------
    def record_plan(self, plan: PlanMessage, payload: bytes) -> RelayDecision:
        """Check a plan against its sender's assignment and step count; keep it in I_vid.

        ``payload`` is the plan's bytes as received: they are stored and relayed unchanged.
        """
        self._collect()
        vid, k = plan.vid, plan.k
        cav = self._cavs.get(vid)
        if cav is None and vid in self._gone:
            reason = DROP_AFTER_VANISHED if self._gone[vid] == "vanished" else DROP_AFTER_EXIT
            return RelayDecision(vid, k, dropped=reason, detail="its CAV was forgotten")
        if cav is None or cav.assign is None:
            return RelayDecision(vid, k, dropped=DROP_UNASSIGNED,
                                 detail="announced, waiting for roster predecessors"
                                 if cav is not None else "never announced")
        if plan.pid != cav.announce.pid:
            return RelayDecision(vid, k, dropped=DROP_WRONG_PID,
                                 detail=f"announced by pid {cav.announce.pid}, plan from "
                                        f"pid {plan.pid}")
        if plan.order != cav.assign.order or plan.direction != cav.assign.direction:
            return RelayDecision(
                vid, k, dropped=DROP_IDENTITY,
                detail=f"assigned ({cav.assign.order}, {cav.assign.direction}), plan says "
                       f"({plan.order}, {plan.direction})")
        if cav.vanished:
            return RelayDecision(vid, k, dropped=DROP_AFTER_VANISHED)
        if cav.exited:
            return RelayDecision(vid, k, dropped=DROP_AFTER_EXIT)
        notes: tuple[str, ...] = ()
        if cav.last_k is not None:
            if k == cav.last_k:
                return RelayDecision(vid, k, dropped=DROP_DUPLICATE_K, detail=f"k={k} again")
            if k < cav.last_k:
                return RelayDecision(vid, k, dropped=DROP_OUT_OF_ORDER_K,
                                     detail=f"k={k} after k={cav.last_k}")
            if k > cav.last_k + 1:
                # Kept: dropping it would drop every later plan of this sender too.
                notes = (NOTE_K_GAP,)
        elif k < 0:
            return RelayDecision(vid, k, dropped=DROP_OUT_OF_ORDER_K, detail=f"k={k} < 0")
        reason, detail = check_plan(plan, cav.last_plan, vtype=cav.announce.vtype,
                                    limits=self._limits)
        if reason is not None:
            return RelayDecision(vid, k, dropped=reason, detail=detail)
        for note in notes:
            self._note(note)
        cav.history.append(bytes(payload))
        cav.last_k, cav.last_t, cav.last_plan = k, plan.t, plan
        cav.n_plans += 1
        left = plan.status == STATUS_EXIT
        if left:
            self.mark_exit(vid)
        return RelayDecision(vid, k, targets=self._relay_targets(vid, cav), left=left,
                             notes=notes)

    def _relay_targets(self, vid: str, cav: _Cav) -> tuple[str, ...]:
        """The dependents a new entry of I_vid goes to now: all of them, except a rejoined
        dependent that still lacks earlier entries (it gets them in order, as a tail)."""
        if not self._have:
            return tuple(cav.dependents)
        n = len(cav.history)
        out = []
        for dep in cav.dependents:
            held = self._have.get((dep, vid))
            if held is not None:
                if dep not in self._complete or held != n - 1:
                    continue
                self._have[(dep, vid)] = n
            out.append(dep)
        return tuple(out)

    def mark_exit(self, vid: str) -> bool:
        """Record that ``vid`` left (past L+S). True if this is news."""
        cav = self._cavs.get(vid)
        if cav is None or cav.exited or cav.vanished:
            return False
        cav.exited = True
        self._finish(vid)
        return True

    # -- vanishing ----------------------------------------------------------------------
    def vanished(self, vid: str) -> VanishDecision | None:
        """``vid``'s liveliness token went away. None if that is no news: unknown CAV, already
        exited or already vanished. A roster CAV that vanishes before announcing is taken off
        the roster (so later ones are not held back) and returns None too: see
        :meth:`vanished_unannounced`."""
        self._collect()
        cav = self._cavs.get(vid)
        if cav is None or cav.exited or cav.vanished:
            return None
        cav.vanished = True
        self._finish(vid)
        t = cav.last_t if cav.last_t is not None else cav.announce.t
        detail = {"k": cav.last_k, "plans": cav.n_plans, "announced": True,
                  "assigned": cav.assign is not None,
                  "order": cav.assign.order if cav.assign is not None else None,
                  "direction": cav.announce.direction}
        # The exchange rule's chain must not break where vid was: each dependent inherits
        # vid's own predecessors (their role for it by direction), so it still learns of
        # every CAV before vid that it could meet (issue 11).
        inherited: list[tuple[str, str]] = []
        inherit: dict[str, list[list[str]]] = {}
        for dep in cav.dependents:
            d_dir = self._cavs[dep].announce.direction
            for pred in (cav.preds or ()):
                if pred == dep or pred not in self._cavs:
                    continue
                p_dir = self._cavs[pred].announce.direction
                role = ("leader" if p_dir == d_dir else
                        "opposite" if p_dir == OPPOSITE[d_dir] else "lateral")
                inherit.setdefault(dep, []).append([role, pred])
                if dep not in self._cavs[pred].dependents:
                    self._cavs[pred].dependents.append(dep)
                    inherited.append((dep, pred))
        if inherit:
            detail["inherit"] = inherit
        event = EventMessage(event=EventName.VANISHED, vid=vid, t=t, source=SOURCE, detail=detail)
        payload = event.encode()
        # Appended to I_vid so that a dependent assigned later still learns it.
        cav.history.append(payload)
        return VanishDecision(vid, event, payload, tuple(cav.dependents), tuple(inherited))

    def vanished_unannounced(self, vid: str) -> tuple[AssignMessage, ...] | None:
        """A roster CAV went away before announcing: skip it and return the assignments that
        this releases. None if ``vid`` is not such a CAV."""
        self._collect()
        if self._roster is None or vid not in self._roster_t or vid in self._cavs \
                or vid in self._skipped or self._forgotten(vid) is not None:
            return None
        self._skipped.add(vid)
        return self._release()

    # -- rebuild (a restarted coordinator) ------------------------------------------------
    def rejoin(self, msg: RejoinMessage) -> RejoinDecision:
        """Take one part of a CAV's rejoin into the books (module docstring, "Rebuild").

        Part 0 restores the CAV itself (its announcement, assignment and own plans); every
        part restores or extends the information set of its ``source`` and records what the
        CAV holds of it. Once every part is in, the CAV is sent, as relays, what it lacks of
        each source's set, and from then on is relayed as any dependent.
        """
        self._collect()
        vid = msg.vid
        if vid in self._gone:
            return RejoinDecision(vid, dropped=DROP_AFTER_EXIT, detail="already forgotten")
        if msg.order is None:  # announced, not assigned: its announcement again
            self._parts[vid], self._n_parts[vid] = {0}, 1
            self._complete.add(vid)
            if vid in self._cavs:
                return RejoinDecision(vid, complete=True)
            d = self.announce(AnnounceMessage(vid, msg.vtype, msg.direction, msg.t, msg.v,
                                              msg.pid))
            return RejoinDecision(vid, assigned=d.assigned, complete=True, dropped=d.dropped,
                                  detail=d.detail)
        restored: list[str] = []
        # what the books held of each set before: a live book (no rebuild) has relayed that
        # much to every dependent, and relays what the rejoin adds as record_plan would
        known = {x: len(self._cavs[x].history) for x in (vid, msg.source)
                 if x is not None and x in self._cavs}
        if msg.part in self._parts.get(vid, ()):  # again (a publisher's cache): the newer wins
            if msg.part == 0:
                self._absorb(self._cavs[vid], vid, msg.plans)
                restored.append(vid)
            else:
                held = self._have.get((vid, msg.source), 0)
                if self._rejoin_source(msg):
                    restored.append(msg.source)
                self._have[(vid, msg.source)] = max(held, self._have[(vid, msg.source)])
        elif msg.part == 0:
            self._rejoin_self(msg)
            restored.append(vid)
        elif self._rejoin_source(msg):
            restored.append(msg.source)
        self._parts.setdefault(vid, set()).add(msg.part)
        self._n_parts[vid] = max(msg.parts, self._n_parts.get(vid, 0))
        relays: list[tuple[str, bytes]] = []
        complete = len(self._parts[vid]) >= msg.parts and 0 in self._parts[vid]
        if complete:
            self._complete.add(vid)
        self._link()
        for x in restored:
            relays.extend(self._tails(x))
            if not self._rebuilding:
                relays.extend(self._live_tails(x, known.get(x, 0)))
        if complete:
            for x in self._sources_of(vid):
                relays.extend(self._tails(x, only=vid))
        assigned = self._release() if self._roster is not None else ()
        return RejoinDecision(vid, relays=tuple(relays), assigned=assigned,
                              restored=tuple(restored), complete=complete)

    def end_rebuild(self) -> None:
        """Every live CAV has rejoined (or the wait for them is over): forget again what no
        future CAV can need. Until then a finished CAV is kept, as a dependent that has not
        rejoined yet may lack part of its plans."""
        self._rebuilding = False

    def rejoined(self, vid: str) -> bool:
        """Whether ``vid``'s rejoin is complete."""
        return vid in self._complete

    def _rejoin_self(self, msg: RejoinMessage) -> None:
        vid = msg.vid
        announce = AnnounceMessage(vid, msg.vtype, msg.direction, msg.t, msg.v, msg.pid)
        cav = self._cavs.get(vid)
        if cav is None:
            cav = self._cavs[vid] = _Cav(announce)
        cav.announce = announce  # the real one, where a cache had only made one up
        cav.assign = AssignMessage(vid=vid, order=msg.order, direction=msg.direction, t=msg.t,
                                   leader=msg.leader, lateral=msg.lateral,
                                   opposite=msg.opposite)
        cav.preds = Predecessors(msg.leader, msg.lateral, msg.opposite)
        cav.extra = [v for _, v in msg.inherited if v not in cav.preds]
        self._absorb(cav, vid, msg.plans)
        self._restore_order(vid, msg.order, msg.direction)
        for x in self._sources_of(vid):  # what it holds is told by its later parts
            self._have.setdefault((vid, x), 0)

    def _rejoin_source(self, msg: RejoinMessage) -> bool:
        """One cached information set; True if it restored or extended that CAV."""
        x = msg.source
        self._have[(msg.vid, x)] = len(msg.plans) + (1 if msg.vanished else 0)
        if x in self._gone:
            return False
        cav = self._cavs.get(x)
        if cav is None:
            first = self._first_plan(msg.plans)
            if first is None:
                return False
            cav = self._cavs[x] = _Cav(
                AnnounceMessage(x, first.vtype, first.direction, first.t, first.v, first.pid),
                assign=AssignMessage(vid=x, order=first.order, direction=first.direction,
                                     t=first.t, leader=None, lateral=None, opposite=None),
                preds=Predecessors(None, None, None))
            self._restore_order(x, first.order, first.direction)
        grew = self._absorb(cav, x, msg.plans)
        if msg.vanished and not cav.vanished and not cav.exited:
            cav.vanished = True
            self._finish(x)
            cav.history.append(EventMessage(
                event=EventName.VANISHED, vid=x, t=cav.last_t if cav.last_t is not None
                else cav.announce.t, source=SOURCE,
                detail={"k": cav.last_k, "plans": cav.n_plans, "announced": True,
                        "assigned": True, "order": cav.assign.order,
                        "direction": cav.announce.direction, "rebuilt": True}).encode())
            grew = True
        return grew

    @staticmethod
    def _first_plan(payloads) -> PlanMessage | None:
        try:
            return PlanMessage.decode(payloads[0]) if payloads else None
        except MessageError:
            return None

    def _absorb(self, cav: _Cav, vid: str, payloads) -> bool:
        """Take the longer of the known and the given history of ``vid`` (both prefixes of
        the same plans); True if it grew."""
        if len(payloads) <= cav.n_plans:
            return False
        plans = []
        for i, payload in enumerate(payloads):
            try:
                plan = PlanMessage.decode(payload)
            except MessageError:
                break
            if plan.vid != vid or plan.k != i:
                break
            plans.append((payload, plan))
        if len(plans) <= cav.n_plans:
            return False
        cav.history = [bytes(p) for p, _ in plans]
        last = plans[-1][1]
        cav.last_k, cav.last_t, cav.last_plan, cav.n_plans = last.k, last.t, last, len(plans)
        if last.status == STATUS_EXIT and not cav.exited:
            cav.exited = True
            self._finish(vid)
        return True

    def _restore_order(self, vid: str, order: int, direction: str) -> None:
        self._order[vid] = order
        self._n_assigned = max(self._n_assigned, order)
        last = self._last.get(direction)
        if last is None or self._order.get(last, -1) < order:
            self._last[direction] = vid
        if self._last_vid is None or self._order.get(self._last_vid, -1) < order:
            self._last_t, self._last_vid = self._cavs[vid].announce.t, vid

    def _sources_of(self, vid: str) -> list[str]:
        cav = self._cavs.get(vid)
        if cav is None or cav.preds is None:
            return []
        return [*cav.preds, *cav.extra]

    def _link(self) -> None:
        """Every rejoined CAV is a dependent of each of its sources the book holds."""
        for vid in self._parts:
            for x in self._sources_of(vid):
                src = self._cavs.get(x)
                if src is not None and vid not in src.dependents:
                    src.dependents.append(vid)
                    src.dependents.sort(key=lambda v: self._order.get(v, 0))

    def _tails(self, x: str, only: str | None = None) -> list[tuple[str, bytes]]:
        """What each complete rejoined dependent of ``x`` lacks of I_x, in order."""
        cav = self._cavs.get(x)
        if cav is None:
            return []
        out = []
        for dep in cav.dependents:
            if (only is not None and dep != only) or dep not in self._complete:
                continue
            held = self._have.get((dep, x))
            if held is not None and held < len(cav.history):
                out.extend((dep, p) for p in cav.history[held:])
                self._have[(dep, x)] = len(cav.history)
        return out

    def _live_tails(self, x: str, start: int) -> list[tuple[str, bytes]]:
        """A live book's answer to a rejoin that grew I_x (a CAV that lost the coordinator
        through a router outage, while the coordinator kept its books): what was added from
        ``start`` on goes to every dependent of ``x`` that has not rejoined, as record_plan
        would have relayed it (their copies recovered later are then duplicates)."""
        cav = self._cavs.get(x)
        if cav is None:
            return []
        return [(dep, p) for dep in cav.dependents if dep not in self._complete
                for p in cav.history[start:]]

    # -- misc ---------------------------------------------------------------------------
    def _note(self, note: str) -> None:
        self.notes[note] = self.notes.get(note, 0) + 1

    def __contains__(self, vid: object) -> bool:
        return vid in self._cavs

