"""What a run measured, from its plan messages alone: the summary of ``signalfree run``.

Everything here is computed from the messages the agents published (live, or read back from an
MCAP log), so a live run, an in-process run and a log give the same summary.

Use::

    trips = trips_from_plans(plans_by_vid)          # {vid: [PlanMessage k=0..80]}
    summary = summarise(trips, scenario, params, price=price(OCT_2022))
    summary["safety"]["ok"], summary["mean_travel_time_s"]
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from signalfree.common.cost import CostModel, fleet_mean_cost, shev_energy_per_soc_j, trip_cost
from signalfree.common.messages import STATUS_EXIT, PlanMessage
from signalfree.common.params import Params
from signalfree.common.prices import PricePoint
from signalfree.common.safety import Trajectory, check


@dataclass(frozen=True)
class Trip:
    """One CAV's applied trajectory and consumption, from its plan messages."""

    vid: str
    vtype: str
    direction: str
    order: int
    k: np.ndarray
    t_s: np.ndarray
    v_mps: np.ndarray
    soc: np.ndarray | None
    fuel_g: float
    elec_J: float
    complete: bool  # reached L+S (an exit message)
    solve_ms: tuple[float, ...]
    statuses: tuple[str, ...]
    max_relax_gap: float
    max_slack_s: float
    max_step_time_error_s: float  # largest |planned − applied| time of a step
    pids: frozenset[int]

    @property
    def travel_time_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def trajectory(self) -> Trajectory:
        return Trajectory(self.vid, self.order, self.direction, self.vtype, self.k, self.t_s,
                          self.v_mps, self.soc)


def trips_from_plans(plans_by_vid: Mapping[str, Sequence[PlanMessage]]) -> dict[str, Trip]:
    trips = {}
    for vid, plans in plans_by_vid.items():
        plans = sorted(plans, key=lambda m: m.k)
        if not plans:
            continue
        last = plans[-1]
        steps = [m for m in plans if m.status != STATUS_EXIT]
        soc = None if plans[0].soc is None else np.array([m.soc for m in plans], dtype=float)
        trips[vid] = Trip(
            vid=vid, vtype=last.vtype, direction=last.direction, order=last.order,
            k=np.array([m.k for m in plans]), t_s=np.array([m.t for m in plans]),
            v_mps=np.array([m.v for m in plans]), soc=soc, fuel_g=last.fuel_g,
            elec_J=last.elec_J, complete=last.status == STATUS_EXIT,
            solve_ms=tuple(m.solve_ms for m in steps),
            statuses=tuple(m.status for m in steps),
            max_relax_gap=max((m.relax_gap for m in steps), default=0.0),
            max_slack_s=max((m.slack_s for m in steps), default=0.0),
            max_step_time_error_s=max(
                (abs((a.pred_t[1] - a.pred_t[0]) - (b.t - a.t)) for a, b in zip(plans, plans[1:])
                 if len(a.pred_t) > 1 and b.k == a.k + 1), default=0.0),
            pids=frozenset(m.pid for m in plans))
    return trips


def _percentile(values: Iterable[float], q: float) -> float:
    arr = np.asarray(list(values), dtype=float)
    return float(np.percentile(arr, q)) if arr.size else 0.0


def trip_costs(trips: Mapping[str, Trip], price: PricePoint, model: CostModel | None = None,
               params: Params | None = None) -> dict[str, Any]:
    model = model or CostModel()
    pack_j = shev_energy_per_soc_j(params.shev) if params is not None else None
    out = {}
    for vid, trip in trips.items():
        soc0 = None if trip.soc is None else float(trip.soc[0])
        soc1 = None if trip.soc is None else float(trip.soc[-1])
        out[vid] = trip_cost(trip.vtype, trip.fuel_g, trip.elec_J, soc0, soc1, price, model,
                             shev_battery_energy_per_soc_j=pack_j)
    return out


def summarise(trips: Mapping[str, Trip], params: Params, *, price: PricePoint,
              scenario=None, dropped: Mapping[str, int] | None = None) -> dict[str, Any]:
    """The run summary as a JSON-able dict (``signalfree run --json`` prints it)."""
    road = params.road
    costs = trip_costs(trips, price, params=params)
    fleet = fleet_mean_cost(costs.values())
    fleet_soc = fleet_mean_cost(costs.values(), field="pence_total_soc_corrected")
    by_type: dict[str, dict[str, Any]] = {}
    for vtype in sorted({t.vtype for t in trips.values()}):
        mine = [t for t in trips.values() if t.vtype == vtype]
        by_type[vtype] = {
            "n": len(mine),
            "mean_travel_time_s": float(np.mean([t.travel_time_s for t in mine])),
            "mean_fuel_g": float(np.mean([t.fuel_g for t in mine])),
            "mean_elec_J": float(np.mean([t.elec_J for t in mine])),
            "mean_cost_pence": fleet[vtype].mean_pence,
            "mean_cost_soc_corrected_pence": fleet_soc[vtype].mean_pence,
        }
    verdict = check([t.trajectory() for t in trips.values()], road)
    statuses = Counter(s for t in trips.values() for s in t.statuses)
    solve = [ms for t in trips.values() for ms in t.solve_ms]
    # A CAV's entry delay is its actual entry (the time of its first plan, k = 0) minus its
    # arrival, whatever held it: the schedule (admit_s) or the agent's entry rule.
    delayed = []
    if scenario is not None:
        for v in scenario.vehicles:
            if v.vid not in trips or trips[v.vid].k[0] != 0:
                continue  # no record of its entry (a truncated log): nothing to measure
            entry_s = float(trips[v.vid].t_s[0])
            total = entry_s - v.arrival_s
            if total > 1e-9:
                delayed.append({"vid": v.vid, "arrival_s": v.arrival_s, "entry_s": entry_s,
                                "schedule_delay_s": v.delay_s,
                                "entry_hold_s": entry_s - v.admit_s, "total_delay_s": total})
    incomplete = sorted(v for v, t in trips.items() if not t.complete)
    return {
        "vehicles": len(trips),
        "incomplete": incomplete,
        "mean_travel_time_s": float(np.mean([t.travel_time_s for t in trips.values()]))
        if trips else 0.0,
        "price_period": price.period,
        "by_type": by_type,
        "solve_ms_p50": _percentile(solve, 50),
        "solve_ms_p99": _percentile(solve, 99),
        "status_counts": dict(sorted(statuses.items())),
        "max_relax_gap": max((t.max_relax_gap for t in trips.values()), default=0.0),
        "max_slack_s": max((t.max_slack_s for t in trips.values()), default=0.0),
        "max_step_time_error_s": max((t.max_step_time_error_s for t in trips.values()),
                                     default=0.0),
        "delayed_entries": delayed,
        "dropped_messages": dict(dropped or {}),
        "processes": len({p for t in trips.values() for p in t.pids}),
        "safety": verdict.to_dict(),
    }


def format_summary(s: Mapping[str, Any]) -> str:
    """The human-readable form of :func:`summarise`."""
    lines = [f"vehicles: {s['vehicles']}" + (f"  (incomplete: {', '.join(s['incomplete'])})"
                                              if s["incomplete"] else ""),
             f"mean travel time: {s['mean_travel_time_s']:.2f} s",
             f"cost at {s['price_period']} prices:"]
    for vtype, row in s["by_type"].items():
        extra = (f" (SOC-corrected {row['mean_cost_soc_corrected_pence']:.2f} p)"
                 if vtype == "shev" else "")
        lines.append(f"  {vtype:4}  n={row['n']:2d}  travel {row['mean_travel_time_s']:6.2f} s  "
                     f"fuel {row['mean_fuel_g']:6.2f} g  elec {row['mean_elec_J'] / 1e3:8.1f} kJ"
                     f"  cost {row['mean_cost_pence']:6.2f} p{extra}")
    lines.append(f"solve: p50 {s['solve_ms_p50']:.2f} ms, p99 {s['solve_ms_p99']:.2f} ms; "
                 f"statuses {s['status_counts']}")
    lines.append(f"relaxation tightness: max ζ·v − 1 = {s['max_relax_gap']:.2e}; "
                 f"max time-bound slack {s['max_slack_s']:.2e} s; largest planned − applied "
                 f"step time {s.get('max_step_time_error_s', 0.0):.2e} s")
    d = s["delayed_entries"]
    lines.append(f"delayed entries: {len(d)}" + ("" if not d else " (" + ", ".join(
        f"{e['vid']} +{e['total_delay_s']:.2f} s" for e in d) + ")"))
    dropped = s["dropped_messages"]
    lines.append(f"dropped messages: {sum(dropped.values()) if dropped else 0}"
                 + (f" {dropped}" if dropped else ""))
    safety = s["safety"]
    verdict = "SAFE" if safety.get("ok") else "VIOLATION"
    lines.append(f"safety verdict: {verdict} ({len(safety.get('violations', []))} violations, "
                 f"{len(safety.get('warnings', []))} warnings)")
    for v in safety.get("violations", [])[:10]:
        lines.append(f"  ! {v.get('message', v)}")
    return "\n".join(lines)
