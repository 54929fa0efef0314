"""The Python API over a run log: ``open_log``, for the log commands and for notebooks.

:func:`open_log` reads a signalfree MCAP log (complete or truncated) once and gives a
:class:`RunLog`: every CAV's plan messages and applied trip, the run's events, the scenario
and parameters it was made with, and its assessment (the verdict, travel times and costs that
every command reports). Bad input raises a :class:`~signalfree.common.errors.SignalfreeError`
(the CLI prints it as one line and exits 2).

Use::

    from signalfree.launch import open_log

    with open_log("run.mcap") as log:
        log.scenario, log.params        # Scenario and Params from the log's metadata, or None
        log.trips["v03"]                # analysis.trips.Trip (applied t, v, SOC per step)
        log.plans["v03"]                # [PlanMessage, ...] of v03's own plan topic, by k
        log.events                      # [EventMessage, ...] in log order
        a = log.assessment()            # analysis.assessment.Assessment (default price)
        a.ok, a.verdict.violations, a.mean_travel_time_s, a.travel["v03"].entry_delay_s
        df = log.to_pandas()            # one row per CAV and step (needs pandas)

For a long run, ``assess_log(path, price)`` gives the same assessment and dropped counts in
memory that does not grow with the run (``AssessedLog``; ``signalfree run``'s summary): a
CAV's plans are held only until its exit plan is read.

More: ``log.truncated`` (no valid footer: only the complete chunks were read),
``log.reader`` (the open ``launch/recording.LogReader``: ``messages()``, ``topics()``),
``log.road`` (params.road, or the defaults), ``log.undecodable`` / ``log.duplicates``
(plan-topic payloads skipped: undecodable, or a repeated (vid, k), of which the first is
kept), ``log.metadata_note`` (why scenario/params are None), ``log.start_ns`` /
``log.end_ns``, ``log.plan_topics``, ``log.software()``, ``log.dropped_counts()`` (dropped
messages by reason, from the events), ``log.path``.

    recorded_run_id(reader)         # the run id a log was recorded under
    recorded_mode(reader)           # 'sim' or 'wall' (None if the log does not say)
    split_topic("sf/r1/cav/v03/plan")   # ('r1', 'cav/v03/plan') (common/keys.py)

``path`` may be a split set's first part or its folder (``docs/logs.md``, *Split logs*): the
parts are read as one run (``log.parts``, ``log.missing_parts``; a missing part is logged as
one warning and the rest read).

Errors: a missing or unreadable file is a ``ConfigError``; a file that is not MCAP a
``NotALogError``; a log whose metadata has a newer message schema a ``SchemaVersionError``
(both ``LogError``). No message can raise: a payload that is undecodable, of a newer schema
or oversized is skipped and counted (``log.skipped`` by reason; plan topics also in
``log.undecodable``).

Plans are taken from the topics ``.../cav/<vid>/plan`` only (relayed copies on
``.../cav/<vid>/relay`` are not counted again), and the vid is the topic's. A payload there
that does not decode (``recording.decode_payload``), is not a plan, or names another vid is
skipped and counted in ``undecodable``. A plan whose pid is not the pid of its vehicle's first
recorded announce is skipped and counted in ``wrong_pid`` (``log.skipped["wrong_pid"]``): the
coordinator drops it for that reason, and a forged plan on a compromised vehicle's own key must
not stand for what the vehicle did. Topics are parsed by ``common/keys.parse_key``.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from signalfree.common.errors import ConfigError, LogError
from signalfree.common.keys import RunKeys, parse_key, split_topic
from signalfree.common.messages import (
    STATUS_EXIT,
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
)
from signalfree.common.params import Params, RoadParams
from signalfree.common.scenario import Scenario
from signalfree.common.vocabulary import EventName
from signalfree.launch.analysis.assessment import Assessment, AssessmentBuilder, assess
from signalfree.launch.analysis.prices import OCT_2022, PricePoint, price
from signalfree.launch.analysis.run_metadata import load_run
from signalfree.launch.analysis.trips import Trip
from signalfree.launch.recording import (
    META_PARAMS,
    META_SCENARIO,
    SKIP_UNDECODABLE,
    LogReader,
    PartInfo,
    decode_payload,
    metadata_values,
    part_path,
)

# a plan skipped because its pid is not the one its vehicle's first announce gave (as the
# coordinator drops it: DropReason.WRONG_PID)
SKIP_WRONG_PID = "wrong_pid"

# one row per CAV and recorded step: the columns of RunLog.to_pandas()
FRAME_COLUMNS = ("vid", "vtype", "direction", "order", "k", "s_m", "t_s", "v_mps", "soc",
                 "fuel_g", "elec_J", "status", "solve_ms", "relax_gap", "slack_s")
META_RECORDING = "recording"  # launch.recorder's record (run_id, mode); not imported: zenoh


def plan_vid(topic: str) -> str | None:
    """The vid of a CAV's own plan topic ``sf/<run>/cav/<vid>/plan``, else None."""
    parsed = parse_key(topic)
    return parsed.vid if parsed is not None and parsed.kind == "plan" else None


@dataclass
class RunLog:
    """A log read once by :func:`open_log`. Close it (or use ``with``): it holds the reader."""

    path: Path
    reader: LogReader
    plans: dict[str, list[PlanMessage]]  # vid -> plans sorted by k (own plan topic only)
    scenario: Scenario | None
    params: Params | None
    metadata_note: str  # why scenario/params are missing; "" when both are there
    undecodable: int = 0
    duplicates: int = 0
    wrong_pid: int = 0  # plans on a vehicle's key from another pid than its first announce
    start_ns: int | None = None
    end_ns: int | None = None
    plan_topics: dict[str, str] = field(default_factory=dict)  # vid -> topic
    events: list[EventMessage] = field(default_factory=list)  # every decodable event, in order
    undecodable_events: int = 0  # event-topic payloads that did not decode (skipped)
    skipped: dict[str, int] = field(default_factory=dict)  # plan+event payloads, by reason
    assigned_orders: dict[str, int] = field(default_factory=dict)  # vid -> the coordinator's

    @property
    def parts(self) -> list[PartInfo]:
        """The parts of the split set read (one for an unsplit log)."""
        return self.reader.parts()

    @property
    def missing_parts(self) -> list[int]:
        """Indices of the parts of a split set that are missing (the rest was read)."""
        return list(self.reader.missing_parts)

    @property
    def truncated(self) -> bool:
        return self.reader.truncated

    @property
    def road(self) -> RoadParams:
        """The run's road parameters (the defaults if the log has no ``params`` record)."""
        return (self.params or Params()).road

    @cached_property
    def trips(self) -> dict[str, Trip]:
        """vid -> Trip, in crossing order (then vid): the assessment's."""
        return dict(self.assessment().trips)

    def assessment(self, price_point: PricePoint | None = None) -> Assessment:
        """The run's assessment (``analysis/assessment.py``), its costs at ``price_point``
        (default: Oct 2022, the paper's). Judged with the log's params, else the defaults."""
        point = price_point or price(OCT_2022)
        cached = self._assessments.get(point.period)
        if cached is None or cached.price != point:
            cached = assess(self.plans, self.params or Params(), scenario=self.scenario,
                            price=point, undecodable=self.undecodable,
                            duplicate_plans=self.duplicates,
                            assigned_orders=self.assigned_orders or None)
            self._assessments[point.period] = cached
        return cached

    def lacks(self) -> dict[str, int]:
        """{topic: messages the log lacks}; {} when it is complete. Two sources: the gaps in
        the publishers' sequence numbers the recorder logged (``LogReader.sequence_gaps``:
        a message lost between two that were logged, on any topic), and each CAV's plans
        after its last logged one when the log has neither its exit plan nor a
        ``vanished`` event for it (a CAV of the scenario with no plan at all: its whole
        trip). Lost messages of a topic after its last logged one, other than plans, are
        not seen (``docs/logs.md``, *Completeness*)."""
        last = {vid: (plans[-1].k, plans[-1].status) for vid, plans in self.plans.items()
                if plans}
        return _lacks(self, last)

    def dropped_counts(self) -> dict[str, int]:
        """Messages the nodes dropped, by reason (their ``dropped`` events), plus the log's
        own undecodable payloads as ``undecodable_in_log``."""
        counts: Counter = Counter()
        for ev in self.events:
            if ev.event == EventName.DROPPED:
                n = ev.detail.get("count", 1)  # aggregated events (common/drop_tally.py)
                counts[str(ev.detail.get("reason", "dropped"))] += (
                    n if isinstance(n, int) and not isinstance(n, bool) and n > 0 else 1)
        counts["undecodable_in_log"] += self.undecodable + self.undecodable_events
        counts["wrong_pid_in_log"] += self.wrong_pid
        return {k: v for k, v in sorted(counts.items()) if v}

    def to_pandas(self):
        """The applied trajectories as a ``pandas.DataFrame``, one row per CAV and step.

        Columns: :data:`FRAME_COLUMNS` (``s_m`` = k·Δs; ``soc`` NaN without a battery;
        ``fuel_g``/``elec_J`` consumed up to that step). Needs the ``pandas`` extra
        (``pip install 'signalfree[pandas]'``)."""
        try:
            import pandas as pd
        except ImportError:
            raise ConfigError("to_pandas() needs pandas: pip install 'signalfree[pandas]'") \
                from None
        ds = self.road.ds_m
        rows = []
        for vid in self.trips:
            for m in self.plans[vid]:
                rows.append((vid, m.vtype, m.direction, m.order, m.k, m.k * ds, m.t, m.v,
                             float("nan") if m.soc is None else m.soc, m.fuel_g, m.elec_J,
                             m.status, m.solve_ms, m.relax_gap, m.slack_s))
        return pd.DataFrame.from_records(rows, columns=list(FRAME_COLUMNS))

    def software(self) -> dict[str, Any]:
        """``version`` and ``schema_version`` of the software that wrote the log (or None)."""
        rec = self.reader.metadata().get("signalfree", {})
        return {"version": rec.get("version"), "schema_version": self.reader.schema_version()}

    _assessments: dict[str, Assessment] = field(default_factory=dict, repr=False)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _load_metadata(md: dict[str, dict[str, str]]) -> tuple[Scenario | None, Params | None, str]:
    try:
        scenario, params = load_run(md)
        return scenario, params, ""
    except (LogError, ConfigError) as exc:
        note = str(exc)
    # No usable scenario: the parameters alone still tell the audit its road and t_δ.
    if META_PARAMS in md:
        try:
            values = metadata_values(md[META_PARAMS])
            groups = {k: v for k, v in values.items() if k in Params.__dataclass_fields__}
            return None, Params.from_dict(groups), note
        except (LogError, ConfigError) as exc:
            note = f"{note}; the 'params' record is unusable: {exc}"
    missing = [n for n in (META_SCENARIO, META_PARAMS) if n not in md]
    if missing:
        note = f"the log has no {' and '.join(repr(n) for n in missing)} metadata"
    return None, None, note


def _lacks(run: RunLog, last: dict[str, tuple[int, str]]) -> dict[str, int]:
    """``RunLog.lacks`` from ``last``: {vid: (k, status) of its plan of the highest k}."""
    out = dict(run.reader.sequence_gaps())
    vanished = {e.vid for e in run.events if e.event == EventName.VANISHED}
    last_k = run.road.exit_step
    keys = None
    for vid, (k, status) in last.items():
        if vid in vanished or status == STATUS_EXIT:
            continue
        topic = run.plan_topics[vid]
        out[topic] = out.get(topic, 0) + max(1, last_k - k)
    for v in () if run.scenario is None else run.scenario.vehicles:
        if v.vid not in last and v.vid not in vanished:
            if keys is None:
                keys = RunKeys(recorded_run_id(run.reader))
            out[keys.plan(v.vid)] = last_k + 1
    return dict(sorted(out.items()))


def _open_reader(path: Path) -> LogReader:
    if not path.exists() and not part_path(path, 1).exists():
        raise ConfigError(f"{path}: no such file")
    try:
        return LogReader(path)
    except LogError as exc:
        if type(exc) is LogError:  # an OSError underneath: unreadable, not "not a log"
            raise ConfigError(str(exc)) from exc
        raise


def _new_run(reader: LogReader) -> RunLog:
    reader.check_schema()  # a newer schema in the metadata: refused (exit 2)
    scenario, params, note = _load_metadata(reader.metadata())
    return RunLog(reader.path, reader, {}, scenario, params, note)


def _announced_pids(reader: LogReader) -> dict[str, int]:
    """{vid: the pid of its first announce on its own key}, from the announce topics alone."""
    topics = [t for t in reader.topics()
              if (parsed := parse_key(t)) is not None and parsed.kind == "announce"]
    pids: dict[str, int] = {}
    for rec in reader.messages(topics) if topics else ():
        parsed = parse_key(rec.topic)
        announce, _ = decode_payload(rec.payload)
        if isinstance(announce, AnnounceMessage) and announce.vid == parsed.vid:
            pids.setdefault(announce.vid, announce.pid)
    return pids


def _read(run: RunLog, add_plan, *, relays: bool = True) -> None:
    """The one pass over a log's messages that every reader makes: events, assignments and
    counts into ``run``; each plan that is kept (decodable, its own vid, a new k) to
    ``add_plan(vid, msg)``, in log order. ``relays=False`` skips the relayed copies' topics
    unread (they are never used; only ``start_ns``/``end_ns`` could see them)."""
    seen: dict[str, set[int]] = {}
    skipped: Counter = Counter()
    reader = run.reader
    # the coordinator's rule (wrong_pid): a vehicle's first announce names the process whose
    # plans count; another's on the same key is forged and not judged, wherever it sits in
    # the log (a forged plan may come before the announce), so the announces are read first
    announced_pid = _announced_pids(reader)
    topics = None
    if not relays:
        topics = [t for t in reader.topics()
                  if (parsed := parse_key(t)) is None or parsed.kind != "relay"]
    for rec in reader.messages(topics) if topics != [] else ():
        if run.start_ns is None:
            run.start_ns = rec.log_time_ns
        run.end_ns = rec.log_time_ns  # messages() is in log-time order
        parsed = parse_key(rec.topic)
        if parsed is not None and parsed.kind == "event":
            ev, reason = decode_payload(rec.payload)
            if isinstance(ev, EventMessage):
                run.events.append(ev)
            else:
                run.undecodable_events += 1
                skipped[reason or SKIP_UNDECODABLE] += 1
            continue
        if parsed is not None and parsed.kind == "assign":
            assign, _ = decode_payload(rec.payload)
            if not isinstance(assign, AssignMessage):
                continue  # the plans still say their order
            if assign.vid == parsed.vid:  # a replayed assignment repeats the first
                run.assigned_orders.setdefault(assign.vid, assign.order)
            continue
        vid = parsed.vid if parsed is not None and parsed.kind == "plan" else None
        if vid is None:
            continue
        run.plan_topics.setdefault(vid, rec.topic)
        msg, reason = decode_payload(rec.payload)
        if not isinstance(msg, PlanMessage) or msg.vid != vid:
            run.undecodable += 1  # undecodable, a newer schema, oversized, not its plan
            skipped[reason or SKIP_UNDECODABLE] += 1
            continue
        if announced_pid.get(vid, msg.pid) != msg.pid:
            run.wrong_pid += 1
            skipped[SKIP_WRONG_PID] += 1
            continue
        ks = seen.setdefault(vid, set())
        if msg.k in ks:
            run.duplicates += 1
            continue
        ks.add(msg.k)
        add_plan(vid, msg)
    run.skipped = dict(sorted(skipped.items()))


def open_log(path: str | os.PathLike[str]) -> RunLog:
    """Read the log at ``path``: a file, the first part of a split set or its folder (see
    the module docstring for what it gives and raises)."""
    reader = _open_reader(Path(path))
    try:
        run = _new_run(reader)
        _read(run, lambda vid, msg: run.plans.setdefault(vid, []).append(msg))
        for plans in run.plans.values():
            plans.sort(key=lambda m: m.k)
        return run
    except BaseException:
        reader.close()
        raise


@dataclass(frozen=True)
class AssessedLog:
    """What :func:`assess_log` gives: the log's assessment without its plans."""

    path: Path
    scenario: Scenario | None
    params: Params | None
    metadata_note: str  # why scenario/params are missing; "" when both are there
    truncated: bool
    assessment: Assessment
    dropped: dict[str, int]  # RunLog.dropped_counts()
    events: tuple[EventMessage, ...]
    lacks: dict[str, int]  # RunLog.lacks()
    parts: int  # parts of the split set read (1: one file)


def assess_log(path: str | os.PathLike[str],
               price_point: PricePoint | None = None) -> AssessedLog:
    """``open_log(path).assessment(price_point)`` in memory that does not grow with the run:
    a CAV's plans are held only until its exit plan is read (the log is in sim-time order),
    then only its trip and findings (``AssessmentBuilder``); relayed copies are not read.
    The same assessment and dropped counts as ``open_log`` (tested). A plan of a CAV after
    its exit plan (only in a broken or forged log) has that CAV's plans read again at the
    end, from its own topic, so the result stays the same."""
    reader = _open_reader(Path(path))
    try:
        run = _new_run(reader)
        builder = AssessmentBuilder(run.params or Params())
        pending: dict[str, list[PlanMessage]] = {}
        done: set[str] = set()
        reopened: set[str] = set()
        last: dict[str, tuple[int, str]] = {}  # vid -> (k, status) of its highest k

        def add_plan(vid: str, msg: PlanMessage) -> None:
            if vid not in last or msg.k > last[vid][0]:
                last[vid] = (msg.k, msg.status)
            if vid in done:
                reopened.add(vid)
                return
            plans = pending.setdefault(vid, [])
            plans.append(msg)
            if msg.status == STATUS_EXIT:
                plans.sort(key=lambda m: m.k)
                builder.add(vid, pending.pop(vid))
                done.add(vid)

        _read(run, add_plan, relays=False)
        for vid, plans in pending.items():
            plans.sort(key=lambda m: m.k)
            builder.add(vid, plans)
        if reopened:  # every plan of these CAVs again, from their own topics
            again = _new_run(reader)
            plans_again: dict[str, list[PlanMessage]] = {}
            _read(again, lambda vid, msg: plans_again.setdefault(vid, []).append(msg)
                  if vid in reopened else None, relays=False)
            for vid in sorted(reopened):
                builder.add(vid, sorted(plans_again.get(vid, []), key=lambda m: m.k))
        point = price_point or price(OCT_2022)
        assessment = builder.finish(scenario=run.scenario, price=point,
                                    undecodable=run.undecodable,
                                    duplicate_plans=run.duplicates,
                                    assigned_orders=run.assigned_orders or None)
        return AssessedLog(run.path, run.scenario, run.params, run.metadata_note,
                           reader.truncated, assessment, run.dropped_counts(),
                           tuple(run.events), _lacks(run, last), len(run.parts))
    finally:
        reader.close()


def recorded_run_id(reader: LogReader) -> str:
    """The run id the log was recorded under: the recorder's ``recording`` record, else the
    one ``sf/<run_id>/`` prefix of its topics (LogError if there is none or several)."""
    rid = reader.metadata().get(META_RECORDING, {}).get("run_id")
    if rid:
        return rid
    ids = {s[0] for s in map(split_topic, reader.topics()) if s is not None}
    if len(ids) != 1:
        raise LogError(f"{reader.path}: cannot tell the run id of the log "
                       f"(prefixes found: {sorted(ids) or 'none'})")
    return ids.pop()


def recorded_mode(reader: LogReader) -> str | None:
    """The recorder's time mode (``sim`` or ``wall``; ``signalfree run --realtime`` records
    ``wall``), from the ``recording`` or ``params`` record; None if neither says."""
    md = reader.metadata()
    mode = md.get(META_RECORDING, {}).get("mode")
    if mode is None:
        try:
            mode = metadata_values(md.get(META_PARAMS, {})).get("mode")
        except LogError:
            mode = None
    return mode if isinstance(mode, str) else None
