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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from signalfree.common.params import Params
from signalfree.common.scenario import ENTRY_RULES, Scenario, with_entry_rule
from signalfree.coordinator.ordering import DEFAULT_ORDER, ORDER_POLICIES
from signalfree.launch.analysis.assessment import assess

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

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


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
    mean, p95 = _stats([t.total_s for t in a.travel.values()])
    cpu = r.ordering.get("decision_cpu_s")
    return Row(f"signalfree {order}{_suffix(scenario)}", len(a.travel), mean, p95,
               len(a.verdict.violations),
               r.ordering.get("reordered", 0),
               float(np.percentile(cpu, 99)) * 1e3 if cpu else None)


def floor_row(scenario: Scenario, params: Params) -> Row:
    times: list[float] = []
    violations = 0
    for axis in AXES:
        sub = axis_scenario(scenario, axis)
        if not sub.vehicles:
            continue
        r = _run(sub, params)
        a = assess(r.plans, params, scenario=sub)
        times += [t.total_s for t in a.travel.values()]
        violations += len(a.verdict.violations)
    mean, p95 = _stats(times)
    return Row(f"floor (each axis alone){_suffix(scenario)}", len(times), mean, p95, violations)


def sumo_rows(scenario: Scenario, params: Params) -> list[Row]:
    """SUMO with an actuated and a static signal on the same arrivals (needs SUMO)."""
    from signalfree.launch.sumo_baseline import SIGNAL_TYPES, run_sumo

    rows = []
    for signal in SIGNAL_TYPES:
        res = run_sumo(scenario, params, signal)
        mean, p95 = _stats(list(res.travel_s.values()))
        rows.append(Row(f"SUMO {signal} signal", len(res.travel_s), mean, p95, None))
    return rows


def solo_row(scenario: Scenario, params: Params) -> Row:
    from signalfree.vehicle_agent.controller import run_solo

    cache: dict[tuple[str, float], float] = {}
    times = []
    for v in scenario.vehicles:
        key = (v.vtype, v.v0_mps)
        if key not in cache:
            cache[key] = run_solo(v.vtype, v.v0_mps, params).travel_time_s
        times.append(cache[key])
    mean, p95 = _stats(times)
    return Row("solo (each CAV alone)", len(times), mean, p95, None)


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
    solo row's mean the control-delay column."""
    if floor is None:
        floor = next((r.mean_s for r in rows if r.name.startswith("floor")), None)
    solo = next((r.mean_s for r in rows if r.name.startswith("solo")), None)

    def f(x, spec=".2f"):
        return "-" if x is None else format(x, spec)

    header = (f"{'':36} {'trips':>5} {'mean [s]':>9} {'p95 [s]':>8} {'gap to floor':>12} "
              f"{'control delay':>13} "
              f"{'violations':>10} {'reordered':>9} {'order CPU p99 [ms]':>18}")
    lines = [header]
    for r in rows:
        gap = None if floor is None or r.mean_s is None else r.mean_s - floor
        delay = None if solo is None or r.mean_s is None else r.mean_s - solo
        lines.append(f"{r.name:36} {r.n:>5} {f(r.mean_s):>9} {f(r.p95_s):>8} "
                     f"{f(gap, '+.2f'):>12} {f(delay, '.2f'):>13} {f(r.violations, 'd'):>10} "
                     f"{f(r.reordered, 'd'):>9} {f(r.decision_cpu_p99_ms, '.3f'):>18}")
    return "\n".join(lines)
