"""The one assessment of a run: its verdict, its findings, its travel times and trip costs.

Every command that judges or reports a run — ``run``'s summary, ``audit``, ``info``,
``plot``, ``foxglove``, ``export`` — and the study call :func:`assess`, so they agree on every
log. Its input is what the CAVs published: each one's plan messages (the applied state at
every grid step), plus the run's parameters and scenario (from the log's metadata). Its
tolerances are the run's own (``params.tolerances``, ``params.solver.slack_tol_s``).

Use::

    from signalfree.launch.analysis.assessment import assess
    from signalfree.launch.analysis.prices import price

    a = assess(plans_by_vid, params, scenario=scenario, price=price("2022-10"))
    a.ok                             # no violation
    a.verdict.violations             # [Finding, ...]: safety rules and broken invariants
    a.verdict.warnings               # [Finding, ...]: safe, but something is off
    a.travel["v03"].total_s          # exit − arrival [s] (completed trips only)
    a.travel["v03"].entry_delay_s    # entry into the control zone − arrival [s]
    a.mean_travel_time_s             # over completed trips
    a.incomplete, a.missing          # started and not finished; in the scenario, never seen
    a.costs["v03"].pence_total       # launch/analysis/cost.TripCost (when a price is given)
    a.objectives["v03"].total        # the MPC's objective over the trip (analysis/objective.py)
    a.to_dict()                      # JSON-able

From a log, ``open_log(path).assessment(price)`` does the same (``launch/logs.py``).
:class:`AssessmentBuilder` is :func:`assess` one CAV at a time, for a reader that does not
keep every plan (``logs.assess_log``).

**Travel time** is defined here, once, for every command and the study: the time a CAV
leaves the merging zone (s = L+S) minus the time it arrived at the control zone's entry
(s = 0, the scenario's ``arrival_s``), entry delays included. It is reported with its two
parts, the entry delay (entry into the control zone − arrival) and the control-zone time
(exit − entry), and only for completed trips (k = 0 .. α recorded, an exit message);
unfinished trips are counted apart (``incomplete``), as are CAVs with no plan (``missing``).
A CAV absent from the scenario has no known arrival: its arrival is taken as its entry (delay
0) and ``arrival_known`` says so.

**Findings.** Violations (the run is unsafe, or cannot be shown safe): ``rear_end``,
``lateral``, ``order``, ``non_finite``, ``duplicate_order`` (``safety.py``) and
``unchecked`` (a trip whose record is unusable, so nothing could be checked).
Warnings: those of ``safety.py`` and, from the plans themselves, ``relax_gap`` (ζ·v − 1
above ``tolerances.relax_gap``), ``slack`` (a time bound violated by more than
``solver.slack_tol_s``), ``fallback`` (steps with a fallback status), ``no_plans`` (a CAV of
the scenario that published nothing), ``not_in_scenario``, ``undecodable`` and
``duplicate_plans`` (skipped messages of the log), ``cost`` (a trip that cannot be priced).
One more violation, with the log's assignments: ``order_mismatch`` (a CAV's plans carry
another crossing order than the coordinator assigned it; the order rules are checked on the
plans' orders, so together they hold for the coordinator's record).

**Faults.** A CAV that stopped publishing (a killed process) is ``incomplete``, not a
violation: its record is checked as far as it goes (a CAV inside the merging zone at its last
record is taken to occupy it until then), and the travel time is over completed trips only.
Nothing here raises on a broken log: a broken invariant is a finding.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from signalfree.common.errors import ConfigError
from signalfree.common.messages import PlanMessage
from signalfree.common.params import Params
from signalfree.common.scenario import Scenario
from signalfree.common.vocabulary import PlanStatus
from signalfree.launch.analysis.cost import (
    CostModel,
    FleetCost,
    TripCost,
    fleet_mean_cost,
    shev_energy_per_soc_j,
    trip_cost,
)
from signalfree.launch.analysis.objective import TripObjective, trip_objective
from signalfree.launch.analysis.prices import PricePoint
from signalfree.launch.analysis.safety import Finding, Verdict, check
from signalfree.launch.analysis.trips import Trip, trip_from_plans
from signalfree.launch.jsonsafe import json_safe

FALLBACK_STATUSES = (PlanStatus.FALLBACK_TAIL, PlanStatus.FALLBACK_BRAKE)


@dataclass(frozen=True)
class TravelTime:
    """When a completed trip arrived, entered the control zone and left the merging zone."""

    vid: str
    arrival_s: float  # reached s = 0 (the scenario's arrival_s) [s]
    entry_s: float  # entered the control zone: applied time at k = 0 [s]
    exit_s: float  # left the merging zone: applied time at k = α (s = L+S) [s]
    arrival_known: bool = True  # False: not in the scenario, arrival taken as entry

    @property
    def entry_delay_s(self) -> float:
        """Entry into the control zone − arrival [s] (the entry rule's delay)."""
        return self.entry_s - self.arrival_s

    @property
    def control_zone_s(self) -> float:
        """Exit from the merging zone − entry into the control zone [s]."""
        return self.exit_s - self.entry_s

    @property
    def total_s(self) -> float:
        """The travel time: exit − arrival [s]."""
        return self.exit_s - self.arrival_s

    def to_dict(self) -> dict[str, Any]:
        return {"vid": self.vid, "arrival_s": self.arrival_s, "entry_s": self.entry_s,
                "exit_s": self.exit_s, "arrival_known": self.arrival_known,
                "entry_delay_s": self.entry_delay_s, "control_zone_s": self.control_zone_s,
                "travel_time_s": self.total_s}


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


@dataclass(frozen=True)
class Assessment:
    """What :func:`assess` found. Mappings are in crossing order (then vid)."""

    params: Params
    scenario: Scenario | None
    trips: Mapping[str, Trip]
    verdict: Verdict
    travel: Mapping[str, TravelTime]  # completed trips only
    incomplete: tuple[str, ...]  # a plan was seen, the trip did not complete
    missing: tuple[str, ...]  # in the scenario, no plan at all
    price: PricePoint | None = None
    costs: Mapping[str, TripCost] = field(default_factory=dict)  # vid -> cost (priced trips)
    # vid -> the MPC's objective over the trip (analysis/objective.py), completed trips only
    objectives: Mapping[str, TripObjective] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.verdict.ok

    @property
    def completed(self) -> tuple[str, ...]:
        return tuple(self.travel)

    @property
    def mean_travel_time_s(self) -> float | None:
        """Mean exit − arrival over completed trips [s] (None: no trip completed)."""
        return _mean([t.total_s for t in self.travel.values()])

    @property
    def mean_entry_delay_s(self) -> float | None:
        return _mean([t.entry_delay_s for t in self.travel.values()])

    @property
    def mean_control_zone_s(self) -> float | None:
        return _mean([t.control_zone_s for t in self.travel.values()])

    def fleet_costs(self, field: str = "pence_total") -> dict[str, FleetCost]:
        """Mean cost per vehicle type over completed trips (``field`` of TripCost)."""
        return fleet_mean_cost([self.costs[v] for v in self.travel if v in self.costs],
                               field=field)

    def by_type(self) -> dict[str, dict[str, Any]]:
        """Per vehicle type: counts, and means over its completed trips."""
        out: dict[str, dict[str, Any]] = {}
        plain = self.fleet_costs() if self.costs else {}
        corrected = self.fleet_costs("pence_total_soc_corrected") if self.costs else {}
        for vtype in sorted({t.vtype for t in self.trips.values()}):
            done = [v for v, t in self.trips.items() if t.vtype == vtype and v in self.travel]
            trips = [self.trips[v] for v in done]
            row: dict[str, Any] = {
                "n": sum(1 for t in self.trips.values() if t.vtype == vtype),
                "completed": len(done),
                "mean_travel_time_s": _mean([self.travel[v].total_s for v in done]),
                "mean_entry_delay_s": _mean([self.travel[v].entry_delay_s for v in done]),
                "mean_control_zone_s": _mean([self.travel[v].control_zone_s for v in done]),
                "mean_fuel_g": _mean([t.fuel_g for t in trips]),
                "mean_elec_J": _mean([t.elec_J for t in trips]),
                "mean_cost_pence": plain[vtype].mean_pence if vtype in plain else None,
                "mean_cost_soc_corrected_pence":
                    corrected[vtype].mean_pence if vtype in corrected else None,
            }
            out[vtype] = row
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-able: the verdict, travel times, costs (every number finite or None)."""
        costs = {v: {"pence_total": c.pence_total,
                     "pence_total_soc_corrected": c.pence_total_soc_corrected,
                     "pence_fuel": c.pence_fuel, "pence_elec": c.pence_elec,
                     "pence_soc_correction": c.pence_soc_correction}
                 for v, c in self.costs.items()}
        return json_safe({
            "ok": self.ok, "n_vehicles": len(self.trips), "completed": len(self.travel),
            "incomplete": list(self.incomplete), "missing": list(self.missing),
            "mean_travel_time_s": self.mean_travel_time_s,
            "mean_entry_delay_s": self.mean_entry_delay_s,
            "mean_control_zone_s": self.mean_control_zone_s,
            "travel": [t.to_dict() for t in self.travel.values()],
            "price_period": None if self.price is None else self.price.period,
            "by_type": self.by_type(), "costs": costs, "verdict": self.verdict.to_dict()})


def _plan_findings(plans_by_vid: Mapping[str, Sequence[PlanMessage]], params: Params,
                   ds_m: float) -> list[Finding]:
    """relax_gap, slack and fallback warnings: one per vehicle and kind, at its worst plan."""
    out = []
    rules = (("relax_gap", lambda m: m.relax_gap, params.tolerances.relax_gap,
              "relaxation not tight: ζ·v − 1", ""),
             ("slack", lambda m: m.slack_s, params.solver.slack_tol_s,
              "time lower bound violated by", " s"))
    for vid, plans in plans_by_vid.items():
        steps = [m for m in plans if m.status != PlanStatus.EXIT]
        for kind, value, tol, text, unit in rules:
            bad = [m for m in steps if not value(m) <= tol]  # NaN counts as bad
            if not bad:
                continue
            worst = max(bad, key=lambda m: math.inf if math.isnan(value(m)) else value(m))
            more = f", {len(bad)} plans in all" if len(bad) > 1 else ""
            out.append(Finding(kind, vid, None, worst.k, worst.k * ds_m, tol - value(worst),
                               f"{vid}: {text} {value(worst):.3g}{unit} > {tol:g}{unit} in the "
                               f"plan at k={worst.k} (s={worst.k * ds_m:g} m){more}"))
        falls = [m for m in steps if m.status in FALLBACK_STATUSES]
        if falls:
            kinds = sorted({m.status for m in falls})
            out.append(Finding("fallback", vid, None, falls[0].k, falls[0].k * ds_m,
                               -float(len(falls)),
                               f"{vid}: {len(falls)} fallback step(s) ({', '.join(kinds)}), "
                               f"first at k={falls[0].k} (s={falls[0].k * ds_m:g} m)"))
    return out


def _travel_time(trip: Trip, arrival_s: float | None, exit_step: int) -> TravelTime | None:
    """The trip's travel time if it is complete (k = 0 .. α with finite times), else None."""
    if not trip.complete or trip.k[0] != 0 or trip.k[-1] != exit_step:
        return None
    entry, leave = float(trip.t_s[0]), float(trip.t_s[-1])
    if not (math.isfinite(entry) and math.isfinite(leave)):
        return None
    if arrival_s is None:
        return TravelTime(trip.vid, entry, entry, leave, arrival_known=False)
    return TravelTime(trip.vid, float(arrival_s), entry, leave)


def assess(plans_by_vid: Mapping[str, Sequence[PlanMessage]], params: Params, *,
           scenario: Scenario | None = None, price: PricePoint | None = None,
           cost_model: CostModel | None = None, undecodable: int = 0,
           duplicate_plans: int = 0,
           assigned_orders: Mapping[str, int] | None = None) -> Assessment:
    """Assess a run from each CAV's plan messages (see the module docstring).

    ``assigned_orders``: vid -> the crossing order the coordinator assigned (the log's
    assignments). A CAV whose plans carry another order is an ``order_mismatch`` violation,
    so the order rules, checked on the plans' orders, hold for the coordinator's record.

    ``undecodable`` and ``duplicate_plans`` are counts of plan messages the caller skipped
    (a log reader's), reported as warnings. Raises :class:`ConfigError` only for a ``price``
    that cannot price the fleet's vehicle types (bad input, not a broken log).
    """
    builder = AssessmentBuilder(params)
    for vid, plans in plans_by_vid.items():
        builder.add(vid, plans)
    return builder.finish(scenario=scenario, price=price, cost_model=cost_model,
                          undecodable=undecodable, duplicate_plans=duplicate_plans,
                          assigned_orders=assigned_orders)


class AssessmentBuilder:
    """:func:`assess` one CAV at a time, so a reader need not hold every plan of a long run:
    :meth:`add` each CAV's plans once they are all known (its trip and its plan findings are
    kept, the plans are not), then :meth:`finish`. The same Assessment as :func:`assess`,
    which is this builder over every CAV at once.

    Use::

        builder = AssessmentBuilder(params)
        builder.add("v01", plans_of_v01)       # again for the same vid: replaces it
        a = builder.finish(scenario=scenario, price=price("2022-10"))
    """

    def __init__(self, params: Params) -> None:
        self.params = params
        self._trips: dict[str, Trip] = {}
        self._findings: dict[str, list[Finding]] = {}  # vid -> its plan findings

    def add(self, vid: str, plans: Sequence[PlanMessage]) -> None:
        """Every plan of ``vid`` (any order; repeated steps: the first kept)."""
        self._trips.pop(vid, None)
        self._findings.pop(vid, None)
        trip = trip_from_plans(vid, plans)
        if trip is None:
            return
        self._trips[vid] = trip
        firsts = sorted({m.k: m for m in reversed(list(plans))}.values(), key=lambda m: m.k)
        self._findings[vid] = _plan_findings({vid: firsts}, self.params, self.params.road.ds_m)

    def finish(self, *, scenario: Scenario | None = None, price: PricePoint | None = None,
               cost_model: CostModel | None = None, undecodable: int = 0,
               duplicate_plans: int = 0,
               assigned_orders: Mapping[str, int] | None = None) -> Assessment:
        """The assessment of the CAVs added (arguments as :func:`assess`'s)."""
        params = self.params
        road = params.road
        tol = params.tolerances
        trips = dict(sorted(self._trips.items(), key=lambda kv: (kv[1].order, kv[0])))
        duplicate_plans += sum(t.duplicate_steps for t in trips.values())

        extra_v: list[Finding] = []
        extra_w: list[Finding] = []
        trajectories = []
        for trip in trips.values():
            try:
                trajectory = trip.trajectory()
                assigned = None if assigned_orders is None else assigned_orders.get(trip.vid)
                if assigned is not None and assigned != trajectory.order:
                    extra_v.append(Finding(
                        "order_mismatch", trip.vid, None, None, None, math.nan,
                        f"{trip.vid}: its plans carry order {trajectory.order}, the "
                        f"coordinator assigned {assigned}"))
                trajectories.append(trajectory)
            except ValueError as exc:
                extra_v.append(Finding("unchecked", trip.vid, None, None, None, math.nan,
                                       f"{trip.vid}: its record cannot be checked ({exc})"))
        soc_bounds = {"shev": (params.shev.soc_min, params.shev.soc_max),
                      "bev": (params.bev.soc_min, params.bev.soc_max)}
        safety = check(trajectories, road, time_tol_s=tol.time_s, speed_tol_mps=tol.speed_mps,
                       exit_rel_tol=tol.exit_speed_rel, dt_rel_tol=tol.step_time_rel,
                       soc_bounds=soc_bounds, soc_tol=tol.soc) if trajectories else Verdict()
        for findings in self._findings.values():
            extra_w += findings
        _finish_findings(extra_w, trips, scenario, undecodable, duplicate_plans)
        specs = {} if scenario is None else {v.vid: v for v in scenario.vehicles}
        missing = tuple(v for v in specs if v not in trips)

        travel: dict[str, TravelTime] = {}
        for vid, trip in trips.items():
            spec = specs.get(vid)
            tt = _travel_time(trip, None if spec is None else spec.arrival_s, road.exit_step)
            if tt is not None:
                travel[vid] = tt
        incomplete = tuple(v for v in trips if v not in travel)
        objectives: dict[str, TripObjective] = {}
        for vid, tt in travel.items():
            try:
                objectives[vid] = trip_objective(trips[vid], tt.arrival_s, params)
            except ValueError:  # a record that cannot be costed (non-finite): no objective
                pass

        costs: dict[str, TripCost] = {}
        if price is not None:
            model = cost_model or CostModel()
            _check_price(price, {t.vtype for t in trips.values()})
            pack_j = shev_energy_per_soc_j(params.shev)
            for vid, trip in trips.items():
                soc0 = None if trip.soc is None else float(trip.soc[0])
                soc1 = None if trip.soc is None else float(trip.soc[-1])
                try:
                    costs[vid] = trip_cost(trip.vtype, trip.fuel_g, trip.elec_J, soc0, soc1,
                                           price, model, shev_battery_energy_per_soc_j=pack_j)
                except ConfigError as exc:
                    extra_w.append(Finding("cost", vid, None, None, None, math.nan,
                                           f"{vid}: its trip cannot be priced ({exc})"))

        verdict = _merge(safety, extra_v, extra_w, len(trips), trips)
        return Assessment(params=params, scenario=scenario, trips=trips, verdict=verdict,
                          travel=travel, incomplete=incomplete, missing=missing, price=price,
                          costs=costs, objectives=objectives)


def _finish_findings(extra_w: list[Finding], trips: Mapping[str, Trip],
                     scenario: Scenario | None, undecodable: int,
                     duplicate_plans: int) -> None:
    """The warnings about the record as a whole, appended to ``extra_w``: no_plans,
    not_in_scenario, undecodable, duplicate_plans."""
    specs = {} if scenario is None else {v.vid: v for v in scenario.vehicles}
    for vid in (v for v in specs if v not in trips):
        extra_w.append(Finding("no_plans", vid, None, None, None, math.nan,
                               f"{vid} is in the scenario but has no plan"))
    if scenario is not None:
        for vid in trips:
            if vid not in specs:
                extra_w.append(Finding("not_in_scenario", vid, None, None, None, math.nan,
                                       f"{vid} published plans but is not in the scenario"))
    if undecodable:
        extra_w.append(Finding("undecodable", "-", None, None, None, -float(undecodable),
                               f"{undecodable} plan message(s) did not decode and were "
                               "skipped"))
    if duplicate_plans:
        extra_w.append(Finding("duplicate_plans", "-", None, None, None,
                               -float(duplicate_plans),
                               f"{duplicate_plans} plan message(s) repeated a step already "
                               "recorded; the first of each was kept"))


def _check_price(price: PricePoint, vtypes: set[str]) -> None:
    if vtypes & {"cv", "shev"} and price.petrol_p_per_l is None:
        raise ConfigError(f"price period {price.period!r} has no petrol price; "
                          "cannot price the fleet's CV/sHEV trips")
    if "bev" in vtypes and price.electricity_gbp_per_mwh is None:
        raise ConfigError(f"price period {price.period!r} has no electricity price; "
                          "cannot price the fleet's BEV trips")


def _merge(safety: Verdict, extra_v: list[Finding], extra_w: list[Finding], n: int,
           trips: Mapping[str, Trip]) -> Verdict:
    rank = {vid: i for i, vid in enumerate(trips)}

    def key(f: Finding) -> tuple:
        return (rank.get(f.vid, len(rank)), -1 if f.k is None else f.k)

    return Verdict(violations=list(safety.violations) + sorted(extra_v, key=key),
                   warnings=list(safety.warnings) + sorted(extra_w, key=key), n_vehicles=n)


def status_counts(trips: Mapping[str, Trip]) -> dict[str, int]:
    """How many steps ended with each plan status (exit messages not counted)."""
    return dict(sorted(Counter(s for t in trips.values() for s in t.statuses).items()))
