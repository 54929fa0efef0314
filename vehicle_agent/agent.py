"""The vehicle agent: one CAV's local MPC on the bus.

:class:`AgentCore` is the logic, written against the :class:`~signalfree.common.bus.Bus` seam so
it runs the same over Zenoh in its own process (:func:`main`) or over an in-memory bus in one
process (``signalfree.launch.inprocess``). Its life:

1. ``start()``: subscribe to its assign and relay keys, declare its liveliness token, announce
   itself (admission time and speed) to the coordinator.
2. The coordinator's AssignMessage gives its crossing order and its predecessors h, q, p; the
   plans of those arrive relayed, history first. Under a reordering crossing-order policy,
   ReassignMessages (all of them before the AssignMessage) name the predecessors that hold
   from a later sim time on: each step uses those in force at its own t (``predecessors_at``).
3. Before step 0, the entry rule (``neighbours.entry_hold``) decides when it enters, from its
   lane leader's plans: it may hold the entry past ``admit_s`` (an ``entry_delayed`` event).
4. Each step k: when ``ready()`` — in deterministic mode, once every predecessor's plan current
   at t_i(k) is known; in real-time mode, always — ``advance()`` builds the time bounds, solves
   the MPC, publishes the plan of step k (state at k, predictions from k), and applies the first
   input to the plant. At k = (L+S)/Δs it publishes its exit state (status ``exit``) and is done.

Messages that do not decode, carry another schema, or come from an unexpected sender are
dropped with a logged warning and counted in ``dropped``.

Use (in-process)::

    core = AgentCore(bus, keys, AgentSpec("v01", "shev", "N", admit_s=0.0, v0_mps=8.0), params)
    core.start()
    while not core.done:
        if core.ready():
            core.advance()
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
from collections import Counter
from dataclasses import dataclass, field

from signalfree.common.bus import Bus
from signalfree.common.channel import ChannelBus, ChannelParams, subscribe_timed
from signalfree.common.drop_tally import DEFAULT_INTERVAL_S, DropTally
from signalfree.common.errors import MessageError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import (
    STATUS_EXIT,
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
    ReassignMessage,
    decode_message,
)
from signalfree.common.params import Params
from signalfree.common.scenario import ENTRY_RULE_PLAN
from signalfree.common.vocabulary import DropReason, EventName
from signalfree.vehicle_agent.config import AgentConfig, AgentSpec
from signalfree.vehicle_agent.controller import VehicleController
from signalfree.vehicle_agent.mpc import LocalMpc
from signalfree.vehicle_agent.neighbours import (
    PredecessorTrack,
    build_bounds,
    entry_hold,
    entry_hold_plan,
)

log = logging.getLogger(__name__)


@dataclass
class AgentStats:
    dropped: Counter = field(default_factory=Counter)  # messages dropped, by reason


class AgentCore:
    def __init__(self, bus: Bus, keys: RunKeys, spec: AgentSpec, params: Params, *,
                 realtime: bool = False, mpc: LocalMpc | None = None,
                 pid: int | None = None, hold_s: float = 10.0,
                 drop_interval_s: float = DEFAULT_INTERVAL_S) -> None:
        self.bus = bus
        self.keys = keys
        self.spec = spec
        self.p = params
        self.realtime = realtime
        self.pid = os.getpid() if pid is None else pid
        self.hold_s = hold_s
        self.ctl = VehicleController(spec.vtype, params, t0_s=spec.admit_s, v0_mps=spec.v0_mps,
                                     mpc=mpc)
        self.stats = AgentStats()
        self.assign: AssignMessage | None = None
        # a reordering policy's reassignments, in time order; each holds from its ``t`` on
        self.changes: list[ReassignMessage] = []
        self.tracks: dict[str, PredecessorTrack] = {}
        self.done = False
        self.changed = threading.Condition()  # notified on every message that may unblock
        self._handles: list = []
        self._token = None
        self._early: list = []  # relayed messages that arrived before the assignment
        self.entered = False  # the entry hold has been decided
        self.hold_s_applied = 0.0
        self._tally = DropTally(drop_interval_s)
        self.stale: tuple[str, ...] = ()  # predecessors on their braking envelope (safe_state)
        # predecessors inherited from a vanished one (its h, q, p): vid -> role for this CAV
        self.inherited: dict[str, str] = {}
        self.safe_state_steps = 0  # steps planned with at least one stale predecessor

    # -- bus --------------------------------------------------------------------------------
    def start(self) -> None:
        """Connect, then announce: the whole start when the coordinator is known to be up."""
        self.connect()
        self.announce()

    def connect(self) -> None:
        """Subscribe to its assign and relay keys, then declare its liveliness token (its
        readiness: whoever sees the token knows the subscriptions are in place)."""
        vid = self.spec.vid
        self._handles.append(self.bus.subscribe(self.keys.assign(vid), self._on_assign,
                                                self._on_oversized))
        self._handles.append(subscribe_timed(self.bus, self.keys.relay(vid), self._on_relay,
                                             self._on_oversized))
        self._token = self.bus.liveliness_token(self.keys.alive(self.spec.vid))

    def announce(self) -> None:
        """Tell the coordinator this CAV is admitted (call once the coordinator is ready)."""
        s = self.spec
        self.bus.publish(self.keys.announce(s.vid), AnnounceMessage(
            s.vid, s.vtype, s.direction, s.admit_s, s.v0_mps, self.pid).encode())

    def stop(self) -> None:
        for h in self._handles:
            h.undeclare()
        self._handles.clear()
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def _drop(self, reason: str, detail: str) -> None:
        """Count, warn, and publish ``dropped`` events, so the run's log and summary show it:
        at most one per reason per interval, with its count (``common/drop_tally.py``)."""
        with self.changed:  # handlers run on several threads; the lock is re-entrant
            self.stats.dropped[reason] += 1
            if self.stats.dropped[reason] <= 3:  # a flood is counted, not logged line by line
                log.warning("%s: dropped a message (%s): %s", self.spec.vid, reason, detail)
            self._drop_events(self._tally.add(reason, {"detail": detail[:200]}))

    def _drop_events(self, due) -> None:
        for _, detail in due:
            self.bus.publish(self.keys.agent_event(self.spec.vid), EventMessage(
                EventName.DROPPED, self.spec.vid, self.ctl.state.t_s, self.spec.vid,
                detail).encode())

    def _on_oversized(self, key: str, size: int) -> None:
        self._drop(DropReason.OVERSIZED, f"{size} bytes on {self.keys.strip(key)}")

    def _on_assign(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_message(payload)
        except MessageError as exc:
            return self._drop(DropReason.UNDECODABLE, str(exc))
        if not isinstance(msg, (AssignMessage, ReassignMessage)):
            return self._drop(DropReason.UNDECODABLE, f"a {type(msg).__name__} on the assign key")
        if msg.vid != self.spec.vid:
            return self._drop(DropReason.WRONG_VID, f"assign for {msg.vid}")
        with self.changed:
            if isinstance(msg, ReassignMessage):
                # roster mode: every reassignment comes before the assignment; one after it
                # would change a schedule already in use
                if self.assign is not None:
                    return self._drop(DropReason.OUT_OF_ORDER,
                                      f"reassignment at t={msg.t} after the assignment")
                if msg not in self.changes:
                    self.changes.append(msg)
                    self.changes.sort(key=lambda c: c.t)
                return
            if self.assign is None:
                self.assign = msg
                for m in [msg, *self.changes]:
                    for vid in (m.leader, m.lateral, m.opposite):
                        if vid is not None and vid not in self.tracks:
                            self.tracks[vid] = PredecessorTrack(vid, self.p,
                                                                hold_s=self.hold_s)
                # relays and the assignment arrive on two subscriptions, whose callbacks Zenoh
                # may run in either order: what came first was kept for now
                early, self._early = self._early, []
                for relayed in early:
                    self._accept(relayed)
            self.changed.notify_all()

    def _on_relay(self, key: str, payload: bytes, delay_s: float | None = 0.0) -> None:
        """A relayed message; ``delay_s`` is its fate on the channel (``common/channel.py``):
        it reaches this CAV ``delay_s`` after the sender's sim time, None: lost."""
        try:
            msg = decode_message(payload)
        except MessageError as exc:
            return self._drop(DropReason.UNDECODABLE, str(exc))
        with self.changed:
            if self.assign is None and isinstance(msg, (PlanMessage, EventMessage)):
                self._early.append((msg, delay_s))
                return
            self._accept((msg, delay_s))
            self.changed.notify_all()

    def _arrival_s(self, msg: PlanMessage, delay_s: float | None) -> float | None:
        """When ``msg`` is known here [s sim]: None on a perfect link; in real time, on
        receipt (-inf); in sim time, t + delay (inf: lost)."""
        if delay_s == 0.0:
            return None
        if self.realtime:
            return -math.inf
        return math.inf if delay_s is None else msg.t + delay_s

    def _accept(self, item) -> None:
        """Take one relayed message into the predecessor tracks (caller holds the lock)."""
        msg, delay_s = item
        if isinstance(msg, PlanMessage):
            track = self.tracks.get(msg.vid)
            if track is None:
                return self._drop(DropReason.UNEXPECTED_SENDER, f"plan from {msg.vid}")
            arrival = self._arrival_s(msg, delay_s)
            if not track.add(msg, arrival):
                if self.realtime and arrival is None and track.add(msg, -math.inf):
                    return None  # the plans between were lost on the way
                return self._drop(DropReason.OUT_OF_ORDER, f"{msg.vid} k={msg.k}")
        elif isinstance(msg, EventMessage) and msg.event == EventName.VANISHED:
            track = self.tracks.get(msg.vid)
            if track is not None:
                track.mark_vanished()
                # the exchange rule's chain goes on through its own predecessors
                for role, pred in msg.detail.get("inherit", {}).get(self.spec.vid, []):
                    if pred not in self.tracks and role in ("leader", "lateral", "opposite"):
                        self.tracks[pred] = PredecessorTrack(pred, self.p, hold_s=self.hold_s)
                        self.inherited[pred] = role
                log.warning("%s: predecessor %s vanished; treating it as stopped at its "
                            "last position for %.1f s", self.spec.vid, msg.vid, self.hold_s)
                self.bus.publish(self.keys.agent_event(self.spec.vid), EventMessage(
                    EventName.PREDECESSOR_VANISHED, self.spec.vid, self.ctl.state.t_s,
                    self.spec.vid, {"predecessor": msg.vid, "hold_s": self.hold_s}).encode())
        else:
            return self._drop(DropReason.UNEXPECTED_KIND, type(msg).__name__)

    # -- stepping ---------------------------------------------------------------------------
    def _settle_entry(self) -> bool:
        """Decide the entry once the lane leader's plans that decide it are known (the entry
        rule, ``neighbours.entry_hold``); publish an ``entry_delayed`` event if it holds."""
        if self.entered:
            return True
        a = self.assign
        leader = self._track(a.leader)
        if leader is not None:  # the plans that have reached it (itself on a perfect link)
            leader = leader.known_at(_LAST_FINITE_S)
        if self.spec.entry_rule == ENTRY_RULE_PLAN:  # the MPC's own margin μ, no other
            t_entry = entry_hold_plan(leader, self.spec.admit_s, self.spec.v0_mps, self.p)
        else:
            t_entry = entry_hold(leader, self.spec.admit_s, self.spec.v0_mps, self.p,
                                 margin_s=self.spec.entry_margin_s)
        if t_entry is None:
            if not self.realtime:
                return False
            # real time: the leader's plans that decide it are not here yet and the clock does
            # not wait. Enter on schedule, and say so in the log.
            t_entry = self.spec.admit_s
            log.warning("%s: entry not checked against %s (its plans are not known yet)",
                        self.spec.vid, a.leader)
            self.bus.publish(self.keys.agent_event(self.spec.vid), EventMessage(
                EventName.ENTRY_UNCHECKED, self.spec.vid, t_entry, self.spec.vid,
                {"leader": a.leader}).encode())
        self.entered = True
        self.hold_s_applied = t_entry - self.spec.admit_s
        if self.hold_s_applied > 0:
            self.ctl.hold_entry(t_entry)
            log.info("%s: entry held %.3f s behind %s", self.spec.vid, self.hold_s_applied,
                     a.leader)
            self.bus.publish(self.keys.agent_event(self.spec.vid), EventMessage(
                EventName.ENTRY_DELAYED, self.spec.vid, t_entry, self.spec.vid,
                {"scheduled_s": self.spec.admit_s, "hold_s": self.hold_s_applied,
                 "leader": a.leader}).encode())
        return True

    def ready(self) -> bool:
        """Whether ``advance`` may run now (deterministic: every needed plan is known)."""
        with self.changed:
            if self.done or self.assign is None:
                return False
            if not self._settle_entry():
                return False
            if self.realtime:
                return True
            t = self.ctl.state.t_s
            return all(self.tracks[v].ready_for(t)
                       for v in (*self.predecessors_at(t), *self.inherited) if v)

    def predecessors_at(self, t_s: float) -> tuple[str | None, str | None, str | None]:
        """(h, q, p) in force at sim time ``t_s``: the assignment's, or the latest
        reassignment's with ``t`` ≤ ``t_s``."""
        m = self.assign
        for change in self.changes:
            if change.t <= t_s:
                m = change
        return (m.leader, m.lateral, m.opposite)

    def _track(self, vid: str | None) -> PredecessorTrack | None:
        return self.tracks.get(vid) if vid else None

    def advance(self) -> PlanMessage:
        """Run step k: solve, publish the plan of k, apply; or publish the exit at L+S."""
        a = self.assign
        state = self.ctl.state
        mass = self.p.body.mass_kg
        common = dict(vid=self.spec.vid, order=a.order, direction=a.direction,
                      vtype=self.spec.vtype, k=state.k, t=state.t_s,
                      v=state.speed_mps(mass), fuel_g=state.fuel_g, elec_J=state.elec_j,
                      soc=state.soc, pid=self.pid)
        if self.ctl.done:
            with self.changed:
                self._drop_events(self._tally.flush())  # before the exit ends the log
            msg = PlanMessage(**common, pred_t=(), pred_E=(), solve_ms=0.0, status=STATUS_EXIT,
                              used=())
            self.bus.publish(self.keys.plan(self.spec.vid), msg.encode())
            self.done = True
            return msg
        with self.changed:
            h, q, o = self.predecessors_at(state.t_s)
            prov = build_bounds(state, self.p, leader=self._track(h), lateral=self._track(q),
                                opposite=self._track(o), latest=self.realtime,
                                inherited=[(role, self.tracks[vid])
                                           for vid, role in self.inherited.items()])
        self._note_safe_state(prov.stale, state.t_s)
        step = self.ctl.step(prov.bounds)
        r = step.result
        msg = PlanMessage(**common, pred_t=tuple(map(float, r.pred_t_s)),
                          pred_E=tuple(map(float, r.pred_energy_j)), solve_ms=r.solve_ms,
                          status=r.status, used=prov.used, relax_gap=r.relax_gap,
                          slack_s=r.slack_s)
        self.bus.publish(self.keys.plan(self.spec.vid), msg.encode())
        return msg


    def _note_safe_state(self, stale: tuple[str, ...], t_s: float) -> None:
        """Log and publish the changes of the safe state (``safe_state``): entered, recovered."""
        if stale:
            self.safe_state_steps += 1
        if stale == self.stale:
            return
        was, self.stale = self.stale, stale
        event = EventName.SAFE_STATE if stale else EventName.RECOVERED
        log.warning("%s: %s at t=%.3f s (stale predecessors: %s)", self.spec.vid, event, t_s,
                    ", ".join(stale) or "none")
        self.bus.publish(self.keys.agent_event(self.spec.vid), EventMessage(
            event, self.spec.vid, t_s, self.spec.vid,
            {"stale": list(stale), "was": list(was)}).encode())


_LAST_FINITE_S = sys.float_info.max  # "known by now": every plan that was not lost


# -- the process --------------------------------------------------------------------------
def main(config: AgentConfig) -> int:
    """Run one CAV until it has left the merging zone. 0: exited at L+S; 3: gave up waiting."""
    import time

    from signalfree.common.zenoh_bus import NODE_CONNECT_RETRY_S, ZenohBus, recovery_for
    from signalfree.common.zenoh_config import client_config
    from signalfree.vehicle_agent.prewarm import take_mpc

    params = Params.from_dict(config.params)
    spec = config.spec
    keys = RunKeys(config.run_id)
    mpc = take_mpc(spec.vtype, params)
    road = params.road
    with ZenohBus.open(client_config(config.endpoint, allow_remote=config.allow_remote,
                                     security=config.security),
                       recovery_for(road.v_max_mps, road.ds_m, road.exit_step + 1),
                       connect_retry_s=NODE_CONNECT_RETRY_S) as zbus:
        realtime = config.realtime is not None
        bus = channel_for(zbus, keys, spec.vid, config.network, realtime=config.realtime)
        core = AgentCore(bus, keys, spec, params, realtime=realtime, mpc=mpc)

        def wall_of(t_sim: float) -> float:
            return config.wall_epoch_s + t_sim / config.realtime

        core.connect()  # ready: the launcher sees the token
        coordinator_up = threading.Event()
        watch = bus.watch_liveliness(keys.coordinator_alive(), lambda _: coordinator_up.set(),
                                     lambda _: None)
        if not coordinator_up.wait(config.wait_timeout_s):
            log.error("%s: no coordinator within %.0f s", spec.vid, config.wait_timeout_s)
            core.stop()
            return 3
        watch.undeclare()
        if realtime:  # appear on the road at the admission time, in real time
            time.sleep(max(0.0, wall_of(spec.admit_s) - time.time()))
        core.announce()
        crash_at_s = config.crash_at_s
        if crash_at_s is not None and crash_at_s < spec.admit_s:
            log.warning("%s: fault at %.3f s skipped: it is admitted at %.3f s", spec.vid,
                        crash_at_s, spec.admit_s)
            crash_at_s = None
        try:
            while not core.done:
                with core.changed:
                    ok = core.changed.wait_for(core.ready, timeout=config.wait_timeout_s)
                if not ok:
                    log.error("%s: no progress for %.0f s at k=%d (waiting for %s); giving up",
                              spec.vid, config.wait_timeout_s, core.ctl.state.k,
                              sorted(core.tracks) or "its assignment")
                    return 3
                if realtime:
                    time.sleep(max(0.0, wall_of(core.ctl.state.t_s) - time.time()))
                plan = core.advance()
                if plan.k == config.crash_at_k:
                    _crash(spec.vid, plan.k)
                if crash_at_s is not None and plan.t >= crash_at_s:
                    if core.done:
                        log.warning("%s: fault at %.3f s skipped: it has exited", spec.vid,
                                    crash_at_s)
                    else:
                        _crash(spec.vid, plan.k)
            # the exit plan is out: keep the token a little (AgentConfig.exit_linger_s), so
            # that a coordinator lagging behind its plans sees the exit before the token goes
            stop_linger = threading.Event()
            stop_linger.wait(config.exit_linger_s)
        finally:
            core.stop()
            bus.close()
    return 0


def channel_for(bus: Bus, keys: RunKeys, vid: str, network: dict | ChannelParams | None, *,
                realtime: float | None = None) -> Bus:
    """The bus CAV ``vid`` receives through: ``bus`` itself on a perfect channel, else a
    :class:`~signalfree.common.channel.ChannelBus` on its relayed plans (sim time when
    ``realtime`` is None, else wall time at that speed-up). Close it (a no-op on ``bus``)."""
    params = (network if isinstance(network, ChannelParams)
              else ChannelParams.from_dict(network or {}))
    if params.perfect:
        return _Unclosed(bus)
    relay = keys.relay(vid)
    return ChannelBus(bus, params, receiver=vid, mode="sim" if realtime is None else "wall",
                      applies=lambda key: key == relay, speedup=realtime or 1.0)


class _Unclosed:
    """``bus`` whose close() leaves it open (its owner closes it)."""

    def __init__(self, bus: Bus) -> None:
        self._bus = bus

    def __getattr__(self, name: str):
        return getattr(self._bus, name)

    def close(self) -> None:
        return None


def _crash(vid: str, k: int) -> None:
    """Fault injection: die as a ``kill -9`` would, with no clean-up of any kind."""
    import signal

    log.warning("%s: fault injected after its plan of k=%d: SIGKILL to itself", vid, k)
    os.kill(os.getpid(), signal.SIGKILL)
