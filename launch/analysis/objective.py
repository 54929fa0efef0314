"""What a trip costs in the MPC's own objective, from its applied record.

The local MPC minimises eq. 27 (and its CV / BEV analogues) over its horizon
(``vehicle_agent/formulation.py``). Summed over a whole trip, the same terms are

    J = W_time · (t(L+S) − t_arrival)                 time, entry delay included [s]
      + W_brake · Σ (−F_b) Δs                          friction-brake work [kJ]
      + W_fuel · m_f                                   fuel (sHEV, CV) [g]
      + W_soc · (SOC(L+S) − SOC_0)²                    sHEV, ``weights.soc_reference = "trip"``
      [+ soc_terminal · max(0, SOC_0 − SOC(L+S))]       sHEV, when ``weights.soc_terminal > 0``
      + W_elec · E_batt                                BEV battery energy [kJ]

with the run's own weights (``params.weights``). The MPC's time term is the control-zone time
(it cannot move its entry); here the wait before the entry is priced at the same W_time, so a
schedule that holds a CAV outside the zone pays for it. Both parts are reported apart
(``entry_delay_s``, ``control_zone_s``).

Everything comes from the applied record (``analysis/trips.Trip``: time, speed, SOC, and the
cumulative fuel and battery energy at every grid step); the brake work, which no message
carries, is the energy balance of each step: the wheel work the exact E row needs,
``((E_{k+1} − a E_k)/b + F_r) Δs``, less the powertrain's work, which the consumption gives
(CV and sHEV PS: (Δm_f − m_f0 Δt)/α; sHEV SS: Δ(battery energy); BEV motor: x from
Δ(battery energy) = x + β x²/Δt). It is exact for a force held over the step (the plant's
zero-order hold) and close where the plant clipped a force inside a step.

:func:`trip_objective` is the one definition: the assessment computes it for every completed
trip (``Assessment.objectives``), and ``signalfree optimum`` compares a run with its
centralised optimum through it.

Use::

    from signalfree.launch.analysis.objective import trip_objective
    j = trip_objective(trip, arrival_s=3.2, params=params)
    j.total, j.time, j.brake, j.energy, j.soc
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from signalfree.common.models import energy_step_coefficients
from signalfree.common.params import Params
from signalfree.launch.analysis.trips import Trip

KJ = 1e3  # J per kJ


@dataclass(frozen=True)
class TripObjective:
    """One trip's objective: its quantities (units in the names) and its weighted terms."""

    vid: str
    vtype: str
    entry_delay_s: float  # entry into the control zone − arrival [s]
    control_zone_s: float  # exit from the merging zone − entry [s]
    brake_kj: float  # friction-brake work [kJ]
    fuel_g: float  # [g] (0 for the BEV)
    elec_kj: float  # battery-terminal energy drawn [kJ] (negative: net regeneration)
    soc_change: float  # SOC(L+S) − SOC_0 (0 without a battery)
    time: float  # W_time · (entry delay + control-zone time)
    brake: float  # W_brake · brake work
    energy: float  # W_fuel · fuel (sHEV, CV) or W_elec · battery energy (BEV)
    soc: float  # W_soc · ΔSOC² (+ the terminal term) for the sHEV; else 0

    @property
    def total(self) -> float:
        return self.time + self.brake + self.energy + self.soc

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "total": self.total}


def brake_work_kj(trip: Trip, params: Params) -> float:
    """The friction-brake work of a trip [kJ], by the energy balance of each recorded step."""
    if trip.fuel_steps_g is None or trip.elec_steps_J is None:
        raise ValueError(f"{trip.vid}: the record has no per-step consumption")
    steps = np.diff(trip.k) == 1
    mass = params.body.mass_kg
    ds = params.road.ds_m
    a, b = energy_step_coefficients(params)
    fr = params.body.rolling_force_n
    e = 0.5 * mass * trip.v_mps**2  # [J]
    dt = np.diff(trip.t_s)
    wheel_j = ((e[1:] - a * e[:-1]) / b + fr) * ds
    d_fuel = np.diff(trip.fuel_steps_g)
    d_elec = np.diff(trip.elec_steps_J)
    if trip.vtype == "cv":
        cv = params.cv
        power_j = (d_fuel - cv.idle_fuel_g_per_s * dt) / cv.fuel_g_per_kj * KJ
    elif trip.vtype == "shev":
        sh = params.shev
        power_j = (d_fuel - sh.idle_fuel_g_per_s * dt) / sh.fuel_g_per_kj * KJ + d_elec
    else:
        beta = params.bev.loss_coeff_per_w
        # Δelec = x + β x²/Δt  →  x = 2 Δelec / (1 + sqrt(1 + 4 β Δelec / Δt))
        power_j = 2.0 * d_elec / (1.0 + np.sqrt(np.maximum(1.0 + 4.0 * beta * d_elec / dt, 0.0)))
    brake_j = np.maximum(power_j - wheel_j, 0.0)  # F_b ≤ 0: rounding noise is not braking
    return float(np.sum(brake_j[steps]) / KJ)


def trip_objective(trip: Trip, arrival_s: float, params: Params) -> TripObjective:
    """The objective of a completed trip (see the module docstring) under ``params.weights``."""
    w = params.weights
    entry, leave = float(trip.t_s[0]), float(trip.t_s[-1])
    delay, zone = entry - arrival_s, leave - entry
    brake_kj = brake_work_kj(trip, params)
    fuel = float(trip.fuel_g) if trip.vtype != "bev" else 0.0
    elec_kj = float(trip.elec_J) / KJ
    soc_change = 0.0
    soc_cost = 0.0
    if trip.vtype == "shev":
        soc_change = float(trip.soc[-1] - trip.soc[0])
        soc_cost = w.soc_dev * soc_change**2 + w.soc_terminal * max(0.0, -soc_change)
    elif trip.vtype == "bev":
        soc_change = float(trip.soc[-1] - trip.soc[0])
    energy = w.elec_per_kj * elec_kj if trip.vtype == "bev" else w.fuel_per_g * fuel
    if not all(math.isfinite(x) for x in (delay, zone, brake_kj, energy, soc_cost)):
        raise ValueError(f"{trip.vid}: a non-finite value in its record")
    return TripObjective(trip.vid, trip.vtype, delay, zone, brake_kj, fuel, elec_kj, soc_change,
                         w.time_per_s * (delay + zone), w.brake_per_kj * brake_kj, energy,
                         soc_cost)
