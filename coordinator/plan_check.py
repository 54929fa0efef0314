"""What makes a plan believable before the coordinator relays it. Pure functions, no I/O.

A plan a dependent follows must be one its sender could have made: every number finite, the
step index moving forward (gaps allowed: plans can be lost), time moving forward, the predicted
times starting at the plan's own time and increasing, speeds and kinetic energies within the
road's limits (with :data:`SPEED_TOLERANCE`, which genuine plans, fallback tails and braking
included, stay well inside), the same vehicle type as announced, cumulative fuel never going
back, and no faster than the speed limit between two of the sender's plans. A plan that fails
is dropped with one of the ``DropReason.PLAN_*`` reasons, so its dependents treat it as
missing (the age-of-information rule), exactly as a lost one.

Use::

    limits = PlanLimits.of(params)            # or None: the checks that need no parameters
    reason, detail = check_plan(plan, previous, vtype="cv", limits=limits)
    if reason is not None: ...                # drop it
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from signalfree.common.messages import STATUS_EXIT, PlanMessage
from signalfree.common.vocabulary import DropReason

SPEED_TOLERANCE = 0.05  # a plan's speeds may exceed v_max by 5 % (genuine ones: < 0.1 %)
TIME_MATCH_S = 1e-6  # [s] pred_t[0] must equal t to this
FUEL_BACK_G = 1e-9  # [g] cumulative fuel may not decrease by more than rounding


@dataclass(frozen=True)
class PlanLimits:
    v_max_mps: float  # the road's speed limit [m/s]
    mass_kg: float
    ds_m: float  # the grid's step [m]
    exit_step: int  # k of the exit plan, (L+S)/Δs

    @classmethod
    def of(cls, params) -> PlanLimits:
        """From a ``common.params.Params``."""
        return cls(params.road.v_max_mps, params.body.mass_kg, params.road.ds_m,
                   params.road.exit_step)

    @property
    def v_cap_mps(self) -> float:
        return self.v_max_mps * (1.0 + SPEED_TOLERANCE)

    @property
    def e_cap_j(self) -> float:
        return 0.5 * self.mass_kg * self.v_cap_mps ** 2


def _numbers(plan: PlanMessage):
    yield "t", plan.t
    yield "v", plan.v
    yield "fuel_g", plan.fuel_g
    yield "elec_J", plan.elec_J
    if plan.soc is not None:
        yield "soc", plan.soc
    yield "solve_ms", plan.solve_ms
    yield "relax_gap", plan.relax_gap
    yield "slack_s", plan.slack_s
    for i, x in enumerate(plan.pred_t):
        yield f"pred_t[{i}]", x
    for i, x in enumerate(plan.pred_E):
        yield f"pred_E[{i}]", x


def check_plan(plan: PlanMessage, previous: PlanMessage | None, *, vtype: str | None = None,
               limits: PlanLimits | None = None) -> tuple[DropReason | None, str]:
    """(None, "") if ``plan`` may be relayed after ``previous`` (its sender's last accepted
    plan, or None); else (reason, detail)."""
    for name, x in _numbers(plan):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            return DropReason.PLAN_NOT_FINITE, f"{name} = {x!r}"
    if vtype is not None and plan.vtype != vtype:
        return DropReason.PLAN_INCONSISTENT, f"vtype {plan.vtype}, announced {vtype}"
    if plan.pred_t:
        if abs(plan.pred_t[0] - plan.t) > TIME_MATCH_S:
            return DropReason.PLAN_TIME_ORDER, f"pred_t[0] {plan.pred_t[0]} != t {plan.t}"
        for i in range(1, len(plan.pred_t)):
            if not plan.pred_t[i] > plan.pred_t[i - 1]:
                return DropReason.PLAN_TIME_ORDER, f"pred_t[{i}] does not increase"
    elif plan.status != STATUS_EXIT:
        return DropReason.PLAN_INCONSISTENT, "no predicted times in a plan that is no exit"
    if plan.v < 0 or any(e < 0 for e in plan.pred_E):
        return DropReason.PLAN_SPEED, "a negative speed or kinetic energy"
    if limits is not None:
        if plan.v > limits.v_cap_mps:
            return DropReason.PLAN_SPEED, f"v = {plan.v} m/s above {limits.v_cap_mps:.3g}"
        if any(e > limits.e_cap_j for e in plan.pred_E):
            return DropReason.PLAN_SPEED, f"a planned speed above {limits.v_cap_mps:.3g} m/s"
        if plan.k > limits.exit_step:
            return DropReason.PLAN_INCONSISTENT, f"k = {plan.k} past the exit step"
    if previous is not None:
        if not plan.t > previous.t:
            return DropReason.PLAN_TIME_ORDER, f"t {plan.t} after t {previous.t}"
        if plan.fuel_g < previous.fuel_g - FUEL_BACK_G:
            return DropReason.PLAN_INCONSISTENT, "cumulative fuel went back"
        if limits is not None:
            fastest_s = (plan.k - previous.k) * limits.ds_m / limits.v_cap_mps
            if plan.t - previous.t < fastest_s:
                return DropReason.PLAN_INCONSISTENT, (
                    f"{plan.k - previous.k} steps in {plan.t - previous.t:.3g} s: faster "
                    f"than the speed limit")
    return None, ""
