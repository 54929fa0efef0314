"""``signalfree replay``: put a recorded run back on the bus, or re-verify it (``--check``).

**Replay** re-publishes every recorded message onto Zenoh, byte for byte, in log-time order and
with its original timing (the differences of ``log_time``: sim time for a ``sim``-mode log)
divided by ``--rate``, under a NEW run id, so a replay never collides with a live run: a
message recorded on ``sf/<old>/cav/v03/plan`` is published on ``sf/<new>/cav/v03/plan``.
``--topics`` keeps only the messages whose key, without the run prefix, matches one of the
key expressions (``cav/*/plan``). With ``--endpoint`` it connects to a running router; with
``--router`` (the default when no endpoint is given) it opens its own router on a free
loopback port and prints that endpoint first, so a viewer can connect to it. Messages
published before a viewer has connected are not delivered to it (Zenoh keeps no history):
use ``--loop`` to see them again. Ctrl-C (SIGINT) or SIGTERM stops it cleanly, exit 0::

    signalfree replay run.mcap                            # own router, real time
    signalfree replay run.mcap --rate 10 --topics 'cav/*/plan' --loop
    signalfree replay run.mcap --endpoint tcp/127.0.0.1:7447 --run-id view1 --rate 0

``--rate 0`` (or ``--as-fast-as-possible``) publishes without waiting.

**Check** re-runs every agent's MPC on the inputs the log recorded for it and reports each
step whose result differs from the recorded one by more than the tolerances, so a log is
evidence that can be re-verified from itself (its ``scenario`` and ``params`` records give the
parameters)::

    signalfree replay run.mcap --check                    # exit 0: every step re-verified
    signalfree replay run.mcap --check --vehicles v01,v03 --json

For agent i and each recorded plan k (``cav/<i>/plan``) it rebuilds what ``AgentCore.advance``
had (``vehicle_agent/agent.py``):

- the measured state at k from plan k itself: t, soc, fuel_g, elec_J, and E = ``pred_E[0]``,
  the exact E the MPC started from (``½ m v²`` of the recorded speed is only checked against
  it: rebuilt from the rounded speed, E moves by an ulp, and the optimum is flat enough that
  an ulp in E moves the re-solved plan by up to ~1e-4 relative, far outside any meaningful
  tolerance);
- the predecessors h, q, p from i's first ``AssignMessage`` (``cav/<i>/assign``);
- their plans from what was relayed to i (``cav/<i>/relay``: PlanMessages and ``vanished``
  events), chosen as the agent chose them (``--plans-by``):

  - ``time`` (a deterministic run; the default for a ``sim``-mode log): the relayed messages
    are fed in log order into ``PredecessorTrack``s until each is ``ready_for(t_i(k))``, as the
    deterministic agent waits, and the plan current at t_i(k) is chosen by time;
  - ``used`` (a real-time run, ``signalfree run --realtime``; the default for a ``wall``-mode
    log): a real-time agent used the latest plan it had, so each step gets tracks holding the
    plans 0..k̄ of each predecessor its recorded ``used`` names (``latest=True``). ``used``
    then matches by construction; what is verified is that those plans were relayed to i and
    that the plan follows from them;

- the warm reference: one fresh ``LocalMpc`` per vehicle, re-solving its steps in order (the
  Clarabel fast path keeps solver state between solves, so its result depends, in the last
  digits, on what it solved before: a step re-solved out of order would differ), ``reset()``
  at k = 0, else ``seed_previous_plan(k-1, recorded pred_E of k-1)`` (with the planned forces
  of the re-solved step k-1, which the log does not hold, when that step re-verified and was
  not a brake fallback, so the tail fallback is reproduced too).

It then solves and compares, for every step:

- ``pred``: re-solved ``pred_t_s`` / ``pred_energy_j`` against the recorded ``pred_t`` /
  ``pred_E`` (``|Δt| ≤ tol_t``; ``|ΔE| ≤ tol_e_rel · max(|E|, 1 J)``), same length;
- ``status``: the re-solved status against the recorded one;
- ``used``: the ``[vid, k̄]`` the rebuilt bounds used against the recorded ``used``;
- ``diagnostics``: ``slack_s`` (``≤ tol_t``) and ``relax_gap`` (``≤ tol_gap``);
- ``plant``: the first input of the re-solved plan applied with ``common/plant.Plant`` to the
  state at k, against the recorded state at k+1 (t within ``tol_t``; E, fuel_g, elec_J and soc
  within ``tol_state_rel · max(|x|, 1)``);
- ``sequence`` / ``identity`` / ``inputs``: plans k = 0, 1, ... without gaps ending in one
  ``exit`` plan at k = (L+S)/Δs with empty predictions; order and direction as assigned;
  an assignment and the predecessor plans the step needed are in the log.

What this does NOT re-verify: the entry hold and the admission (the state at k = 0 is taken
from the log), the coordinator's choice of h, q, p (taken from the assignment), what a
real-time agent knew when (taken from its ``used``), and when a ``vanished`` event reached
the agent in wall time (by time: as late as the deterministic wait allows; by used: if it
was logged before the plan; such steps carry a note). ``solve_ms`` and ``pid`` are not
reproducible and not compared. The check proves that the recorded plans and states follow
from the recorded inputs under the MPC and plant of the software running the check (the
log's ``signalfree`` record names the version that wrote it; a log made by other code is
expected to differ); it does not prove that the run was safe (``signalfree audit``).

Exit codes: 0 every step re-verified (or a replay finished / was stopped), 1 a mismatch, 2 not
a log, no scenario/params records, or bad arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from signalfree.common.bus import Bus, key_expr_regex
from signalfree.common.errors import ConfigError, LogError
from signalfree.common.keys import ROOT, RunKeys, check_id, new_run_id, vid_of
from signalfree.common.messages import (
    STATUS_EXIT,
    STATUS_FALLBACK_BRAKE,
    AssignMessage,
    EventMessage,
    PlanMessage,
)
from signalfree.launch.recording import (
    META_PARAMS,
    META_SOFTWARE,
    LogReader,
    RecordedMessage,
    metadata_values,
)
from signalfree.common.version import __version__
from signalfree.common.vocabulary import EventName

# Tolerances of --check (defaults). The re-solve runs the same code on the same floats, so an
# untouched log made by this code agrees exactly (0 difference); the margin is for another
# machine's floating point (another BLAS or CPU), which the flat optimum can still magnify.
TOL_T_S = 1e-6  # times: predicted times, applied time at k+1, slack_s [s]
TOL_E_REL = 1e-6  # predicted kinetic energies, relative (floor 1 J)
TOL_STATE_REL = 1e-6  # plant state at k+1 (E, fuel_g, elec_J, soc), relative (floor 1)
TOL_GAP = 1e-6  # relax_gap, absolute [1]
DEFAULT_HOLD_S = 10.0  # AgentCore's default hold for a vanished predecessor [s]
PROGRESS_EVERY_S = 5.0  # wall time between progress lines of a replay [s]
META_RECORDING = "recording"  # launch.recorder's record (run_id, mode); not imported: zenoh
PLANS_BY = ("auto", "time", "used")  # --plans-by

# Kinds of mismatch (docs/replay.md).
PRED, STATUS, USED, DIAGNOSTICS, PLANT = "pred", "status", "used", "diagnostics", "plant"
SEQUENCE, IDENTITY, INPUTS = "sequence", "identity", "inputs"


class StopFlag:
    """A stop request that a signal handler may set (a Condition on an RLock, unlike
    ``threading.Event``, whose plain lock can deadlock a handler that interrupts its holder).
    Anything with ``is_set()`` and ``wait(timeout)`` serves :func:`replay`, ``Event`` too."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.RLock())
        self._set = False

    def set(self) -> None:
        with self._cond:
            self._set = True
            self._cond.notify_all()

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._set, timeout=timeout)


class _Stop(Protocol):
    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


# -- reading ---------------------------------------------------------------------------------
def _split(topic: str) -> tuple[str, str] | None:
    """(run id, key without the run prefix) of ``sf/<run_id>/...``, else None."""
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def _reader_of(source: Any) -> tuple[LogReader, bool]:
    """(reader, whether we opened it) for a path, a LogReader or a RunLog (``.reader``)."""
    if isinstance(source, LogReader):
        return source, False
    reader = getattr(source, "reader", None)
    if isinstance(reader, LogReader):
        return reader, False
    if isinstance(source, (str, Path)):
        return LogReader(source), True
    raise ConfigError(f"not a log path or reader: {type(source).__name__}")


def recorded_run_id(reader: LogReader) -> str:
    """The run id the log was recorded under: the recorder's ``recording`` record, else the
    one ``sf/<run_id>/`` prefix of its topics (LogError if there is none or several)."""
    rid = reader.metadata().get(META_RECORDING, {}).get("run_id")
    if rid:
        return rid
    ids = {s[0] for s in map(_split, reader.topics()) if s is not None}
    if len(ids) != 1:
        raise LogError(f"{reader.path}: cannot tell the run id of the log "
                       f"(prefixes found: {sorted(ids) or 'none'})")
    return ids.pop()


# -- replay ------------------------------------------------------------------------------------
@dataclass
class ReplayStats:
    """What :func:`replay` published."""

    run_id: str  # the new run id
    published: int = 0
    passes: int = 0  # complete passes over the log
    skipped: int = 0  # messages on a topic outside ``sf/<run_id>/`` (not published)
    filtered: int = 0  # messages left out by ``topics``
    per_topic: dict[str, int] = field(default_factory=dict)  # stripped key -> count
    stopped: bool = False  # a stop request ended it
    last_log_time_ns: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_rate(rate: float) -> float:
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or math.isnan(rate) \
            or rate < 0:
        raise ConfigError(f"--rate must be a number >= 0 (0: as fast as possible), got {rate!r}")
    return float(rate)


def _topic_filter(patterns: Sequence[str] | None, known: Iterable[str]
                  ) -> Callable[[str], bool] | None:
    """A predicate on stripped keys; ConfigError for a pattern that matches no recorded key."""
    if not patterns:
        return None
    stripped = [s[1] for s in map(_split, known) if s is not None]
    regexes = []
    for pattern in patterns:
        if not isinstance(pattern, str) or not pattern or "" in pattern.split("/"):
            raise ConfigError(f"--topics {pattern!r} is not a key expression")
        rx = key_expr_regex(pattern)
        if not any(rx.match(k) for k in stripped):
            raise ConfigError(f"--topics {pattern!r} matches no topic of the log (keys are "
                              f"matched without the run prefix, e.g. cav/*/plan)")
        regexes.append(rx)
    return lambda key: any(rx.match(key) for rx in regexes)


def replay(source: Any, bus: Bus, keys: RunKeys, *, rate: float = 1.0,
           topics: Sequence[str] | None = None, loop: bool = False,
           stop_event: _Stop | None = None, clock: Callable[[], float] = time.monotonic,
           sleep: Callable[[float], None] | None = None,
           on_message: Callable[[ReplayStats, RecordedMessage], None] | None = None
           ) -> ReplayStats:
    """Publish the messages of ``source`` (a path, LogReader or RunLog) on ``bus`` under
    ``keys.prefix``, in log-time order, ``rate`` times as fast as recorded (0 or inf: no
    waiting). ``topics``: key expressions on the key without the run prefix. ``loop``: start
    again after the last message, until ``stop_event`` is set. ``clock`` [s] and ``sleep``
    are for tests; without ``sleep`` the waits are ``stop_event.wait``, so a stop is prompt.
    ``on_message`` is called after each publish. Returns the counts.
    """
    rate = _check_rate(rate)
    stop = stop_event if stop_event is not None else StopFlag()
    reader, opened = _reader_of(source)
    stats = ReplayStats(keys.run_id)
    try:
        wanted = _topic_filter(topics, reader.topics())
        prefix = keys.prefix + "/"

        def wait(delay: float) -> None:
            if sleep is not None:
                sleep(delay)
            else:
                stop.wait(delay)

        def one_pass() -> int:
            """Publish the log once (until a stop); the number of messages published."""
            base_wall: float | None = None
            base_log = sent = 0
            for rec in reader.messages():
                split = _split(rec.topic)
                if split is None:
                    stats.skipped += 1
                    continue
                key = split[1]
                if wanted is not None and not wanted(key):
                    stats.filtered += 1
                    continue
                if base_wall is None:  # the first message of a pass goes out at once
                    base_wall, base_log = clock(), rec.log_time_ns
                elif 0 < rate < math.inf:
                    delay = base_wall + (rec.log_time_ns - base_log) / 1e9 / rate - clock()
                    if delay > 0:
                        wait(delay)
                if stop.is_set():
                    return sent
                bus.publish(prefix + key, rec.payload)
                sent += 1
                stats.published += 1
                stats.per_topic[key] = stats.per_topic.get(key, 0) + 1
                stats.last_log_time_ns = rec.log_time_ns
                if on_message is not None:
                    on_message(stats, rec)
            stats.passes += 1
            return sent

        while not stop.is_set():
            if not one_pass() or not loop:  # nothing to loop over, or once only
                break
        stats.stopped = stop.is_set()
        return stats
    finally:
        if opened:
            reader.close()


# -- check -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tolerances:
    t_s: float = TOL_T_S
    e_rel: float = TOL_E_REL
    state_rel: float = TOL_STATE_REL
    gap: float = TOL_GAP

    def __post_init__(self) -> None:
        for name in ("t_s", "e_rel", "state_rel", "gap"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v >= 0):
                raise ConfigError(f"tolerance {name} must be a finite number >= 0, got {v!r}")


@dataclass
class StepMismatch:
    """One step of one vehicle whose re-run differs from the log. Diffs are max abs values."""

    vid: str
    k: int
    kinds: list[str]
    dt_s: float | None = None  # predicted times [s]
    de_j: float | None = None  # predicted kinetic energies [J]
    de_rel: float | None = None  # ... relative to max(|E|, 1 J)
    status: tuple[str, str] | None = None  # (recorded, re-solved)
    used: tuple[list, list] | None = None  # (recorded, rebuilt)
    plant: dict[str, float] | None = None  # field -> |recorded − re-applied| at k+1
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {k: _json_safe(v) for k, v in asdict(self).items()}


@dataclass
class CheckReport:
    log: str
    run_id: str
    tolerances: Tolerances
    truncated: bool = False
    plans_by: str = "time"  # how predecessor plans were chosen: "time" or "used"
    software: str | None = None  # the signalfree version that wrote the log
    steps_checked: int = 0
    vehicles: dict[str, int] = field(default_factory=dict)  # vid -> steps checked
    unchecked: list[str] = field(default_factory=list)  # roster CAVs with no plan in the log
    mismatches: list[StepMismatch] = field(default_factory=list)
    max_dt_s: float = 0.0  # largest |Δ pred_t| over every step
    max_de_rel: float = 0.0  # largest relative |Δ pred_E|
    seconds: float = 0.0  # wall time of the check

    @property
    def ok(self) -> bool:
        return not self.mismatches

    def to_dict(self) -> dict[str, Any]:
        return {"log": self.log, "run_id": self.run_id, "ok": self.ok,
                "truncated": self.truncated, "plans_by": self.plans_by,
                "software": self.software, "checked_with": __version__,
                "steps_checked": self.steps_checked,
                "mismatch_count": len(self.mismatches), "vehicles": self.vehicles,
                "unchecked": self.unchecked, "max_dt_s": _json_safe(self.max_dt_s),
                "max_de_rel": _json_safe(self.max_de_rel),
                "tolerances": asdict(self.tolerances), "seconds": self.seconds,
                "mismatches": [m.to_dict() for m in self.mismatches]}


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    return v


@dataclass
class _VehicleLog:
    """What the log holds for one agent."""

    plans: list[PlanMessage] = field(default_factory=list)  # own plan key, log order
    plan_log_ns: list[int] = field(default_factory=list)  # log time of each of plans
    assign: AssignMessage | None = None
    relay: list[Any] = field(default_factory=list)  # PlanMessage / EventMessage, log order
    relay_log_ns: list[int] = field(default_factory=list)  # log time of each of relay
    hold_s: float | None = None  # from its predecessor_vanished event, if any


def _collect(reader: LogReader, keys: RunKeys) -> dict[str, _VehicleLog]:
    out: dict[str, _VehicleLog] = {}
    for rec, msg in reader.decoded():
        vid = vid_of(rec.topic)
        if vid is not None:
            if rec.topic == keys.plan(vid) and isinstance(msg, PlanMessage) and msg.vid == vid:
                v = out.setdefault(vid, _VehicleLog())
                v.plans.append(msg)
                v.plan_log_ns.append(rec.log_time_ns)
            elif rec.topic == keys.assign(vid) and isinstance(msg, AssignMessage):
                v = out.setdefault(vid, _VehicleLog())
                if v.assign is None and msg.vid == vid:  # the agent keeps the first
                    v.assign = msg
            elif rec.topic == keys.relay(vid):
                v = out.setdefault(vid, _VehicleLog())
                v.relay.append(msg)
                v.relay_log_ns.append(rec.log_time_ns)
        elif (rec.topic == keys.event() and isinstance(msg, EventMessage)
              and msg.event == EventName.PREDECESSOR_VANISHED and msg.source == msg.vid):
            hold = msg.detail.get("hold_s")
            if isinstance(hold, (int, float)) and not isinstance(hold, bool):
                out.setdefault(msg.vid, _VehicleLog()).hold_s = float(hold)
    return out


def _rel(a: float, b: float, floor: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), floor)


def _check_vehicle(vid: str, vlog: _VehicleLog, params, tol: Tolerances,
                   report: CheckReport, vtype: str | None, by_used: bool) -> None:
    """Re-run one agent's steps (``vtype``: its type in the scenario, if listed there;
    ``by_used``: rebuild each step's information from its ``used``, for real-time runs)."""
    import numpy as np
    from signalfree.common.plant import Plant, VehicleState
    from signalfree.vehicle_agent.mpc import LocalMpc
    from signalfree.vehicle_agent.neighbours import PredecessorTrack, build_bounds

    road, mass = params.road, params.body.mass_kg
    plans = vlog.plans
    checked = 0

    def bad(k: int, kinds: list[str], **kw: Any) -> None:
        report.mismatches.append(StepMismatch(vid, k, kinds, **kw))

    # sequence: k = 0, 1, ... without gaps, ending in one exit plan at L+S; the steps after
    # a break in it are not checked (their warm reference is not in the log)
    gap = next((i for i, p in enumerate(plans) if p.k != i), None)
    if gap is not None:
        bad(gap, [SEQUENCE], detail=f"plan number {gap} has k={plans[gap].k}: a plan is "
            f"missing or repeated; steps from k={gap} on are not checked")
        plans = plans[:gap]
    exits = [p for p in plans if p.status == STATUS_EXIT]
    if exits and (exits[0] is not plans[-1] or exits[0].k != road.exit_step
                  or exits[0].pred_t or exits[0].pred_E):
        bad(exits[0].k, [SEQUENCE], detail=f"exit plan at k={exits[0].k} (L+S is "
            f"k={road.exit_step}; it must be the last plan, with empty predictions)")
        plans = plans[:plans.index(exits[0])]
    elif not exits and gap is None and not report.truncated:
        bad(len(plans), [SEQUENCE], detail="no exit plan in a complete log")

    a = vlog.assign
    if a is None:
        if plans:
            bad(0, [INPUTS], detail="no assignment in the log: predecessors unknown")
        report.vehicles[vid] = 0
        return
    hold_s = DEFAULT_HOLD_S if vlog.hold_s is None else vlog.hold_s
    preds = sorted({a.leader, a.lateral, a.opposite} - {None})
    tracks = {v: PredecessorTrack(v, params, hold_s=hold_s) for v in preds}
    relay = iter(vlog.relay)

    def feed_until_ready(t_s: float) -> str | None:
        """By time: feed the relayed messages in log order until every track is ready for
        t_s, as the deterministic agent waits. None, or why the step cannot be rebuilt."""
        while not all(tr.ready_for(t_s) for tr in tracks.values()):
            msg = next(relay, None)
            if msg is None:
                waiting = sorted(v for v, tr in tracks.items() if not tr.ready_for(t_s))
                return f"the log lacks the plans of {', '.join(waiting)} current at " \
                       f"t={t_s:.6f} s"
            if isinstance(msg, PlanMessage):
                track = tracks.get(msg.vid)
                if track is not None:
                    track.add(msg)  # out of order: dropped, as the agent does
            elif isinstance(msg, EventMessage) and msg.event == EventName.VANISHED:
                track = tracks.get(msg.vid)
                if track is not None:
                    track.mark_vanished()
        return None

    def tracks_as_used(p: PlanMessage, log_ns: int) -> tuple[dict, str | None]:
        """By ``used``: a real-time agent used the latest plan it had, so it knew the plans
        0..k̄ of each predecessor its plan names, and none of the others'. A vanished event
        counts as known if it was logged before this plan (wall-clock logs: an estimate)."""
        known = dict(p.used)
        stray = sorted(set(known) - set(preds))
        if stray:
            return {}, f"used names {', '.join(stray)}, not a predecessor"
        out = {v: PredecessorTrack(v, params, hold_s=hold_s) for v in preds}
        for msg, ns in zip(vlog.relay, vlog.relay_log_ns, strict=True):
            track = out.get(getattr(msg, "vid", None))
            if track is None:
                continue
            if isinstance(msg, PlanMessage) and msg.k <= known.get(msg.vid, -1):
                track.add(msg)
            elif isinstance(msg, EventMessage) and msg.event == EventName.VANISHED and ns <= log_ns:
                track.mark_vanished()
        short = sorted(v for v, k in known.items() if len(out[v].plans) != k + 1)
        if short:
            return out, f"the log lacks relayed plans up to the used k̄ of {', '.join(short)}"
        return out, None

    mpc = LocalMpc(plans[0].vtype, params) if plans else None
    plant = Plant(plans[0].vtype, params) if plans else None
    prev_inputs = None  # planned forces of the re-solved k-1, if it re-verified
    for p in plans:
        if p.status == STATUS_EXIT:
            break
        kinds: list[str] = []
        kw: dict[str, Any] = {}
        notes: list[str] = []
        if (p.order != a.order or p.direction != a.direction
                or p.vtype != (vtype or plans[0].vtype)):
            kinds.append(IDENTITY)
            notes.append(f"order/direction/vtype {p.order}/{p.direction}/{p.vtype}; assigned "
                         f"{a.order}/{a.direction}, type {vtype or plans[0].vtype}")
        e_v = 0.5 * mass * p.v**2
        energy = p.pred_E[0] if p.pred_E else e_v
        if _rel(energy, e_v, 1.0) > tol.state_rel:
            kinds.append(IDENTITY)
            notes.append(f"pred_E[0] {energy:.6f} J is not ½ m v² = {e_v:.6f} J")
        state = VehicleState(p.k, p.t, energy, p.soc, p.fuel_g, p.elec_J)
        if by_used:
            step_tracks, missing = tracks_as_used(p, vlog.plan_log_ns[p.k])
        else:
            step_tracks, missing = tracks, feed_until_ready(p.t)
        if missing is not None:
            bad(p.k, kinds + [INPUTS], detail="; ".join(notes + [missing]))
            if by_used:
                continue
            break  # the agent would still be waiting: no later step can be rebuilt
        if any(tr.vanished_at_s is not None for tr in step_tracks.values()):
            notes.append("a predecessor vanished: when the agent learned it is wall-time "
                         "dependent")
        if p.k == 0:
            mpc.reset()
        else:
            mpc.seed_previous_plan(p.k - 1, plans[p.k - 1].pred_E, inputs=prev_inputs)
        prov = build_bounds(state, params, leader=step_tracks.get(a.leader or ""),
                            lateral=step_tracks.get(a.lateral or ""),
                            opposite=step_tracks.get(a.opposite or ""), latest=by_used)
        r = mpc.solve(state, prov.bounds)
        checked += 1
        # predictions
        rec_t, rec_e = np.asarray(p.pred_t, float), np.asarray(p.pred_E, float)
        new_t, new_e = np.asarray(r.pred_t_s, float), np.asarray(r.pred_energy_j, float)
        if rec_t.shape != new_t.shape:
            kinds.append(PRED)
            kw.update(dt_s=math.inf, de_j=math.inf, de_rel=math.inf)
            notes.append(f"{rec_t.size} predicted points recorded, {new_t.size} re-solved")
        else:
            dt = float(np.max(np.abs(rec_t - new_t), initial=0.0))
            de = np.abs(rec_e - new_e)
            de_j = float(np.max(de, initial=0.0))
            de_rel = float(np.max(de / np.maximum(np.maximum(np.abs(rec_e), np.abs(new_e)),
                                                  1.0), initial=0.0))
            if not (np.all(np.isfinite(new_t)) and np.all(np.isfinite(new_e))):
                dt = de_j = de_rel = math.inf
            report.max_dt_s = max(report.max_dt_s, dt)
            report.max_de_rel = max(report.max_de_rel, de_rel)
            kw.update(dt_s=dt, de_j=de_j, de_rel=de_rel)
            if not (dt <= tol.t_s and de_rel <= tol.e_rel):
                kinds.append(PRED)
        if r.status != p.status:
            kinds.append(STATUS)
            kw["status"] = (p.status, r.status)
        used_rec = [list(u) for u in p.used]
        used_new = [list(u) for u in prov.used]
        if used_rec != used_new:
            kinds.append(USED)
            kw["used"] = (used_rec, used_new)
        d_slack, d_gap = abs(p.slack_s - r.slack_s), abs(p.relax_gap - r.relax_gap)
        if not (d_slack <= tol.t_s and d_gap <= tol.gap):
            kinds.append(DIAGNOSTICS)
            notes.append(f"|Δslack_s| {d_slack:.3g} s, |Δrelax_gap| {d_gap:.3g}")
        # the plant, from the re-solved first input
        nxt = plans[p.k + 1] if p.k + 1 < len(plans) else None
        if nxt is not None:
            after, _info = plant.step(state, r.first_input)
            e_next = nxt.pred_E[0] if nxt.pred_E else 0.5 * mass * nxt.v**2
            diffs = {"t_s": abs(after.t_s - nxt.t),
                     "E_j": abs(after.energy_j - e_next),
                     "fuel_g": abs(after.fuel_g - nxt.fuel_g),
                     "elec_J": abs(after.elec_j - nxt.elec_J)}
            rel_ok = (_rel(after.energy_j, e_next, 1.0) <= tol.state_rel
                      and _rel(after.fuel_g, nxt.fuel_g, 1.0) <= tol.state_rel
                      and _rel(after.elec_j, nxt.elec_J, 1.0) <= tol.state_rel)
            if (after.soc is None) != (nxt.soc is None):
                rel_ok = False
                diffs["soc"] = math.inf
            elif after.soc is not None:
                diffs["soc"] = abs(after.soc - nxt.soc)
                rel_ok = rel_ok and _rel(after.soc, nxt.soc, 1.0) <= tol.state_rel
            if not (diffs["t_s"] <= tol.t_s and rel_ok):
                kinds.append(PLANT)
                kw["plant"] = diffs
        # The tail fallback of step k+1 shifts these forces; a brake fallback allows none.
        same_plan = PRED not in kinds and STATUS not in kinds
        prev_inputs = r.inputs if same_plan and r.status != STATUS_FALLBACK_BRAKE else None
        if kinds:
            bad(p.k, kinds, detail="; ".join(notes), **kw)
    report.vehicles[vid] = checked
    report.steps_checked += checked


def recorded_mode(reader: LogReader) -> str | None:
    """The recorder's time mode (``sim`` or ``wall``; ``signalfree run --realtime`` records
    ``wall``), from the ``params`` or ``recording`` record; None if neither says."""
    md = reader.metadata()
    mode = md.get(META_RECORDING, {}).get("mode")
    if mode is None:
        try:
            mode = metadata_values(md.get(META_PARAMS, {})).get("mode")
        except LogError:
            mode = None
    return mode if isinstance(mode, str) else None


def check_log(source: Any, *, tolerances: Tolerances | None = None,
              vehicles: Sequence[str] | None = None, plans_by: str = "auto") -> CheckReport:
    """Re-run every agent's MPC (or those in ``vehicles``) on the inputs the log recorded for
    it; see the module docstring for what is compared. ``source``: a path, LogReader or
    RunLog. ``plans_by``: how each step's predecessor plans are chosen, ``time`` (a
    deterministic run), ``used`` (a real-time run) or ``auto`` (``used`` for a wall-clock
    log). Raises LogError for a log without scenario/params records, ConfigError for a
    vehicle id that is not in the log."""
    from signalfree.launch.analysis.run_metadata import load_run

    if plans_by not in PLANS_BY:
        raise ConfigError(f"--plans-by must be one of {', '.join(PLANS_BY)}, got {plans_by!r}")
    tol = tolerances or Tolerances()
    t0 = time.perf_counter()
    reader, opened = _reader_of(source)
    try:
        scenario, params = load_run(reader.metadata())
        keys = RunKeys(recorded_run_id(reader))
        if plans_by == "auto":
            plans_by = "used" if recorded_mode(reader) == "wall" else "time"
        report = CheckReport(str(reader.path), keys.run_id, tol, truncated=reader.truncated,
                             plans_by=plans_by,
                             software=reader.metadata().get(META_SOFTWARE, {}).get("version"))
        logs = _collect(reader, keys)
    finally:
        if opened:
            reader.close()
    with_plans = sorted(v for v, vl in logs.items() if vl.plans)
    roster = [v.vid for v in scenario.vehicles]
    if vehicles:
        unknown = sorted(set(vehicles) - set(with_plans) - set(roster))
        if unknown:
            raise ConfigError(f"--vehicles: {', '.join(unknown)} not in the log "
                              f"(vehicles: {', '.join(with_plans)})")
        selected = [v for v in with_plans if v in set(vehicles)]
        report.unchecked = sorted(set(vehicles) - set(with_plans))
    else:
        selected = with_plans
        report.unchecked = sorted(set(roster) - set(with_plans))
    vtypes = {v.vid: v.vtype for v in scenario.vehicles}
    for vid in selected:
        _check_vehicle(vid, logs[vid], params, tol, report, vtypes.get(vid),
                       plans_by == "used")
    report.mismatches.sort(key=lambda m: (m.vid, m.k))
    report.seconds = time.perf_counter() - t0
    return report


def format_report(report: CheckReport) -> str:
    tol = report.tolerances
    truncated = ", truncated" if report.truncated else ""
    lines = [
        (f"replay --check {report.log} (run {report.run_id}{truncated}, predecessor plans "
         f"by {report.plans_by}; written by signalfree {report.software or '?'}, re-run "
         f"with {__version__})"),
        (f"  tolerances: t {tol.t_s:g} s, E rel {tol.e_rel:g}, plant state rel "
         f"{tol.state_rel:g}, relax_gap {tol.gap:g}"),
    ]
    for m in report.mismatches:
        parts = [f"  MISMATCH {m.vid} k={m.k} [{','.join(m.kinds)}]"]
        if m.dt_s is not None:
            parts.append(f"max|dt| {m.dt_s:.3g} s max|dE| {m.de_j:.3g} J (rel {m.de_rel:.3g})")
        if m.status is not None:
            parts.append(f"status {m.status[0]} -> {m.status[1]}")
        if m.used is not None:
            parts.append(f"used {m.used[0]} -> {m.used[1]}")
        if m.plant is not None:
            parts.append("plant " + " ".join(f"{k} {v:.3g}" for k, v in m.plant.items()))
        if m.detail:
            parts.append(m.detail)
        lines.append("  ".join(parts))
    if report.unchecked:
        lines.append(f"  no plans in the log for: {', '.join(report.unchecked)}")
    lines.append(f"  {report.steps_checked} step(s) of {len(report.vehicles)} vehicle(s) "
                 f"checked, {len(report.mismatches)} mismatch(es); max |dt| "
                 f"{report.max_dt_s:.3g} s, max rel |dE| {report.max_de_rel:.3g} "
                 f"({report.seconds:.1f} s)")
    lines.append("  OK: every step re-verified" if report.ok else "  FAILED")
    return "\n".join(lines)


# -- the process -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayConfig:
    """Everything ``signalfree replay`` needs (without ``--check``)."""

    log: Path
    rate: float = 1.0
    topics: tuple[str, ...] = ()
    loop: bool = False
    run_id: str | None = None  # None: a fresh new_run_id()
    endpoint: str | None = None  # None: open an own router on a free loopback port
    json: bool = False

    def __post_init__(self) -> None:
        from signalfree.common.zenoh_config import check_endpoint

        object.__setattr__(self, "log", Path(self.log))
        _check_rate(self.rate)
        object.__setattr__(self, "topics", tuple(self.topics))
        if self.run_id is not None:
            check_id("run id", self.run_id)
        if self.endpoint is not None:
            check_endpoint(self.endpoint)


def main(config: ReplayConfig, *, stop: StopFlag | None = None, out=None) -> int:
    """Replay one log onto Zenoh. Returns 0 when done or stopped (SIGINT/SIGTERM, or
    ``stop``). Signal handlers are installed only when called from the main thread."""
    from signalfree.common.zenoh_bus import ZenohBus, open_router
    from signalfree.common.zenoh_config import client_config
    from signalfree.launch.router import SignalStop

    out = out or sys.stdout
    stop = stop or StopFlag()
    info = sys.stderr if config.json else out
    with contextlib.ExitStack() as stack:
        reader = stack.enter_context(LogReader(config.log))
        old = recorded_run_id(reader)
        run_id = config.run_id or new_run_id()
        if run_id == old:
            raise ConfigError(f"--run-id {run_id} is the recorded run's own id; a replay "
                              f"needs a new one, so it cannot collide with a live run")
        keys = RunKeys(run_id)
        total = reader.message_count()
        _topic_filter(config.topics, reader.topics())  # fail before opening any session
        if threading.current_thread() is threading.main_thread():
            stack.enter_context(SignalStop(stop.set))
        endpoint = config.endpoint
        if endpoint is None:
            endpoint = stack.enter_context(open_router()).endpoint
            print(f"replay router ready {endpoint}", file=info, flush=True)
        bus = stack.enter_context(ZenohBus.open(client_config(endpoint)))
        speed = "as fast as possible" if config.rate in (0, math.inf) else f"x{config.rate:g}"
        print(f"replaying {config.log} ({total} message(s), run {old}) as run {run_id} on "
              f"{endpoint}, {speed}"
              + (f", topics {' '.join(config.topics)}" if config.topics else "")
              + (", looping until Ctrl-C" if config.loop else ""), file=info, flush=True)
        last = [time.monotonic()]

        def progress(stats: ReplayStats, rec: RecordedMessage) -> None:
            now = time.monotonic()
            if now - last[0] >= PROGRESS_EVERY_S:
                last[0] = now
                print(f"  {stats.published} published (pass {stats.passes + 1}), "
                      f"log time {rec.log_time_ns / 1e9:.3f} s", file=info, flush=True)

        stats = replay(reader, bus, keys, rate=config.rate, topics=config.topics or None,
                       loop=config.loop, stop_event=stop, on_message=progress)
    why = "stopped" if stats.stopped else "done"
    print(f"replay {why}: {stats.published} message(s) published as run {run_id}, "
          f"{stats.passes} complete pass(es), {stats.filtered} filtered out, "
          f"{stats.skipped} outside sf/<run_id>/", file=info, flush=True)
    if config.json:
        print(json.dumps(stats.to_dict(), sort_keys=True), file=out, flush=True)
    return 0


def check_main(log_path: Path, *, tolerances: Tolerances | None = None,
               vehicles: Sequence[str] | None = None, as_json: bool = False,
               plans_by: str = "auto", out=None) -> int:
    """``replay --check``: print the report (text or JSON). 0: every step re-verified;
    1: a mismatch."""
    out = out or sys.stdout
    report = check_log(log_path, tolerances=tolerances, vehicles=vehicles, plans_by=plans_by)
    if as_json:
        print(json.dumps(report.to_dict(), sort_keys=True, allow_nan=False), file=out)
    else:
        print(format_report(report), file=out)
    return 0 if report.ok else 1


# -- CLI ---------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="LOG", help="the MCAP log")
    parser.add_argument("--check", action="store_true",
                        help="re-run every agent's MPC on its recorded inputs and report the "
                             "steps that differ (exit 1 if any); nothing is published")
    g = parser.add_argument_group("replay")
    g.add_argument("--rate", type=float, default=1.0, metavar="X",
                   help="speed-up of the recorded timing (2: twice as fast; 0: no waiting); "
                        "default 1")
    g.add_argument("--as-fast-as-possible", action="store_true",
                   help="publish without waiting (same as --rate 0)")
    g.add_argument("--topics", nargs="+", default=None, metavar="KEYEXPR",
                   help="only keys matching these key expressions, without the run prefix "
                        "(e.g. 'cav/*/plan')")
    g.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    g.add_argument("--run-id", default=None, metavar="ID",
                   help="run id to publish under (default: a fresh one)")
    where = g.add_mutually_exclusive_group()
    where.add_argument("--endpoint", default=None, metavar="tcp/127.0.0.1:PORT",
                       help="connect to this router")
    where.add_argument("--router", action="store_true",
                       help="open an own router on a free loopback port and print it "
                            "(the default without --endpoint)")
    c = parser.add_argument_group("check")
    c.add_argument("--tol-t", type=float, default=TOL_T_S, metavar="S",
                   help=f"times: predictions, plant time at k+1, slack (default {TOL_T_S:g} s)")
    c.add_argument("--tol-e-rel", type=float, default=TOL_E_REL, metavar="R",
                   help=f"predicted energies, relative (default {TOL_E_REL:g})")
    c.add_argument("--tol-state-rel", type=float, default=TOL_STATE_REL, metavar="R",
                   help=f"plant state at k+1 (E, fuel, elec, soc), relative "
                        f"(default {TOL_STATE_REL:g})")
    c.add_argument("--tol-gap", type=float, default=TOL_GAP, metavar="G",
                   help=f"relax_gap, absolute (default {TOL_GAP:g})")
    c.add_argument("--vehicles", default=None, metavar="V1,V2",
                   help="check only these vehicles")
    c.add_argument("--plans-by", choices=PLANS_BY, default="auto",
                   help="predecessor plans of each step: by time (deterministic runs), by "
                        "the recorded 'used' (real-time runs); auto: 'used' for a "
                        "wall-clock log (default)")
    parser.add_argument("--json", action="store_true",
                        help="one JSON object on stdout (the check report, or the replay "
                             "counts; progress then goes to stderr)")


def command(args: argparse.Namespace) -> int:
    if args.check:
        vehicles = None
        if args.vehicles:
            vehicles = [v.strip() for v in args.vehicles.split(",") if v.strip()]
            if not vehicles:
                raise ConfigError("--vehicles needs at least one vehicle id")
        tol = Tolerances(args.tol_t, args.tol_e_rel, args.tol_state_rel, args.tol_gap)
        return check_main(args.log, tolerances=tol, vehicles=vehicles, as_json=args.json,
                          plans_by=args.plans_by)
    rate = 0.0 if args.as_fast_as_possible else args.rate
    return main(ReplayConfig(log=args.log, rate=rate, topics=tuple(args.topics or ()),
                             loop=args.loop, run_id=args.run_id, endpoint=args.endpoint,
                             json=args.json))
