"""A CAV's applied trip, read from the plan messages it published.

A plan message of step k carries the applied state at grid position s = k·Δs (time, speed,
consumption so far, SOC) plus that step's solve statistics; a CAV's plans k = 0..α are its
trip. Everything that judges or reports a run builds on :class:`Trip`
(``launch/analysis/assessment.py``).

Use::

    from signalfree.launch.analysis.trips import trips_from_plans
    trips = trips_from_plans({"v01": [PlanMessage, ...], ...})   # {vid: Trip}
    trips["v01"].t_s, trips["v01"].complete, trips["v01"].trajectory()

``count_stops(trip.v_mps)`` counts a trajectory's stops (speed falling below
``STOP_SPEED_MPS``), for a signalfree trip and a SUMO car alike.

Repeated steps (the same k twice) keep the first message and are counted in
``Trip.duplicate_steps``. Travel times are not a property of a trip alone: the arrival time
is the scenario's, so they are computed by the assessment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from signalfree.common.messages import STATUS_EXIT, PlanMessage
from signalfree.launch.analysis.safety import Trajectory

# [m/s] a stop: the speed falls below this. v_min is 0.1 m/s, so a CAV can crawl without ever
# reaching SUMO's own halting speed (0.1 m/s); a crawl under 0.5 m/s is counted as a stop.
STOP_SPEED_MPS = 0.5


def count_stops(v_mps, threshold_mps: float = STOP_SPEED_MPS) -> int:
    """How many times the speed series falls from ≥ ``threshold_mps`` to below it (a series
    that starts below it counts one stop)."""
    below = np.asarray(v_mps, dtype=float) < threshold_mps
    if not below.size:
        return 0
    return int(below[0]) + int(np.count_nonzero(below[1:] & ~below[:-1]))


@dataclass(frozen=True)
class Trip:
    """One CAV's applied trajectory and consumption, from its plan messages."""

    vid: str
    vtype: str
    direction: str
    order: int
    k: np.ndarray  # grid indices of the recorded steps, increasing
    t_s: np.ndarray  # applied time at each k [s]
    v_mps: np.ndarray  # applied speed at each k [m/s]
    soc: np.ndarray | None  # SOC at each k (None: no battery)
    fuel_g: float  # fuel burnt up to the last recorded step [g]
    elec_J: float  # battery energy drawn up to the last recorded step [J]
    complete: bool  # reached L+S (an exit message)
    solve_ms: tuple[float, ...]
    statuses: tuple[str, ...]  # of every step but the exit
    max_relax_gap: float
    max_slack_s: float
    max_step_time_error_s: float  # largest |planned − applied| time of a step [s]
    pids: frozenset[int]
    duplicate_steps: int = 0  # plan messages of an already recorded k (ignored)
    fuel_steps_g: np.ndarray | None = None  # fuel burnt up to each k [g]
    elec_steps_J: np.ndarray | None = None  # battery energy drawn up to each k [J]

    @property
    def entry_s(self) -> float:
        """Time of the first recorded step [s] (its control-zone entry when k[0] = 0)."""
        return float(self.t_s[0])

    def trajectory(self) -> Trajectory:
        return Trajectory(self.vid, self.order, self.direction, self.vtype, self.k, self.t_s,
                          self.v_mps, self.soc)


def trip_from_plans(vid: str, plans: Sequence[PlanMessage]) -> Trip | None:
    """The trip of ``vid`` from its plans (any order); None for no plan."""
    by_k: dict[int, PlanMessage] = {}
    for m in plans:
        by_k.setdefault(m.k, m)
    if not by_k:
        return None
    ordered = [by_k[k] for k in sorted(by_k)]
    last = ordered[-1]
    steps = [m for m in ordered if m.status != STATUS_EXIT]
    soc = None if ordered[0].soc is None else np.array(
        [np.nan if m.soc is None else m.soc for m in ordered], dtype=float)
    return Trip(
        vid=vid, vtype=last.vtype, direction=last.direction, order=last.order,
        k=np.array([m.k for m in ordered]), t_s=np.array([m.t for m in ordered], dtype=float),
        v_mps=np.array([m.v for m in ordered], dtype=float), soc=soc, fuel_g=last.fuel_g,
        elec_J=last.elec_J, complete=last.status == STATUS_EXIT,
        solve_ms=tuple(m.solve_ms for m in steps), statuses=tuple(m.status for m in steps),
        max_relax_gap=max((m.relax_gap for m in steps), default=0.0),
        max_slack_s=max((m.slack_s for m in steps), default=0.0),
        max_step_time_error_s=max(
            (abs((a.pred_t[1] - a.pred_t[0]) - (b.t - a.t)) for a, b in zip(ordered, ordered[1:])
             if len(a.pred_t) > 1 and b.k == a.k + 1), default=0.0),
        pids=frozenset(m.pid for m in ordered), duplicate_steps=len(plans) - len(ordered),
        fuel_steps_g=np.array([m.fuel_g for m in ordered], dtype=float),
        elec_steps_J=np.array([m.elec_J for m in ordered], dtype=float))


def trips_from_plans(plans_by_vid: Mapping[str, Sequence[PlanMessage]]) -> dict[str, Trip]:
    """{vid: Trip} for every vid with at least one plan."""
    trips = {}
    for vid, plans in plans_by_vid.items():
        trip = trip_from_plans(vid, plans)
        if trip is not None:
            trips[vid] = trip
    return trips
