"""Opening a run log for the log commands (``info``, ``export``, ``audit``, ``replay``, ...).

One function, :func:`open_log`, reads a signalfree MCAP log (complete or truncated) once and
gives a :class:`RunLog`: the reader, every CAV's plan messages, its trips and the scenario and
parameters the run was made with. Commands raise nothing of their own for bad input: the
errors below reach ``cli.main``, which prints ``Type: message`` and exits 2.

Use::

    from signalfree.launch.logs import open_log

    with open_log("run.mcap") as run:
        run.truncated               # True: no valid footer; only the complete chunks are here
        run.reader                  # the open common.recording.LogReader (messages(), topics())
        run.plans["v03"]            # [PlanMessage, ...] of v03's own plan topic, sorted by k
        run.trips["v03"]            # common.summary.Trip; the dict is in crossing order
        run.scenario, run.params    # Scenario and Params from the log's metadata, or None
        run.road                    # params.road, or the defaults when the log has no params
        run.undecodable             # plan-topic payloads that did not decode (skipped)
        run.duplicates              # repeated (vid, k) plans (the first one is kept)
        run.metadata_note           # why scenario/params are None ("" when they are there)
        run.start_ns, run.end_ns    # first and last log_time [ns] (None for an empty log)
        run.plan_topics["v03"]      # 'sf/<run_id>/cav/v03/plan': the topic its plans came on
        run.software()              # {"version": ..., "schema_version": ...} of the writer
        run.path                    # the Path opened

    recorded_run_id(reader)         # the run id a log was recorded under
    recorded_mode(reader)           # 'sim' or 'wall' (None if the log does not say)
    split_topic("sf/r1/cav/v03/plan")   # ('r1', 'cav/v03/plan')

Errors: a missing or unreadable file is a ``ConfigError``; a file that is not MCAP a
``NotALogError``; a log, or a plan message, of a newer message schema a
``SchemaVersionError`` (both ``LogError``).

Plans are taken from the topics ``.../cav/<vid>/plan`` only (relayed copies on
``.../cav/<vid>/relay`` are not counted again), and the vid is the topic's. A payload there
that does not decode, is not a plan, or names another vid is skipped and counted in
``undecodable``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from signalfree.common.errors import (
    ConfigError,
    LogError,
    MessageError,
    SchemaVersionError,
)
from signalfree.common.keys import ROOT, vid_of
from signalfree.common.messages import SCHEMA_VERSION, PlanMessage, decode_message
from signalfree.common.params import Params, RoadParams
from signalfree.common.recording import (
    META_PARAMS,
    META_SCENARIO,
    LogReader,
    metadata_values,
)
from signalfree.common.run_metadata import load_run
from signalfree.common.scenario import Scenario
from signalfree.common.summary import Trip, trips_from_plans

PLAN_SUFFIX = "plan"
META_RECORDING = "recording"  # launch.recorder's record (run_id, mode); not imported: zenoh


def plan_vid(topic: str) -> str | None:
    """The vid of a CAV's own plan topic ``.../cav/<vid>/plan``, else None."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[-1] == PLAN_SUFFIX and parts[-3] == "cav":
        return vid_of(topic)
    return None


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
    start_ns: int | None = None
    end_ns: int | None = None
    plan_topics: dict[str, str] = field(default_factory=dict)  # vid -> topic

    @property
    def truncated(self) -> bool:
        return self.reader.truncated

    @property
    def road(self) -> RoadParams:
        """The run's road parameters (the defaults if the log has no ``params`` record)."""
        return (self.params or Params()).road

    @cached_property
    def trips(self) -> dict[str, Trip]:
        """vid -> Trip, in crossing order (then vid)."""
        trips = trips_from_plans(self.plans)
        return dict(sorted(trips.items(), key=lambda kv: (kv[1].order, kv[0])))

    def software(self) -> dict[str, Any]:
        """``version`` and ``schema_version`` of the software that wrote the log (or None)."""
        rec = self.reader.metadata().get("signalfree", {})
        return {"version": rec.get("version"), "schema_version": self.reader.schema_version()}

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


def open_log(path: str | os.PathLike[str]) -> RunLog:
    """Read the log at ``path`` (see the module docstring for what it gives and raises)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: no such file")
    if path.is_dir():
        raise ConfigError(f"{path} is a directory, not a log")
    try:
        reader = LogReader(path)
    except LogError as exc:
        if type(exc) is LogError:  # an OSError underneath: unreadable, not "not a log"
            raise ConfigError(str(exc)) from exc
        raise
    try:
        version = reader.schema_version()
        if version is not None and version > SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{path} was written with message schema {version}; this software reads "
                f"{SCHEMA_VERSION}")
        scenario, params, note = _load_metadata(reader.metadata())
        run = RunLog(path, reader, {}, scenario, params, note)
        seen: dict[str, set[int]] = {}
        for rec in reader.messages():
            if run.start_ns is None:
                run.start_ns = rec.log_time_ns
            run.end_ns = rec.log_time_ns  # messages() is in log-time order
            vid = plan_vid(rec.topic)
            if vid is None:
                continue
            run.plan_topics.setdefault(vid, rec.topic)
            try:
                msg = decode_message(rec.payload)
            except SchemaVersionError as exc:
                raise SchemaVersionError(f"{path}: {rec.topic}: {exc}") from exc
            except MessageError:
                run.undecodable += 1
                continue
            if not isinstance(msg, PlanMessage) or msg.vid != vid:
                run.undecodable += 1
                continue
            ks = seen.setdefault(vid, set())
            if msg.k in ks:
                run.duplicates += 1
                continue
            ks.add(msg.k)
            run.plans.setdefault(vid, []).append(msg)
        for plans in run.plans.values():
            plans.sort(key=lambda m: m.k)
        return run
    except BaseException:
        reader.close()
        raise


def split_topic(topic: str) -> tuple[str, str] | None:
    """(run id, key without the run prefix) of ``sf/<run_id>/...``, else None."""
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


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
