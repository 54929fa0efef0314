"""The plant: the true, unrelaxed dynamics a planned step is applied to.

The MPC plans with the convex model (relaxed time ζ ≥ 1/v, linear SOC fit); the plant applies
the first planned input to the physics, so model–plant mismatch is real:

- The forces are held over the step Δs (the MPC's zero-order hold) and the step is integrated
  in ``substeps`` sub-steps. In each sub-step the powertrain forces are clipped to the power
  limits at the true speed there (F ≤ P_max / v), and the total wheel force to the tyre and
  traction limits [m a_min, m a_max]; regeneration cut by its power limit is made up by the
  friction brake (brake blending), so a planned deceleration is kept; E then follows the exact solution of eq. 3 for constant
  force, and time is t += 2 ds / (v + v⁺) (exact for constant acceleration, i.e. up to the
  tiny drag term). No ζ enters: time comes from v = sqrt(2E/m) only.
- The speed never falls below v_min: if a braking force would take it there, the brake force
  is reduced (``clipped`` reports it).
- Fuel: dm = m_f0 dt + α P dt, with P dt = F ds (sHEV: α_PS F_PS; CV: α1 F_t).
- sHEV battery: the nonlinear eq. 13, dSOC/dt = (−V_oc + sqrt(V_oc² − 4 P_SS R_b)) / (2 R_b
  Q_max) with P_SS = F_SS v, and the terminal energy elec += P_SS dt (positive = discharge).
- BEV battery: P_b = P_m + β P_m² with P_m = F_m v; elec += P_b dt; SOC −= P_b dt / capacity.

Use::

    plant = Plant("shev", params)
    state = plant.initial_state(t_s=3.2, v_mps=8.0)
    state, info = plant.step(state, StepInput(primary_n=900.0, ss_n=-200.0, brake_n=0.0))
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from signalfree.common.params import Params
from signalfree.common.vocabulary import VEHICLE_TYPES


@dataclass(frozen=True)
class VehicleState:
    """The measured state of a CAV at grid position k·Δs (SI units)."""

    k: int
    t_s: float
    energy_j: float  # kinetic energy E
    soc: float | None  # None for the CV
    fuel_g: float  # cumulative since admission
    elec_j: float  # cumulative net battery-terminal energy since admission (+ = discharge)

    def speed_mps(self, mass_kg: float) -> float:
        return math.sqrt(2.0 * self.energy_j / mass_kg)


@dataclass(frozen=True)
class StepInput:
    """Forces held over one step [N]. ``primary_n`` is F_PS (sHEV), F_t (CV) or F_m (BEV)."""

    primary_n: float
    ss_n: float = 0.0  # F_SS, sHEV only
    brake_n: float = 0.0  # F_b ≤ 0


@dataclass(frozen=True)
class StepInfo:
    dt_s: float  # true time of the step
    clipped: bool  # a force was limited at the true speed (power, tyre, traction or v_min)


class Plant:
    def __init__(self, vtype: str, params: Params, substeps: int = 20) -> None:
        if vtype not in VEHICLE_TYPES:
            raise ValueError(f"unknown vehicle type {vtype!r}")
        self.vtype = vtype
        self.p = params
        self.substeps = substeps
        body = params.body
        self._m = body.mass_kg
        self._fr = body.rolling_force_n
        self._drag = 2.0 * body.drag_kg_per_m / body.mass_kg
        self._dss = params.road.ds_m / substeps
        self._a = math.exp(-self._drag * self._dss)
        self._b = (1.0 - self._a) / self._drag
        self._e_min = 0.5 * self._m * params.road.v_min_mps**2

    def initial_state(self, t_s: float, v_mps: float) -> VehicleState:
        soc = {"shev": self.p.shev.soc_initial, "bev": self.p.bev.soc_initial}.get(self.vtype)
        return VehicleState(0, t_s, 0.5 * self._m * v_mps**2, soc, 0.0, 0.0)

    def _limit(self, v: float, inp: StepInput) -> tuple[float, float, float, bool]:
        """Forces (primary, ss, brake) allowed at true speed v; and whether any was clipped."""
        p, road = self.p, self.p.road
        prim, ss, brake = inp.primary_n, inp.ss_n, min(inp.brake_n, 0.0)
        if self.vtype == "shev":
            lim = (0.0, p.shev.ps_power_max_w / v)
            ss_lim = (p.shev.ss_power_min_w / v, p.shev.ss_power_max_w / v)
        elif self.vtype == "cv":
            lim = (0.0, p.cv.power_max_w / v)
            ss_lim = (0.0, 0.0)
        else:
            lim = (p.bev.motor_power_min_w / v, p.bev.motor_power_max_w / v)
            ss_lim = (0.0, 0.0)
        new_prim = min(max(prim, lim[0]), lim[1])
        new_ss = min(max(ss, ss_lim[0]), ss_lim[1])
        clipped = abs(new_prim - prim) > 1e-6 * (1 + abs(prim)) or abs(new_ss - ss) > 1e-6 * (
            1 + abs(ss)) or brake != inp.brake_n
        # brake blending: regeneration cut by the power limit is made up by the friction brake
        brake += min(prim - new_prim, 0.0) + min(ss - new_ss, 0.0)
        prim, ss = new_prim, new_ss
        f_max = self._m * road.a_max_mps2
        f_min = self._m * road.a_min_mps2
        if prim + ss + brake > f_max + 1e-9:  # traction limit: take it off the driving force
            excess = prim + ss + brake - f_max
            cut = min(excess, max(prim, 0.0))
            prim -= cut
            ss -= excess - cut
            clipped = True
        if prim + ss + brake < f_min - 1e-9:  # tyre limit: take it off the brake first
            deficit = f_min - (prim + ss + brake)
            give = min(deficit, -brake)
            brake += give
            deficit -= give
            if deficit > 0:
                if self.vtype == "shev":
                    ss += deficit
                else:
                    prim += deficit
            clipped = True
        return prim, ss, brake, clipped

    def hold(self, state: VehicleState, dt_s: float) -> VehicleState:
        """Stand at the grid position of ``state`` for ``dt_s`` [s] (a safe-state stop, at
        the v_min the model counts as rest): time passes, the engine idles."""
        fuel = state.fuel_g
        if self.vtype == "shev":
            fuel += self.p.shev.idle_fuel_g_per_s * dt_s
        elif self.vtype == "cv":
            fuel += self.p.cv.idle_fuel_g_per_s * dt_s
        return replace(state, t_s=state.t_s + dt_s, fuel_g=fuel)

    def step(self, state: VehicleState, inp: StepInput) -> tuple[VehicleState, StepInfo]:
        """Apply ``inp`` over one step Δs from ``state``; return the state at (k+1)·Δs."""
        p = self.p
        e, t, soc, fuel, elec = state.energy_j, state.t_s, state.soc, state.fuel_g, state.elec_j
        clipped_any = False
        dt_total = 0.0
        for _ in range(self.substeps):
            v = math.sqrt(2.0 * e / self._m)
            prim, ss, brake, clipped = self._limit(v, inp)
            e_next = self._a * e + self._b * (prim + ss + brake - self._fr)
            if e_next < self._e_min:
                # the brake cannot take the car below v_min: reduce it to land on v_min
                need = (self._e_min - self._a * e) / self._b + self._fr - (prim + ss + brake)
                brake = min(0.0, brake + need)
                e_next = max(self._a * e + self._b * (prim + ss + brake - self._fr), self._e_min)
                clipped = True
            v_next = math.sqrt(2.0 * e_next / self._m)
            dt = 2.0 * self._dss / (v + v_next)
            v_mid = 0.5 * (v + v_next)
            if self.vtype == "shev":
                sh = p.shev
                fuel += sh.idle_fuel_g_per_s * dt + sh.fuel_g_per_kj * 1e-3 * prim * self._dss
                p_ss = ss * v_mid
                disc = sh.battery_voc_v**2 - 4.0 * p_ss * sh.battery_resistance_ohm
                rate = (-sh.battery_voc_v + math.sqrt(max(disc, 0.0))) / (
                    2.0 * sh.battery_resistance_ohm * sh.battery_capacity_as)
                soc += rate * dt
                elec += p_ss * dt
            elif self.vtype == "cv":
                cv = p.cv
                fuel += cv.idle_fuel_g_per_s * dt + cv.fuel_g_per_kj * 1e-3 * prim * self._dss
            else:
                p_m = prim * v_mid
                e_batt = (p_m + p.bev.loss_coeff_per_w * p_m**2) * dt
                elec += e_batt
                soc -= e_batt / p.bev.battery_capacity_j
            e, t = e_next, t + dt
            dt_total += dt
            clipped_any |= clipped
        new = replace(state, k=state.k + 1, t_s=t, energy_j=e, soc=soc, fuel_g=fuel, elec_j=elec)
        return new, StepInfo(dt_total, clipped_any)
