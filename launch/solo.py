"""``signalfree solo``: one CAV alone through the control and merging zones, no network.

Runs :func:`signalfree.vehicle_agent.controller.run_solo` and prints what the trip measured:
travel time, fuel, electric energy, SOC change, its cost in pence at one price period
(``launch/analysis/prices.py``, ``launch/analysis/cost.py``), how tight the relaxation was, and solve statistics.

Use::

    signalfree solo --type shev --v0 5                 # human-readable summary
    signalfree solo --type bev --v0 12 --json          # exactly one JSON object on stdout
    signalfree solo --type cv --v0 8 --price 2021-10 --params mine.toml --plain
    signalfree solo --type shev --v0 5 --scenario examples/scenario.toml --set road.t_delta_s=2
    signalfree solo --print-config [--params mine.toml]   # the full parameters, as JSON

The parameters are resolved as for every command (``launch/configuration.py``): the defaults,
then ``--params FILE.toml`` (overrides in the layout of ``Params.to_dict()``: tables ``road``,
``body``, ``shev``, ``cv``, ``bev``, ``weights``, ``solver``), then the ``[params]`` of
``--scenario FILE.toml``, then each ``--set GROUP.KEY=VALUE``; an unknown key is an error that
names it and its file (exit 2). ``--print-config`` prints them with the origin of every value
(and the scenario, when ``--scenario`` is given). ``--plain`` solves through ``problem.solve``
instead of the Clarabel fast path. The exit code is 0 once the trip is done, whatever its solve
statuses (a fallback is a status, reported in ``status_counts``, not a failure).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from signalfree.common.errors import ConfigError
from signalfree.common.params import Params
from signalfree.common.vocabulary import VEHICLE_TYPES
from signalfree.launch.analysis.prices import OCT_2022
from signalfree.launch.configuration import add_arguments as add_configuration
from signalfree.launch.configuration import from_args

# Keys every --json object has (tests and scripts rely on them).
JSON_KEYS = ("vtype", "v0", "travel_time_s", "fuel_g", "elec_J", "soc_start", "soc_end",
             "v_exit", "max_relax_gap", "max_applied_relax_gap", "max_step_time_error_s",
             "solve_ms_p50", "solve_ms_p99", "status_counts", "cost_pence", "price_period")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--type", dest="vtype", choices=VEHICLE_TYPES,
                        help="vehicle type (required unless --print-config)")
    parser.add_argument("--v0", type=float, metavar="V",
                        help="speed at the control-zone entry [m/s], in [v_min, v_max] "
                             "(required unless --print-config)")
    parser.add_argument("--json", action="store_true",
                        help="print exactly one JSON object instead of the summary")
    parser.add_argument("--price", default=OCT_2022, metavar="PERIOD",
                        help=f"price period of the trip cost (default {OCT_2022})")
    parser.add_argument("--prices", type=Path, default=None, metavar="CSV",
                        help="price series to use instead of the packaged one")
    add_configuration(parser, traffic=False,
                      scenario_help="take the [params] of this scenario file (over --params)")
    parser.add_argument("--plain", action="store_true",
                        help="plain cvxpy solve path instead of the Clarabel fast path")
    parser.add_argument("--print-config", action="store_true",
                        help="print the full parameters (and where each value came from) as "
                             "JSON and exit")


def check_v0(v0: float, params: Params) -> float:
    lo, hi = params.road.v_min_mps, params.road.v_max_mps
    if not (math.isfinite(v0) and lo <= v0 <= hi):
        raise ConfigError(f"--v0 {v0:g} m/s is outside [v_min, v_max] = [{lo:g}, {hi:g}] m/s")
    return v0


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def command(args: argparse.Namespace) -> int:
    configuration = from_args(args, traffic=False)
    params = configuration.params
    if args.print_config:
        print(json.dumps(configuration.to_dict(), indent=2))
        return 0
    missing = [flag for flag, value in (("--type", args.vtype), ("--v0", args.v0))
               if value is None]
    if missing:
        raise ConfigError(f"solo needs {' and '.join(missing)} (or --print-config)")
    v0 = check_v0(args.v0, params)

    from signalfree.launch.analysis.cost import CostModel, shev_energy_per_soc_j, trip_cost
    from signalfree.launch.analysis.prices import load_prices, price

    # Resolve the price before the (seconds-long) trip, so a bad period fails at once.
    point = price(args.price, load_prices(args.prices) if args.prices is not None else None)

    from signalfree.vehicle_agent.controller import run_solo

    report = run_solo(args.vtype, v0, params, fast=not args.plain)
    model = CostModel(shev_marginal_fuel_g_per_kj=params.shev.fuel_g_per_kj)
    cost = trip_cost(report.vtype, report.fuel_g, report.elec_J, report.soc_start,
                     report.soc_end, point, model,
                     shev_battery_energy_per_soc_j=shev_energy_per_soc_j(params.shev))

    soc_change = (None if report.soc_start is None or report.soc_end is None
                  else report.soc_end - report.soc_start)
    out: dict[str, Any] = {
        "vtype": report.vtype,
        "v0": report.v0_mps,
        "travel_time_s": report.travel_time_s,
        "fuel_g": report.fuel_g,
        "elec_J": report.elec_J,
        "soc_start": report.soc_start,
        "soc_end": report.soc_end,
        "soc_change": soc_change,
        "v_exit": report.v_exit,
        "v_exit_required": params.road.v_exit_mps,
        "max_relax_gap": report.max_relax_gap,
        "max_applied_relax_gap": report.max_applied_relax_gap,
        "max_step_time_error_s": report.max_step_time_error_s,
        "solve_ms_p50": report.solve_ms_p50,
        "solve_ms_p99": report.solve_ms_p99,
        "steps": len(report.solve_ms),
        "status_counts": dict(sorted(report.status_counts.items())),
        "clipped_steps": report.clipped_steps,
        "solver_path": "plain" if args.plain else "fast",
        "cost_pence": cost.pence_total,
        "cost_pence_fuel": cost.pence_fuel,
        "cost_pence_elec": cost.pence_elec,
        "cost_pence_soc_corrected": cost.pence_total_soc_corrected,
        "price_period": point.period,
        "price_kind": point.kind,
    }
    out = {k: _finite_or_none(v) for k, v in out.items()}
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(summary(out, point.label))
    return 0


def summary(r: dict[str, Any], price_label: str) -> str:
    """The human-readable form of the ``--json`` object."""
    def num(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"signalfree solo: {r['vtype']}, v0 = {r['v0']:g} m/s, {r['steps']} steps "
        f"({r['solver_path']} solve path)",
        "trip",
        f"  travel time                {num(r['travel_time_s'], '.3f')} s",
        f"  exit speed                 {num(r['v_exit'], '.4f')} m/s "
        f"(required {r['v_exit_required']:g})",
        f"  fuel                       {num(r['fuel_g'], '.4f')} g",
        f"  electric energy            {num(r['elec_J'], '.0f')} J",
    ]
    if r["soc_start"] is not None:
        lines.append(f"  SOC                        {r['soc_start']:.4f} -> {r['soc_end']:.4f} "
                     f"(change {r['soc_change']:+.5f})")
    else:
        lines.append("  SOC                        n/a (no traction battery)")
    cost = f"  trip cost                  {num(r['cost_pence'], '.4f')} p at {price_label} " \
           f"({r['price_period']}, {r['price_kind']})"
    lines.append(cost)
    if r["vtype"] == "shev":
        lines.append(f"  trip cost, SOC-corrected   {num(r['cost_pence_soc_corrected'], '.4f')} p "
                     "(the fuel that restores the SOC change)")
    statuses = ", ".join(f"{k} {v}" for k, v in r["status_counts"].items()) or "none"
    lines += [
        "relaxation tightness",
        f"  max relax gap, every plan  {num(r['max_relax_gap'], '.3e')}",
        f"  max relax gap, applied     {num(r['max_applied_relax_gap'], '.3e')}",
        f"  max |planned - applied| dt {num(r['max_step_time_error_s'], '.3e')} s",
        "solver",
        f"  solve time p50 / p99       {num(r['solve_ms_p50'], '.2f')} / "
        f"{num(r['solve_ms_p99'], '.2f')} ms",
        f"  statuses                   {statuses}",
    ]
    if r["clipped_steps"]:
        lines.append(f"  plant-clipped inputs       {r['clipped_steps']} step(s)")
    return "\n".join(lines)
