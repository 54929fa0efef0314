"""Parameters of the road, the three vehicle types, the MPC weights and the solver.

All values are frozen dataclasses in SI units, the unit in each field's name or comment. The
defaults are the paper's Table 1 and Section 4, corrected as ``docs/models.md`` explains;
values the paper leaves open are chosen there and marked ``[chosen]``.

Use::

    from signalfree.common.params import Params
    p = Params()                                   # the paper's defaults
    p = Params.from_dict({"road": {"t_delta_s": 1.2}})   # overrides; unknown keys raise
    p.to_dict()                                     # plain JSON-able dict (recorded in logs)

Validation raises :class:`~signalfree.common.errors.ConfigError` with the field named.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, TypeVar, get_type_hints

from signalfree.common.errors import ConfigError, UnknownKeyError

G_MPS2 = 9.81  # gravitational acceleration [m/s^2]

T = TypeVar("T")


def _positive(where: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"{where}.{name} must be a positive finite number, got {value!r}")


def _finite(where: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ConfigError(f"{where}.{name} must be a finite number, got {value!r}")


@dataclass(frozen=True)
class RoadParams:
    """The intersection, the discretisation and the traffic rules shared by every CAV."""

    control_zone_m: float = 150.0  # L: entry of the control zone to entry of the merging zone
    merging_zone_m: float = 10.0  # S: length of the merging zone
    ds_m: float = 2.0  # sampling distance Δs
    horizon_steps: int = 30  # N_p
    v_min_mps: float = 0.1
    v_max_mps: float = 15.0
    v_exit_mps: float = 10.0  # v̄: required speed at L+S
    a_min_mps2: float = -6.5  # tyre limit in braking (eq. 4)
    a_max_mps2: float = 3.0  # [chosen] traction limit; the paper states none (see models.md)
    t_delta_s: float = 1.0  # [chosen] minimum time gap t_δ of eq. 8

    def __post_init__(self) -> None:
        w = "road"
        _positive(w, control_zone_m=self.control_zone_m, merging_zone_m=self.merging_zone_m,
                  ds_m=self.ds_m, v_min_mps=self.v_min_mps, v_max_mps=self.v_max_mps,
                  v_exit_mps=self.v_exit_mps, a_max_mps2=self.a_max_mps2,
                  t_delta_s=self.t_delta_s)
        if not isinstance(self.horizon_steps, int) or self.horizon_steps < 2:
            raise ConfigError(f"road.horizon_steps must be an integer >= 2, got {self.horizon_steps!r}")
        _finite(w, a_min_mps2=self.a_min_mps2)
        if self.a_min_mps2 >= 0:
            raise ConfigError(f"road.a_min_mps2 must be negative, got {self.a_min_mps2}")
        if self.v_min_mps >= self.v_max_mps:
            raise ConfigError(
                f"road.v_min_mps ({self.v_min_mps}) must be below road.v_max_mps ({self.v_max_mps})")
        if not self.v_min_mps <= self.v_exit_mps <= self.v_max_mps:
            raise ConfigError(f"road.v_exit_mps ({self.v_exit_mps}) must lie in [v_min, v_max]")
        for name in ("control_zone_m", "merging_zone_m"):
            steps = getattr(self, name) / self.ds_m
            if abs(steps - round(steps)) > 1e-9:
                raise ConfigError(f"road.{name} ({getattr(self, name)}) must be a multiple of ds_m")

    @property
    def entry_step(self) -> int:
        """α1: the grid index of the merging-zone entry, s = L."""
        return round(self.control_zone_m / self.ds_m)

    @property
    def exit_step(self) -> int:
        """α: the grid index of the merging-zone exit, s = L + S (the last step of a trip)."""
        return round((self.control_zone_m + self.merging_zone_m) / self.ds_m)


@dataclass(frozen=True)
class BodyParams:
    """Longitudinal dynamics shared by every type (eq. 3)."""

    mass_kg: float = 1200.0
    rolling_coeff: float = 0.01  # f_r
    drag_kg_per_m: float = 0.47  # f_d = ½ ρ C_d A

    def __post_init__(self) -> None:
        _positive("body", mass_kg=self.mass_kg, rolling_coeff=self.rolling_coeff,
                  drag_kg_per_m=self.drag_kg_per_m)

    @property
    def rolling_force_n(self) -> float:
        return self.rolling_coeff * self.mass_kg * G_MPS2


@dataclass(frozen=True)
class ShevParams:
    """Series hybrid powertrain (paper Table 1, §2.2) and its battery pack."""

    idle_fuel_g_per_s: float = 0.061  # m_f0
    fuel_g_per_kj: float = 0.059  # α_PS: g/s per kW of PS output
    ps_power_max_w: float = 75e3
    ss_power_min_w: float = -15e3  # most negative SS power (charging / regeneration)
    ss_power_max_w: float = 30e3
    # [chosen] pack of eq. 13 (V_oc, R_b, Q_max are not in the paper): a ~1.5 kWh non-plug-in
    # pack whose constrained fit gives a_SOC = -1.944e-7 1/J with R² = 99.89 %, as the paper.
    battery_voc_v: float = 300.0
    battery_resistance_ohm: float = 0.2
    battery_capacity_as: float = 17960.0  # Q_max [A·s] (4.99 Ah; 1.5 kWh at V_oc)
    soc_min: float = 0.4  # [chosen]
    soc_max: float = 0.8  # [chosen]
    soc_initial: float = 0.6  # [chosen]

    def __post_init__(self) -> None:
        w = "shev"
        _positive(w, idle_fuel_g_per_s=self.idle_fuel_g_per_s, fuel_g_per_kj=self.fuel_g_per_kj,
                  ps_power_max_w=self.ps_power_max_w, ss_power_max_w=self.ss_power_max_w,
                  battery_voc_v=self.battery_voc_v,
                  battery_resistance_ohm=self.battery_resistance_ohm,
                  battery_capacity_as=self.battery_capacity_as)
        if self.ss_power_min_w >= 0:
            raise ConfigError(f"shev.ss_power_min_w must be negative, got {self.ss_power_min_w}")
        _check_soc(w, self.soc_min, self.soc_initial, self.soc_max)
        if self.battery_voc_v**2 - 4 * self.ss_power_max_w * self.battery_resistance_ohm <= 0:
            raise ConfigError("shev: the pack cannot deliver ss_power_max_w (V_oc² < 4 P R_b)")


@dataclass(frozen=True)
class CvParams:
    """Conventional vehicle: Willans-line engine, friction brakes only (Han et al. 2019)."""

    # [chosen] a 1.2–1.6 L petrol engine: idle ≈ 0.8 L/h; marginal efficiency ≈ 33 % from fuel
    # (LHV 42.5 MJ/kg) to wheel, i.e. 0.0713 g per kJ at the wheel (≈ 257 g/kWh).
    idle_fuel_g_per_s: float = 0.17  # α0
    fuel_g_per_kj: float = 0.0713  # α1
    power_max_w: float = 75e3

    def __post_init__(self) -> None:
        _positive("cv", idle_fuel_g_per_s=self.idle_fuel_g_per_s,
                  fuel_g_per_kj=self.fuel_g_per_kj, power_max_w=self.power_max_w)


@dataclass(frozen=True)
class BevParams:
    """Battery electric vehicle: battery power P_b = P_m + β P_m² (Pan et al. 2022)."""

    motor_power_max_w: float = 75e3
    motor_power_min_w: float = -30e3  # [chosen] regeneration limit
    loss_coeff_per_w: float = 3.0e-6  # [chosen] β: 9 % loss at 30 kW, 22.5 % at 75 kW
    battery_capacity_j: float = 40 * 3.6e6  # [chosen] 40 kWh
    soc_min: float = 0.1
    soc_max: float = 0.95
    soc_initial: float = 0.6

    def __post_init__(self) -> None:
        w = "bev"
        _positive(w, motor_power_max_w=self.motor_power_max_w,
                  loss_coeff_per_w=self.loss_coeff_per_w,
                  battery_capacity_j=self.battery_capacity_j)
        if self.motor_power_min_w >= 0:
            raise ConfigError(f"bev.motor_power_min_w must be negative, got {self.motor_power_min_w}")
        # regeneration through P_b = P_m + β P_m² only makes sense where dP_b/dP_m > 0
        if 1 + 2 * self.loss_coeff_per_w * self.motor_power_min_w <= 0:
            raise ConfigError("bev: loss_coeff_per_w too large for motor_power_min_w")
        _check_soc(w, self.soc_min, self.soc_initial, self.soc_max)


def _check_soc(where: str, lo: float, start: float, hi: float) -> None:
    _finite(where, soc_min=lo, soc_initial=start, soc_max=hi)
    if not 0 <= lo < hi <= 1:
        raise ConfigError(f"{where}: need 0 <= soc_min < soc_max <= 1, got [{lo}, {hi}]")
    if not lo <= start <= hi:
        raise ConfigError(f"{where}.soc_initial ({start}) must lie in [soc_min, soc_max]")


@dataclass(frozen=True)
class Weights:
    """Objective weights of eq. 27 and its CV/BEV analogues, in physical units.

    J = W_time·Σζ Δs + W_brake·Σ(-F_b) Δs + W_fuel·m_f + W_soc·(ΔSOC)² [+ W_elec·E_batt (BEV)]
    """

    time_per_s: float = 3.0  # W1 [per s]
    brake_per_kj: float = 0.01  # W2 (per kJ of friction-brake work)
    fuel_per_g: float = 1.0  # W3 (sHEV and CV)
    soc_dev: float = 3.0e4  # W4 (per SOC² of deviation over the horizon)
    # [chosen] what the W4 term measures the SOC deviation from. "horizon": SOC(k+N) − SOC(k),
    # eq. 27 as printed, with which a receding horizon drains the battery over a trip (each
    # horizon plans to win the charge back at its end, by regenerating the speed it no longer
    # needs, and that end never comes); "trip": SOC(k+N) − SOC_0, the trip's initial SOC, so a
    # deficit carries over from step to step and is put back.
    soc_reference: str = "trip"
    elec_per_kj: float = 0.0225  # W3 for the BEV: 1 g of fuel ≈ 44 kJ of battery energy
    # [chosen] charge-sustaining terminal term of the sHEV [per unit SOC]: 0 (default) is off;
    # > 0 adds soc_terminal · max(0, SOC_0 − SOC(end) − the kinetic energy above the exit's as
    # charge), where "end" is the exit L+S once the horizon reaches it and the horizon's end
    # before, and charge counts at the pack's rate at its charging limit: an exact penalty that
    # acts as the terminal constraint SOC(end) ≥ SOC_0 when it is above the fuel value of
    # charge (α_PS/|a_SOC| ≈ 303 g per unit SOC); docs/models.md §8
    soc_terminal: float = 0.0

    def __post_init__(self) -> None:
        if self.soc_reference not in ("horizon", "trip"):
            raise ConfigError(f"weights.soc_reference must be 'horizon' or 'trip', got "
                              f"{self.soc_reference!r}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, str):
                continue
            _finite("weights", **{f.name: v})
            if v < 0:
                raise ConfigError(f"weights.{f.name} must be >= 0, got {v}")


@dataclass(frozen=True)
class SolverSettings:
    """Clarabel settings and the convex–concave refinement of the time constraints."""

    max_iter: int = 100
    tol_gap_rel: float = 1e-7
    tol_feas: float = 1e-7
    max_relinearisations: int = 4  # extra solves when a time lower bound needs slack
    slack_penalty_per_s: float = 1e3  # exact-penalty weight on a violated time lower bound
    slack_tol_s: float = 1e-4  # slack below this counts as satisfied
    trapezoid_time: bool = True  # ζ_k ≥ 2/(v_k + v_{k+1}); False: the paper's ζ_k ≥ 1/v_k
    braking_bound: str = "tyre"  # "tyre": F_t + F_b ≥ m a_min (notes); "paper": eq. 4 as printed
    estimate_margin_s: float = 0.05  # margin added to every predecessor time estimate t̂
    linearisation_floor_mps: float = 1.0  # reference speed floor of the time tangents
    # re-linearise when a plan that meets a lateral or opposite (merging-zone) bound has speeds
    # (floored as above) more than this fraction away from the tangent's reference (up to
    # max_relinearisations extra solves)
    relinearise_speed_change: float = 0.2
    # [chosen] the 1/v in the power bounds P_min/v ≤ F ≤ P_max/v and in the BEV loss:
    # "reference": the true 1/v of the reference plan (the previous plan shifted), so ζ buys
    # nothing and the relaxation stays tight; "relaxed": the relaxed ζ, as in eqs. 12 and 17,
    # which lets a plan inflate ζ to get more (regenerative) force than the power allows
    power_bounds: str = "reference"
    # what every time LOWER bound (rear-end eq. 22, lateral eq. 23, opposite eq. 25) is put on:
    # "tangent" (default): a conservative linear estimate of the true time of the planned
    # speeds (docs/models.md §5.4), so inflating ζ helps no bound and the relaxation stays
    # tight; "relaxed": the relaxed time Σζ Δs, as printed, which a plan meets by inflating ζ
    # ("waiting" at full speed) instead of slowing down
    time_bounds: str = "tangent"

    def __post_init__(self) -> None:
        if self.time_bounds not in ("tangent", "relaxed"):
            raise ConfigError(f"solver.time_bounds must be 'tangent' or 'relaxed', got "
                              f"{self.time_bounds!r}")
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ConfigError("solver.max_iter must be a positive integer")
        if not isinstance(self.max_relinearisations, int) or self.max_relinearisations < 0:
            raise ConfigError("solver.max_relinearisations must be an integer >= 0")
        _positive("solver", tol_gap_rel=self.tol_gap_rel, tol_feas=self.tol_feas,
                  slack_penalty_per_s=self.slack_penalty_per_s, slack_tol_s=self.slack_tol_s,
                  linearisation_floor_mps=self.linearisation_floor_mps,
                  relinearise_speed_change=self.relinearise_speed_change)
        _finite("solver", estimate_margin_s=self.estimate_margin_s)
        if self.power_bounds not in ("reference", "relaxed"):
            raise ConfigError(f"solver.power_bounds must be 'reference' or 'relaxed', got "
                              f"{self.power_bounds!r}")
        if self.braking_bound not in ("tyre", "paper"):
            raise ConfigError(f"solver.braking_bound must be 'tyre' or 'paper', got {self.braking_bound!r}")


@dataclass(frozen=True)
class Tolerances:
    """How far a recorded run may miss a rule before its assessment reports a finding.

    Used after the fact only (``launch/analysis/assessment.py``); recorded with the other
    groups, so a log is judged by the tolerances it was run with. The time-bound slack a plan
    may carry is the solver's own ``solver.slack_tol_s``.
    """

    time_s: float = 1e-6  # [s] on every time comparison of the safety rules
    speed_mps: float = 1e-6  # [m/s] on the speed bounds
    exit_speed_rel: float = 1e-3  # [1] |v(L+S) − v̄| up to this fraction of v̄
    step_time_rel: float = 1e-3  # [1] |Δt − 2Δs/(v_k + v_k+1)| up to this fraction of it
    soc: float = 1e-6  # [1] on the SOC bounds
    relax_gap: float = 1e-3  # [1] ζ·v − 1 of a plan: above it the relaxation is not tight

    def __post_init__(self) -> None:
        _positive("tolerances", **dataclasses.asdict(self))


@dataclass(frozen=True)
class SafetySettings:
    """The safe-state rule of a CAV on stale predecessor plans (``vehicle_agent/safe_state.py``).

    A predecessor plan is *stale* at the follower's sim time t when the predecessor's next plan
    (due when it reaches its next grid position, at the plan's own predicted time) is overdue
    by more than ``max_overdue_s``; bounds from a stale plan assume the worst the predecessor
    could have done since: brake at a_min from its last known state to rest, and stand there.
    A CAV that cannot keep such a bound brakes, and at rest holds, re-planning every
    ``hold_step_s``.
    """

    max_overdue_s: float = 0.5  # [s, sim] [chosen] age beyond a plan's due update
    # "stop_ready": the envelope binds once the CAV could not otherwise still stop in time;
    # "envelope": it binds at once; "off": trust every plan (the paper's Assumption 1)
    stale_rule: str = "stop_ready"
    # [s, sim] [chosen] a CAV stopped in the safe state re-plans this often while it stands
    # (one V2X message period): it leaves as soon as the information it waits for is there
    hold_step_s: float = 0.1

    def __post_init__(self) -> None:
        _positive("safety", max_overdue_s=self.max_overdue_s, hold_step_s=self.hold_step_s)
        if self.stale_rule not in ("stop_ready", "envelope", "off"):
            raise ConfigError(f"safety.stale_rule must be 'stop_ready', 'envelope' or 'off', got "
                              f"{self.stale_rule!r}")


@dataclass(frozen=True)
class LimitParams:
    """What one sender may put on a subscriber, at the bus seam (``common/rate_limit.py``).

    A token bucket per sender (a vehicle, by the vid in its keys) and subscription: ``burst``
    messages at once, ``sender_rate_hz`` per second sustained; the rest is dropped and counted
    (``rate_limited``). Sized far above any genuine sender (a plan per MPC step; an advanced
    subscriber's recovery hands over a cache at once), so a genuine run never meets them.
    """

    sender_rate_hz: float = 1000.0  # [1/s wall] [chosen] sustained messages per sender
    sender_burst: int = 1000  # [messages] [chosen] what a sender may send at once

    def __post_init__(self) -> None:
        _positive("limits", sender_rate_hz=self.sender_rate_hz)
        if isinstance(self.sender_burst, bool) or not isinstance(self.sender_burst, int) \
                or self.sender_burst < 1:
            raise ConfigError(f"limits.sender_burst must be an integer >= 1, got "
                              f"{self.sender_burst!r}")


@dataclass(frozen=True)
class Params:
    """Every model parameter, weight and solver setting of a run."""

    road: RoadParams = field(default_factory=RoadParams)
    body: BodyParams = field(default_factory=BodyParams)
    shev: ShevParams = field(default_factory=ShevParams)
    cv: CvParams = field(default_factory=CvParams)
    bev: BevParams = field(default_factory=BevParams)
    weights: Weights = field(default_factory=Weights)
    solver: SolverSettings = field(default_factory=SolverSettings)
    tolerances: Tolerances = field(default_factory=Tolerances)
    safety: SafetySettings = field(default_factory=SafetySettings)
    limits: LimitParams = field(default_factory=LimitParams)

    def __post_init__(self) -> None:
        if self.road.v_min_mps > self.road.v_exit_mps:
            raise ConfigError("road.v_exit_mps below v_min")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "Params":
        return from_mapping(cls, data or {}, "params")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **groups: Mapping[str, Any]) -> "Params":
        """A copy with some fields of some groups replaced: ``p.replace(road={"t_delta_s": 2})``."""
        merged = self.to_dict()
        for group, values in groups.items():
            if group not in merged:
                raise UnknownKeyError("params", [group], list(merged))
            merged[group] = {**merged[group], **values}
        return Params.from_dict(merged)


# Formulation presets: parameter overrides laid over the defaults (``--formulation``,
# ``launch/configuration.py``) before any file or ``--set``. "corrected" is the default
# formulation (docs/models.md); "paper" is the local problem as printed (eqs. 1b, 4, 12, 17,
# 22–27): time lower bounds on Σζ Δs, Euler time, the printed braking bound, power bounds on
# the relaxed ζ, and eq. 27's SOC term from the horizon's start. It is there to show why the
# corrections exist (docs/models.md §5.4, docs/study.md), not to run studies with.
FORMULATIONS: dict[str, dict[str, dict[str, Any]]] = {
    "corrected": {},
    "paper": {"solver": {"time_bounds": "relaxed", "trapezoid_time": False,
                         "braking_bound": "paper", "power_bounds": "relaxed"},
              "weights": {"soc_reference": "horizon"}},
}


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    """Build the dataclass ``cls`` from a mapping, recursing into nested dataclasses.

    Unknown keys raise :class:`UnknownKeyError`; a wrong type raises :class:`ConfigError`.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a table/mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise UnknownKeyError(where, unknown, list(fields))
    hints = get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = from_mapping(hint, value, f"{where}.{name}")
            continue
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if hint in (float, int, str, bool) and not isinstance(value, hint) or (
            hint in (float, int) and isinstance(value, bool)
        ):
            raise ConfigError(
                f"{where}.{name} must be {hint.__name__}, got {type(value).__name__} {value!r}")
        kwargs[name] = value
    return cls(**kwargs)
