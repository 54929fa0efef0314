"""``signalfree baseline LOG``: SUMO's signals and the conflict-free floor on a log's arrivals.

The log's own scenario (arrival times, lanes, entry speeds, vehicle types) and parameters
(the geometry L, S and everything else) are read from its metadata (``open_log``); nothing
is sampled. One table, built by ``launch/compare.py`` (``make_row``, ``format_table``), with:

- **signalfree ORDER (this log)**: the recorded run itself, judged by the one assessment
  (ORDER is the crossing-order policy the log records, ``fifo`` if it says none);
- **floor (each axis alone)**: in-process FIFO runs of the log's arrivals, one axis at a time
  (``compare.floor_row``);
- **solo (each CAV alone)**: every CAV alone on an empty road (the control-delay column);
- **SUMO actuated / static signal** on the same arrivals (``launch/sumo_baseline.py``, the
  network built by netconvert from the log's L and S).

Columns: trips, mean and p95 travel time (arrival to leaving the merging zone, entry delays
included), gap to the floor, control delay, stops per vehicle, throughput, violations.

**CV scores.** :data:`CV_SCORERS` is the hook for scores of the log's CV trajectories (an
outside fuel model such as HBEFA): each scorer is a function ``scorer(cv_trips) ->
{column: value}`` given :func:`cv_trips` (vid -> ``analysis/trips.Trip`` of every completed
CV trip); its columns are added to the log's row (``Row.extra``) and printed after the
others. The one there is ``launch/hbefa.py``'s: the mean fuel per CV trip by the run's own
CV model beside SUMO's HBEFA Euro 6 petrol car over the same speed profiles (an outside check
of the CV model, ``docs/models.md`` §3.1).

Bad input, one line and exit 2: SUMO not installed (``pip install 'signalfree[sumo]'``), a
log without its ``scenario`` and ``params`` metadata, a log that is not a log.

Use::

    signalfree baseline run.mcap [--json]
    rows = baseline(open_log("run.mcap"))       # [compare.Row, ...]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

from signalfree.common.errors import ConfigError
from signalfree.common.vocabulary import VehicleType

if TYPE_CHECKING:
    from signalfree.launch.analysis.trips import Trip
    from signalfree.launch.compare import Row
    from signalfree.launch.logs import RunLog

CvScorer = Callable[[Mapping[str, "Trip"]], Mapping[str, float | None]]
def _hbefa_columns(cv_trips: Mapping[str, Trip]) -> Mapping[str, float | None]:
    from signalfree.launch.hbefa import cv_fuel_columns

    return cv_fuel_columns(cv_trips)


CV_SCORERS: tuple[CvScorer, ...] = (_hbefa_columns,)


def cv_trips(log: RunLog) -> dict[str, Trip]:
    """vid -> Trip of every completed CV trip of the log (what a CV scorer is given)."""
    return {vid: t for vid, t in log.trips.items() if t.vtype == VehicleType.CV and t.complete}


def recorded_order(log: RunLog) -> str:
    """The crossing-order policy the log records (``order`` of its params record)."""
    from signalfree.coordinator.ordering import DEFAULT_ORDER
    from signalfree.launch.recording import META_PARAMS, metadata_values

    record = log.reader.metadata().get(META_PARAMS, {})
    return str(metadata_values(record).get("order") or DEFAULT_ORDER)


def log_row(log: RunLog, cv_scorers: Sequence[CvScorer] = CV_SCORERS) -> Row:
    """The row of the recorded run itself (with the CV scorers' columns)."""
    from signalfree.launch.compare import crossings_of, make_row

    a = log.assessment()
    extra: dict[str, float | None] = {}
    if cv_scorers:
        cvs = cv_trips(log)
        for scorer in cv_scorers:
            extra.update(scorer(cvs))
    return make_row(f"signalfree {recorded_order(log)} (this log)", crossings_of(a),
                    violations=len(a.verdict.violations), extra=extra)


def baseline(log: RunLog, *, cv_scorers: Sequence[CvScorer] = CV_SCORERS) -> list[Row]:
    """The log's row, the floor, solo, SUMO actuated and static on the log's arrivals."""
    from signalfree.launch.compare import floor_row, solo_row, sumo_rows

    if log.scenario is None or log.params is None:
        raise ConfigError(f"{log.path}: signalfree baseline needs the log's scenario and "
                          f"params metadata ({log.metadata_note})")
    return [log_row(log, cv_scorers), floor_row(log.scenario, log.params),
            solo_row(log.scenario, log.params), *sumo_rows(log.scenario, log.params)]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="a signalfree MCAP log (or the first part of a split set)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")


def command(args: argparse.Namespace) -> int:
    from signalfree.launch.compare import format_table
    from signalfree.launch.logs import open_log
    from signalfree.launch.sumo_baseline import find_binary

    find_binary("sumo")  # SUMO missing: the install hint, before any work
    find_binary("netconvert")
    with open_log(args.log) as log:
        rows = baseline(log)
    if args.json:
        print(json.dumps([r.to_dict() for r in rows], indent=2))
    else:
        print(format_table(rows))
    return 0
