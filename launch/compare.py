"""Crossing-order policies side by side on the same arrivals, against the conflict-free floor.

Each row is one in-process deterministic run (``launch/inprocess.py``) judged by the one
assessment (``launch/analysis/assessment.py``): travel time = exit from the merging zone −
arrival at the control zone, entry delays included, over completed trips.

The **conflict-free floor** is measured, not computed: the same arrivals are run twice more
under FIFO, once with only the N/S CAVs and once with only the E/W CAVs (each axis alone, so
no CAV ever waits for a crossing one; the lane and opposite rules still hold), and the floor
is the mean travel time over the two runs' trips together. The **solo** row is each CAV alone on
an empty road (``signalfree solo``: same type and entry speed, no entry delay); the
``control delay`` column is a row's mean travel time minus the solo mean (issue 9's measure).
Every row also says its **stops** per vehicle (``analysis/trips.count_stops``: the speed
falling below 0.5 m/s before the vehicle leaves the merging zone) and its **throughput**
(completed trips / (last exit − first arrival), in veh/h).

Every row is built by :func:`make_row` from one :class:`Crossing` per vehicle (arrival, exit,
stops), and every table by :func:`format_table`; ``signalfree baseline`` (``launch/baseline.py``)
builds its rows the same way. A row may carry ``extra`` columns (name -> value), printed after
the others (the hook of ``launch/baseline.py`` for scores of a log's CV trajectories).

The **signalised baseline** rows (SUMO actuated and static signals, ``launch/sumo_baseline.py``)
are added when SUMO is installed (``pip install 'signalfree[sumo]'``); ``signalfree compare
--sumo`` requires them (exit 2 with the install hint if SUMO is missing).

Use::

    rows = compare(scenario, params, orders=("fifo", "mindelay"))
    print(format_table(rows))

or ``signalfree compare [--scenario FILE | --vehicles N --rate R --seed S --fleet F]
[--orders fifo,mindelay] [--entry-rules delay,plan] [--sumo | --no-sumo] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from signalfree.common.params import Params
from signalfree.common.scenario import ENTRY_RULES, Scenario, with_entry_rule
from signalfree.coordinator.ordering import DEFAULT_ORDER, ORDER_POLICIES
from signalfree.launch.analysis.assessment import Assessment, assess
from signalfree.launch.analysis.trips import count_stops

AXES = ("NS", "EW")


@dataclass(frozen=True)
class Row:
    name: str  # "signalfree fifo", "floor (each axis alone)", ...
    n: int  # completed trips
    mean_s: float | None  # mean travel time [s]
    p95_s: float | None  # 95th percentile of travel time [s]
    violations: int | None  # safety violations (None: not judged, e.g. SUMO)
    reordered: int | None = None  # arrivals placed ahead of FIFO's place
    decision_cpu_p99_ms: float | None = None  # CPU time of the order decision per arrival
    stops_per_veh: float | None = None  # mean stops per completed trip
    throughput_veh_h: float | None = None  # completed / (last exit − first arrival) [veh/h]
    extra: Mapping[str, float | None] = field(default_factory=dict)  # more columns, by name

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["extra"] = dict(self.extra)
        return d


@dataclass(frozen=True)
class Crossing:
    """One completed trip as a row counts it."""

    arrival_s: float  # reached s = 0 [s]
    exit_s: float  # left the merging zone [s]
    stops: int | None = None  # None: not known

    @property
    def travel_s(self) -> float:
        return self.exit_s - self.arrival_s


def make_row(name: str, crossings: Sequence[Crossing], *, violations: int | None = None,
             reordered: int | None = None, decision_cpu_s: Sequence[float] | None = None,
             extra: Mapping[str, float | None] | None = None) -> Row:
    """The row of ``crossings`` (completed trips): every table's figures come from here."""
    times = [c.travel_s for c in crossings]
    mean, p95 = _stats(times)
    stops = [c.stops for c in crossings]
    span = (max(c.exit_s for c in crossings) - min(c.arrival_s for c in crossings)
            if crossings else 0.0)
    return Row(name, len(crossings), mean, p95, violations, reordered,
               float(np.percentile(decision_cpu_s, 99)) * 1e3 if decision_cpu_s else None,
               float(np.mean(stops)) if stops and None not in stops else None,
               len(crossings) / span * 3600.0 if span > 0 else None, dict(extra or {}))


def crossings_of(a: Assessment) -> list[Crossing]:
    """The completed trips of an assessment, with their stops on the applied speeds."""
    return [Crossing(t.arrival_s, t.exit_s, count_stops(a.trips[vid].v_mps))
            for vid, t in a.travel.items()]


def _stats(times: Sequence[float]) -> tuple[float | None, float | None]:
    if not len(times):
        return None, None
    return float(np.mean(times)), float(np.percentile(times, 95))


def axis_scenario(scenario: Scenario, axis: str) -> Scenario:
    """The CAVs of ``scenario`` on one axis ("NS" or "EW"), same arrivals and admissions."""
    return dataclasses.replace(
        scenario, vehicles=tuple(v for v in scenario.vehicles if v.direction in axis))


def _run(scenario: Scenario, params: Params, order: str = DEFAULT_ORDER):
    # imported here: a command module imports no cvxpy at its top (launch/cli.py)
    from signalfree.launch.inprocess import run_inprocess

    return run_inprocess(scenario, params, order=order)


def _suffix(scenario: Scenario) -> str:
    """How a row names its entry rule: nothing for the paper's ("delay")."""
    return "" if scenario.entry_rule == "delay" else f", {scenario.entry_rule} entry"


def policy_row(scenario: Scenario, params: Params, order: str = DEFAULT_ORDER) -> Row:
    r = _run(scenario, params, order=order)
    a = assess(r.plans, params, scenario=scenario)
    return make_row(f"signalfree {order}{_suffix(scenario)}", crossings_of(a),
                    violations=len(a.verdict.violations),
                    reordered=r.ordering.get("reordered", 0),
                    decision_cpu_s=r.ordering.get("decision_cpu_s"))


def floor_row(scenario: Scenario, params: Params) -> Row:
    crossings: list[Crossing] = []
    violations = 0
    for axis in AXES:
        sub = axis_scenario(scenario, axis)
        if not sub.vehicles:
            continue
        r = _run(sub, params)
        a = assess(r.plans, params, scenario=sub)
        crossings += crossings_of(a)
        violations += len(a.verdict.violations)
    return make_row(f"floor (each axis alone){_suffix(scenario)}", crossings,
                    violations=violations)


def sumo_rows(scenario: Scenario, params: Params) -> list[Row]:
    """SUMO with an actuated and a static signal on the same arrivals (needs SUMO)."""
    from signalfree.launch.sumo_baseline import SIGNAL_TYPES, run_sumo

    arrival = {v.vid: v.arrival_s for v in scenario.vehicles}
    rows = []
    for signal in SIGNAL_TYPES:
        res = run_sumo(scenario, params, signal)
        rows.append(make_row(f"SUMO {signal} signal",
                             [Crossing(arrival[vid], res.exit_s[vid], res.stops[vid])
                              for vid in res.travel_s]))
    return rows


def solo_row(scenario: Scenario, params: Params) -> Row:
    from signalfree.vehicle_agent.controller import run_solo

    cache: dict[tuple[str, float], float] = {}
    crossings = []
    for v in scenario.vehicles:
        key = (v.vtype, v.v0_mps)
        if key not in cache:
            cache[key] = run_solo(v.vtype, v.v0_mps, params).travel_time_s
        crossings.append(Crossing(v.arrival_s, v.arrival_s + cache[key]))
    row = make_row("solo (each CAV alone)", crossings)
    return dataclasses.replace(row, throughput_veh_h=None)  # alone: no makespan to speak of


def compare(scenario: Scenario, params: Params, *,
            orders: Sequence[str] = ORDER_POLICIES, sumo: bool | None = None,
            entry_rules: Sequence[str] | None = None) -> list[Row]:
    """One row per policy and the floor for each entry rule (``entry_rules``, default the
    scenario's own; the same arrivals re-admitted under each, ``with_entry_rule``), then
    solo, then SUMO's (``sumo``: None = if installed)."""
    from signalfree.launch.sumo_baseline import available

    rows = []
    for rule in entry_rules or (scenario.entry_rule,):
        sc = with_entry_rule(scenario, rule, params.road, params.body)
        rows += [policy_row(sc, params, o) for o in orders] + [floor_row(sc, params)]
    rows.append(solo_row(scenario, params))
    if sumo or (sumo is None and available()):
        rows += sumo_rows(scenario, params)
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    from signalfree.launch.configuration import add_arguments as add_configuration

    add_configuration(p)  # --params --scenario --set --vehicles --rate --seed --fleet
    p.add_argument("--orders", default=",".join(ORDER_POLICIES),
                   help="comma-separated crossing-order policies (default: %(default)s)")
    p.add_argument("--entry-rules", metavar="RULES",
                   help="comma-separated entry rules, each on the same arrivals (of "
                        f"{', '.join(ENTRY_RULES)}; default: the scenario's own)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--sumo", action="store_true", default=None,
                       help="require the SUMO rows (default: add them if SUMO is installed)")
    group.add_argument("--no-sumo", dest="sumo", action="store_false")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")


def command(args: argparse.Namespace) -> int:
    from signalfree.common.errors import ConfigError
    from signalfree.launch.configuration import from_args

    orders = [o.strip() for o in args.orders.split(",") if o.strip()]
    bad = [o for o in orders if o not in ORDER_POLICIES]
    if bad or not orders:
        raise ConfigError(f"unknown crossing-order policy {', '.join(bad) or '(none)'}; "
                          f"choose from {', '.join(ORDER_POLICIES)}")
    rules = [r.strip() for r in (args.entry_rules or "").split(",") if r.strip()] or None
    bad = [r for r in rules or () if r not in ENTRY_RULES]
    if bad:
        raise ConfigError(f"unknown entry rule {', '.join(bad)}; choose from "
                          f"{', '.join(ENTRY_RULES)}")
    if args.sumo:
        from signalfree.launch.sumo_baseline import find_binary

        find_binary("sumo")
        find_binary("netconvert")
    configuration = from_args(args)
    rows = compare(configuration.scenario, configuration.params, orders=orders, sumo=args.sumo,
                   entry_rules=rules)
    if args.json:
        print(json.dumps([r.to_dict() for r in rows], indent=2))
    else:
        print(format_table(rows))
    return 0


def format_table(rows: Sequence[Row], floor: float | None = None) -> str:
    """A plain-text table; ``floor`` (default: the floor row's mean) gives the gap column, the
    solo row's mean the control-delay column; the rows' ``extra`` columns come last."""
    if floor is None:
        floor = next((r.mean_s for r in rows if r.name.startswith("floor")), None)
    solo = next((r.mean_s for r in rows if r.name.startswith("solo")), None)
    extra = list(dict.fromkeys(k for r in rows for k in r.extra))
    width = max([36, *(len(r.name) + 1 for r in rows)])

    def f(x, spec=".2f"):
        return "-" if x is None else format(x, spec)

    header = (f"{'':{width}} {'trips':>5} {'mean [s]':>9} {'p95 [s]':>8} {'gap to floor':>12} "
              f"{'control delay':>13} {'stops/veh':>9} {'veh/h':>6} "
              f"{'violations':>10} {'reordered':>9} {'order CPU p99 [ms]':>18}"
              + "".join(f" {k:>12}" for k in extra))
    lines = [header]
    for r in rows:
        gap = None if floor is None or r.mean_s is None else r.mean_s - floor
        delay = None if solo is None or r.mean_s is None else r.mean_s - solo
        lines.append(f"{r.name:{width}} {r.n:>5} {f(r.mean_s):>9} {f(r.p95_s):>8} "
                     f"{f(gap, '+.2f'):>12} {f(delay, '.2f'):>13} {f(r.stops_per_veh):>9} "
                     f"{f(r.throughput_veh_h, '.0f'):>6} {f(r.violations, 'd'):>10} "
                     f"{f(r.reordered, 'd'):>9} {f(r.decision_cpu_p99_ms, '.3f'):>18}"
                     + "".join(f" {f(r.extra.get(k), '.3g'):>12}" for k in extra))
    return "\n".join(lines)
