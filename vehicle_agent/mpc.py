"""The local MPC of one CAV, as its controller uses it: ``LocalMpc`` and its result types.

``LocalMpc.solve(state, bounds)`` plans the horizon from the measured state and returns an
:class:`MpcResult`: status, first input, predicted true times and energies, solve time,
iterations. One step's work, in order:

- the reference plan (the previous plan shifted one step, else constant speed), and the tangent
  of the true step times at it (``docs/models.md`` §5.4);
- the Parameters of the problem (``formulation.MpcFormulation``, eqs. 22–27): the E box with
  the terminal-speed band (``EXIT_BAND_KJ``) at and past L+S, the time lower bounds from
  ``TimeBounds`` relative to t(k), the SOC / battery-energy bounds;
- a solve, through the Clarabel fast path (``clarabel_fastpath.ClarabelPath``, the default) or
  through ``problem.solve`` (``fast=False``), with the same settings (``LEAN_OPTS``, repeated
  with ``ROBUST_OPTS`` when it does not end ``Solved``);
- when the bounds need more delay than the tangent allows, or the plan meets a merging-zone
  bound far from where the tangent is accurate, the solve is repeated at its own solution
  (convex–concave procedure), up to ``solver.max_relinearisations`` times;
- the result, with its status mapped to the plan statuses of ``common/messages.py``
  (``optimal``, ``inaccurate``, ``slack``). ``solve`` never raises for a numerical failure:
  without a solution it returns a fallback (``fallback_tail``: the previous plan's tail;
  ``fallback_brake``: hard braking toward v_min), see ``docs/models.md`` §7.

Use::

    mpc = LocalMpc("shev", params)
    result = mpc.solve(state, TimeBounds.none(params.road.horizon_steps))
    result.status, result.first_input, result.pred_t_s, result.pred_energy_j
    mpc.reset()  # a new trip: forget the previous plan
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from signalfree.common.messages import (
    STATUS_FALLBACK_BRAKE,
    STATUS_FALLBACK_TAIL,
    STATUS_INACCURATE,
    STATUS_OPTIMAL,
    STATUS_SLACK,
)
from signalfree.common.models import energy_step_coefficients
from signalfree.common.params import Params
from signalfree.common.plant import StepInput, VehicleState
from signalfree.common.vocabulary import VEHICLE_TYPES
from signalfree.vehicle_agent.clarabel_fastpath import ClarabelPath, clarabel_settings
from signalfree.vehicle_agent.formulation import KJ, KN, MpcFormulation

INACTIVE_S = -1.0e3  # right-hand side of a time lower bound that does not apply [s]
EXIT_BAND_KJ = 1e-4  # half-width of the terminal-speed band on E [kJ] (0.1 J)

# Clarabel settings (the tolerances come from ``SolverSettings``). Iterative refinement of the
# KKT solves costs about as much as the rest of a solve here; without it, a smaller static
# regularisation keeps each Newton step as accurate (plans as close to a 1e-10 solve as with
# Clarabel's defaults). A solve that does not end ``Solved`` so is repeated with the defaults.
LEAN_OPTS = {"presolve_enable": False,  # keeps Clarabel's data update available
             "iterative_refinement_enable": False, "static_regularization_constant": 1e-9}
ROBUST_OPTS = {"iterative_refinement_enable": True, "static_regularization_constant": 1e-8}


@dataclass(frozen=True)
class TimeBounds:
    """Predecessor data for one solve (SI). Arrays cover positions k+1..k+N; NaN = no bound."""

    rear_t_s: np.ndarray  # t_h at each position (leader's applied / planned / extrapolated)
    rear_v_mps: np.ndarray  # v_h at each position (known data in β)
    lateral_exit_t_s: float | None = None  # t̂_q(L+S)
    opposite_entry_t_s: float | None = None  # t̂_p(L)
    opposite_exit_t_s: float | None = None  # t̂_p(L+S)

    @classmethod
    def none(cls, horizon: int) -> "TimeBounds":
        nan = np.full(horizon, np.nan)
        return cls(nan, nan.copy())


@dataclass(frozen=True)
class MpcResult:
    """One step's plan (SI units). ``status`` is one of the plan statuses of ``common/messages.py``
    (``optimal``, ``inaccurate``, ``slack``, ``fallback_tail``, ``fallback_brake``)."""

    status: str
    first_input: StepInput  # [N]
    pred_t_s: np.ndarray  # N+1 true times of the planned speeds, from position k
    pred_energy_j: np.ndarray  # N+1 planned kinetic energies, from position k
    zeta_s_per_m: np.ndarray  # N relaxed time variables
    solve_ms: float  # wall time of the whole step's optimisation
    clarabel_ms: float  # of which inside Clarabel's solve()
    iterations: int  # Clarabel iterations, summed over the solves of this step
    solves: int  # 1 + re-linearisations
    relax_gap: float  # max ζ_j·(v_j+v_{j+1})/2 − 1 over the in-road steps of this plan
    slack_s: float  # largest time-bound violation left in the plan [s]
    inputs: np.ndarray = field(repr=False)  # (N, 3) planned forces [N]


def time_tangents(ref_kj: np.ndarray, params: Params
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The tangent of the true step times at a reference plan, and the plan's true 1/v.

    ``ref_kj``: E [kJ] at positions k..k+N (E_k, the measured energy, first). Returns
    (τ_c, g_prev, g_next, ζ_ref) with τ_j ≈ τ_c,j + g_prev,j E_j + g_next,j E_{j+1} (the
    coefficients ``formulation.tangent_time`` takes; E_k's term is folded into τ_c,0 and
    g_prev,0 = 0) and ζ_ref the reference's true time per metre of each step (what the power
    bounds use with ``solver.power_bounds = "reference"``).
    """
    road, ds = params.road, params.road.ds_m
    mass = params.body.mass_kg
    c = 2.0 * KJ / mass  # v² = c·E[kJ]
    e_min_kj = 0.5 * mass * road.v_min_mps**2 / KJ
    floor_kj = 0.5 * mass * params.solver.linearisation_floor_mps**2 / KJ
    trapezoid = params.solver.trapezoid_time
    # Any tangent of the convex τ lies below it, so a floor on the reference speed keeps
    # the bounds conservative while keeping the slopes (and Clarabel's data) moderate.
    e0 = max(float(ref_kj[0]), 1e-12)  # measured, exact: never floored
    u_true = np.sqrt(c * np.maximum(ref_kj, e_min_kj))
    u_true[0] = math.sqrt(c * e0)
    zeta_ref = 2.0 / (u_true[:-1] + u_true[1:]) if trapezoid else 1.0 / u_true[:-1]
    ref_kj = np.maximum(ref_kj, floor_kj)
    ref_kj[0] = e0
    u = np.sqrt(c * ref_kj)
    if trapezoid:
        S = u[:-1] + u[1:]
        tau = 2 * ds / S
        g_prev = -ds * c / (S**2 * u[:-1])
        g_next = -ds * c / (S**2 * u[1:])
    else:
        tau = ds / u[:-1]
        g_prev = -0.5 * tau / ref_kj[:-1]  # τ = Δs (c E)^-½, dτ/dE = −τ / (2E)
        g_next = np.zeros_like(tau)
    tau_c = tau - g_prev * ref_kj[:-1] - g_next * ref_kj[1:]
    tau_c[0] += g_prev[0] * ref_kj[0]  # E_0 is data: fold its term into the constant
    g_prev[0] = 0.0
    return tau_c, g_prev, g_next, zeta_ref


def _set_value(param: cp.Parameter, value) -> None:
    """The plain path's ``put``: the value goes to cvxpy's Parameter."""
    param.value = value


class LocalMpc:
    """The receding-horizon controller of one CAV: set parameters, solve, refine, fall back.

    ``solve`` never raises for a numerical failure: a failed or infeasible solve returns the
    documented fallback (the tail of the previous plan, else hard braking toward v_min) with its
    status, and the caller applies ``first_input`` as usual.
    """

    def __init__(self, vtype: str, params: Params, *, fast: bool = True) -> None:
        if vtype not in VEHICLE_TYPES:
            raise ValueError(f"unknown vehicle type {vtype!r}")
        self.vtype = vtype
        self.p = params
        self.form = MpcFormulation(vtype, params)
        road = params.road
        self.N = road.horizon_steps
        self.mass = params.body.mass_kg
        self.e_min_kj = 0.5 * self.mass * road.v_min_mps**2 / KJ
        self.e_max_kj = 0.5 * self.mass * road.v_max_mps**2 / KJ
        self.e_exit_kj = 0.5 * self.mass * road.v_exit_mps**2 / KJ
        sv = params.solver
        # the same tolerances for every solve; only how each Newton step is computed differs
        self.solver_opts = dict(LEAN_OPTS, max_iter=sv.max_iter, tol_gap_rel=sv.tol_gap_rel,
                                tol_gap_abs=sv.tol_gap_rel, tol_feas=sv.tol_feas)
        self.robust_opts = dict(self.solver_opts, **ROBUST_OPTS)
        self.fast = fast
        self.path = (ClarabelPath(self.form.problem, clarabel_settings(self.solver_opts),
                                  clarabel_settings(self.robust_opts)) if fast else None)
        self._put = self.path.put if fast else _set_value
        self._vars = self.form.variables()
        self._floor_kj = 0.5 * self.mass * sv.linearisation_floor_mps**2 / KJ
        self._prev: MpcResult | None = None
        self._reachable_exit = False  # this solve's exit band is the reachable one
        self._prev_k: int | None = None

    def reset(self) -> None:
        """Forget the previous plan (a new trip)."""
        self._prev, self._prev_k = None, None

    def renew(self) -> None:
        """As a newly built MPC of the same parameters, without building it again (~40–80 ms
        of cvxpy canonicalisation saved): the previous plan, the Clarabel solver and every
        parameter value are forgotten, so the next trip's plans are bit for bit those of a
        new one (``tests/test_mpc_pool.py``)."""
        self.reset()
        self._reachable_exit = False
        if self.path is not None:
            self.path.reset()

    # -- parameters -----------------------------------------------------------------------
    def _reference(self, state: VehicleState) -> np.ndarray:
        """E reference [kJ] at positions k..k+N: the previous plan shifted, or constant speed."""
        e0 = state.energy_j / KJ
        ref = np.full(self.N + 1, max(e0, self.e_min_kj))
        if self._prev is not None and self._prev_k is not None:
            shift = state.k - self._prev_k
            prev = self._prev.pred_energy_j / KJ
            if 0 < shift <= self.N:
                tail = prev[shift:]
                ref[: tail.size] = tail
                ref[tail.size:] = tail[-1]
        ref[0] = e0
        exit_j = self.p.road.exit_step - state.k
        if 0 <= exit_j <= self.N:
            ref[max(exit_j, 1):] = self.e_exit_kj
        return np.clip(ref, self.e_min_kj, self.e_max_kj)

    def _linearise(self, ref_kj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(τ_c, g_prev, g_next): the tangent of the true step times at the reference."""
        tau_c, g_prev, g_next, self._zeta_ref = time_tangents(ref_kj, self.p)
        return tau_c, g_prev, g_next

    def prepare(self, state: VehicleState, bounds: TimeBounds, ref_kj: np.ndarray) -> None:
        """Set every Parameter of ``form.problem`` for a solve from ``state`` under ``bounds``,
        with the time tangents and the power bounds' 1/v at the reference ``ref_kj`` (E [kJ]
        at positions k..k+N). What :meth:`solve` does before each solve; public so that a
        problem built of several formulations (``launch/optimum.py``) sets them the same way."""
        self._set_parameters(state, bounds, self._linearise(np.asarray(ref_kj, dtype=float)))

    def _row_minima(self, tau_c, g_prev, g_next) -> tuple[np.ndarray, np.ndarray]:
        """Smallest values of the linearised t_rel rows (and of t_rel − k_β E) over the E box."""
        e_lo, e_hi = self._e_lo, self._e_hi
        step_min = (tau_c + np.minimum(g_prev * self._lo_prev, g_prev * self._hi_prev)
                    + np.minimum(g_next * e_lo, g_next * e_hi))
        t_min = np.cumsum(step_min)
        return t_min, t_min - self.form.k_beta * e_hi

    def _set_parameters(self, state: VehicleState, bounds: TimeBounds, tangents) -> None:
        f, road, N, put = self.form, self.p.road, self.N, self._put
        e0 = max(state.energy_j / KJ, 1e-12)
        v0 = math.sqrt(f.c_speed * e0)
        self._e0 = e0
        put(f.E0, e0)
        put(f.v0, v0)
        put(f.zeta0_lb, 1.0 / max(v0, 1e-9))
        put(f.zeta_ref, self._zeta_ref)
        n_past = min(max(state.k + 1 + N - road.exit_step, 0), N)  # E_var[j] at or past L+S
        e_lo = np.full(N, self.e_min_kj)
        e_hi = np.full(N, self.e_max_kj)
        if n_past:
            e_lo[N - n_past:] = self.e_exit_kj - EXIT_BAND_KJ
            e_hi[N - n_past:] = self.e_exit_kj + EXIT_BAND_KJ
            if self._reachable_exit:  # v̄ out of reach: exit as fast as it can (a warning)
                e_lo[N - n_past:] = max(self.e_min_kj, 0.5 * self._exit_speed_reach_kj(state))
        self._e_lo, self._e_hi = e_lo, e_hi
        self._lo_prev = np.concatenate([[0.0], e_lo[:-1]])
        self._hi_prev = np.concatenate([[0.0], e_hi[:-1]])
        put(f.E_lo, e_lo)
        put(f.E_hi, e_hi)
        margin = self.p.solver.estimate_margin_s
        t_lb = np.full(N, INACTIVE_S)
        t_beta = np.full(N, INACTIVE_S)
        rear = np.asarray(bounds.rear_t_s, dtype=float)
        have = np.isfinite(rear)
        if have.any():
            t_lb[have] = rear[have] + road.t_delta_s + margin - state.t_s
            vh = np.asarray(bounds.rear_v_mps, dtype=float)
            t_beta[have] = (rear[have] + (f.fit.a0_mps - vh[have]) / abs(road.a_min_mps2)
                            + margin - state.t_s)
        self._last_zone_row = -1  # last row with a lateral or opposite bound
        for step, bound in ((road.entry_step, bounds.lateral_exit_t_s),
                            (road.entry_step, bounds.opposite_entry_t_s),
                            (road.exit_step, bounds.opposite_exit_t_s)):
            j = step - state.k - 1
            if bound is not None and 0 <= j < N:
                t_lb[j] = max(t_lb[j], bound + margin - state.t_s)
                self._last_zone_row = max(self._last_zone_row, j)
        # An inactive row must never bind. The tangent of a slow reference can fall far below
        # zero at high E, so "inactive" is set just under the row's smallest possible value.
        # Steps after the last active row cannot matter: their tangent terms are zeroed, so
        # those rows equal the last active one (or 0 when none is active).
        active = (t_lb != INACTIVE_S) | (t_beta != INACTIVE_S)
        last = int(np.flatnonzero(active)[-1]) if active.any() else -1
        tau_c, g_prev, g_next = tangents
        tau_c, g_prev, g_next = tau_c.copy(), g_prev.copy(), g_next.copy()
        tau_c[last + 1:] = g_prev[last + 1:] = g_next[last + 1:] = 0.0
        put(f.tau_c, tau_c)
        put(f.g_prev, g_prev)
        put(f.g_next, g_next)
        lo_t, lo_beta = self._row_minima(tau_c, g_prev, g_next)
        put(f.t_lb, np.where(t_lb == INACTIVE_S, lo_t - 1.0, t_lb))
        put(f.t_beta, np.where(t_beta == INACTIVE_S, lo_beta - 1.0, t_beta))
        if self.vtype == "shev":
            sh = self.p.shev
            put(f.store_lo, min(sh.soc_min - state.soc, 0.0))
            put(f.store_hi, max(sh.soc_max - state.soc, 0.0))
            trip = self.p.weights.soc_reference == "trip"
            put(f.soc_offset, state.soc - sh.soc_initial if trip else 0.0)
            if self.p.weights.soc_terminal > 0:
                # on the exit's row once the horizon reaches it, else on the horizon's end;
                # every other row gets a value below any SOC change, so it does not bind
                lo = np.full(N, -2.0)
                lo[min(road.exit_step - state.k - 1, N - 1)] = sh.soc_initial - state.soc
                put(f.soc_term_lo, lo)
        elif self.vtype == "bev":
            bev = self.p.bev
            cap_kj = bev.battery_capacity_j / KJ
            put(f.store_lo, min((bev.soc_min - state.soc) * cap_kj, 0.0))
            put(f.store_hi, max((bev.soc_max - state.soc) * cap_kj, 0.0))
        else:
            put(f.store_lo, -1.0)
            put(f.store_hi, 1.0)

    # -- solving --------------------------------------------------------------------------
    def _solve_once(self) -> tuple[str, dict | None, int, float]:
        if self.fast:
            status, x, iters, ms = self.path.solve()
            ok = status in ("Solved", "AlmostSolved") and x is not None and np.all(np.isfinite(x))
            vals = {k: self.path.value(v, x) for k, v in self._vars.items()} if ok else None
            status = (STATUS_OPTIMAL if status == "Solved" else STATUS_INACCURATE) if ok else status
        else:
            status, vals, iters, ms = self._solve_plain()
        if vals is not None:
            vals = self.form.complete(vals, self._e0)
        return status, vals, iters, ms

    def _solve_plain(self) -> tuple[str, dict | None, int, float]:
        """``problem.solve`` through cvxpy, with the fast path's settings and retry."""
        problem = self.form.problem
        t0 = time.perf_counter()
        iters = 0
        for opts in (self.solver_opts, self.robust_opts):
            try:
                problem.solve(solver=cp.CLARABEL, **opts)
            except cp.error.SolverError as exc:
                st = f"error: {exc}"
            else:
                st = problem.status
                iters += problem.solver_stats.num_iters or 0
            if st == cp.OPTIMAL:
                break
        ms = (time.perf_counter() - t0) * 1e3
        if st in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            vals = {k: np.asarray(v.value, dtype=float) for k, v in self._vars.items()}
            return (STATUS_OPTIMAL if st == cp.OPTIMAL else STATUS_INACCURATE), vals, iters, ms
        return st, None, iters, ms

    def solve(self, state: VehicleState, bounds: TimeBounds | None = None) -> MpcResult:
        t_start = time.perf_counter()
        bounds = bounds or TimeBounds.none(self.N)
        st = self.p.solver
        clarabel_ms, iters, solves = 0.0, 0, 0
        vals, status = None, "unsolved"
        ref = self._reference(state)
        self._reachable_exit = False
        for attempt in range(2 + st.max_relinearisations):
            try:
                self.prepare(state, bounds, ref)
                status, vals_i, it, ms = self._solve_once()
            except (ValueError, ArithmeticError, cp.error.SolverError):  # numerical trouble
                break  # keep the best plan so far (if any)
            solves += 1
            iters += it
            clarabel_ms += ms
            if vals_i is None:
                if vals is None and not self._reachable_exit and self._exit_unreachable(state):
                    # a CAV slowed down before the merging zone (a safe state) cannot reach v̄
                    # at L+S: plan for the fastest exit it can still reach instead
                    self._reachable_exit = True
                    continue
                break
            vals = vals_i
            if attempt >= st.max_relinearisations + (1 if self._reachable_exit else 0):
                break
            new_ref = np.concatenate([[state.energy_j / KJ],
                                      np.clip(vals["E"], self.e_min_kj, self.e_max_kj)])
            if float(np.max(vals["sig"])) <= st.slack_tol_s and not self._far_from(ref, new_ref):
                break
            # Either the bounds need more delay than this tangent allows, or the plan met a
            # merging-zone bound far from where the tangent is accurate (the tangent
            # under-estimates the time of a slower plan, so such a plan waits longer than it
            # must, and its followers inherit the wait): re-linearise at the plan
            # (convex–concave procedure).
            ref = new_ref
        solve_ms = (time.perf_counter() - t_start) * 1e3
        if vals is None:
            result = self._fallback(state, solve_ms, clarabel_ms, iters, solves)
        else:
            result = self._result(state, vals, status, solve_ms, clarabel_ms, iters, solves)
        self._prev, self._prev_k = result, state.k
        return result

    def brake(self, state: VehicleState) -> MpcResult:
        """The safe-state fallback as a plan: brake at the tyre limit toward v_min, then hold
        v_min (status ``fallback_brake``); it is the latest the CAV can be at every position
        ahead, so it keeps every time lower bound it can keep (``safe_state``)."""
        t0 = time.perf_counter()
        road = self.p.road
        a_e, b_e = energy_step_coefficients(self.p)
        fr = self.p.body.rolling_force_n
        brake = self.mass * road.a_min_mps2
        e_min = self.e_min_kj * KJ
        e = np.empty(self.N + 1)
        e[0] = state.energy_j
        inputs = np.zeros((self.N, 3))
        for j in range(self.N):
            # brake at the tyre limit; the step that would pass v_min brakes just enough to
            # reach it at its grid point (rest is reached at a position, not part-way)
            force = max(brake, (e_min - a_e * e[j]) / b_e + fr) if e[j] > e_min else 0.0
            inputs[j, 2] = min(force, 0.0)
            e[j + 1] = max(a_e * e[j] + b_e * (inputs[j, 2] - fr), e_min)
        first = StepInput(0.0, 0.0, float(inputs[0, 2]))
        nan = np.full(self.N, np.nan)
        result = MpcResult(STATUS_FALLBACK_BRAKE, first, self._pred_times(state, e), e, nan,
                           (time.perf_counter() - t0) * 1e3, 0.0, 0, 0, 0.0, 0.0, inputs)
        self._prev, self._prev_k = result, state.k
        return result

    def _exit_speed_reach_kj(self, state: VehicleState) -> float:
        """The largest kinetic energy [kJ] the CAV can reach at L+S from ``state`` at a_max."""
        road = self.p.road
        dist = max(road.exit_step - state.k, 0) * road.ds_m
        return (state.energy_j + self.mass * road.a_max_mps2 * dist) / KJ

    def _exit_unreachable(self, state: VehicleState) -> bool:
        """Whether the exit rows are in the horizon and v̄ cannot be reached there."""
        road = self.p.road
        in_horizon = state.k + self.N >= road.exit_step
        return in_horizon and self._exit_speed_reach_kj(state) < self.e_exit_kj + EXIT_BAND_KJ

    def _far_from(self, ref_kj: np.ndarray, plan_kj: np.ndarray) -> bool:
        """Whether a plan's speeds differ from the tangent's reference by more than
        ``solver.relinearise_speed_change`` (relative) before the merging-zone bound.

        Only the lateral and opposite bounds (a wait before the merging zone) are refined:
        there a pessimistic tangent makes a plan crawl far longer than it must, and the crawl
        reaches every later CAV through its predicted times. Behind a leader the same
        pessimism is a margin against the leader braking harder than it announced."""
        last = self._last_zone_row
        if last < 0:
            return False
        floor = self._floor_kj
        v_ref = np.sqrt(np.maximum(ref_kj[1:last + 2], floor))
        v_new = np.sqrt(np.maximum(plan_kj[1:last + 2], floor))
        return bool(np.max(np.abs(v_new - v_ref) / v_ref) > self.p.solver.relinearise_speed_change)

    def _pred_times(self, state: VehicleState, energy_j: np.ndarray) -> np.ndarray:
        """True times of a speed profile (trapezoid per step, exact for constant force)."""
        v = np.sqrt(2.0 * np.maximum(energy_j, 1e-12) / self.mass)
        dt = 2.0 * self.p.road.ds_m / (v[:-1] + v[1:])
        return state.t_s + np.concatenate([[0.0], np.cumsum(dt)])

    def _result(self, state, vals, status, solve_ms, clarabel_ms, iters, solves) -> MpcResult:
        road = self.p.road
        e = np.concatenate([[state.energy_j], vals["E"] * KJ])
        zeta = vals["zeta"]
        v = np.sqrt(2.0 * np.maximum(e, 1e-12) / self.mass)
        inroad = (state.k + np.arange(self.N)) < road.exit_step
        if self.p.solver.trapezoid_time:
            gaps = zeta * 0.5 * (v[:-1] + v[1:]) - 1.0
        else:
            gaps = zeta * v[:-1] - 1.0
        relax_gap = float(np.max(gaps[inroad])) if inroad.any() else 0.0
        slack = float(np.max(vals["sig"]))
        if slack > self.p.solver.slack_tol_s:
            status = STATUS_SLACK
        elif status == STATUS_INACCURATE:
            status = STATUS_INACCURATE
        else:
            status = STATUS_OPTIMAL
        F2 = vals.get("F2", np.zeros(self.N))
        inputs = np.column_stack([vals["F1"], F2, np.minimum(vals["Fb"], 0.0)]) * KN
        first = StepInput(float(inputs[0, 0]), float(inputs[0, 1]), float(inputs[0, 2]))
        return MpcResult(status, first, self._pred_times(state, e), e, zeta, solve_ms,
                         clarabel_ms, iters, solves, relax_gap, max(slack, 0.0), inputs)

    def _fallback(self, state, solve_ms, clarabel_ms, iters, solves) -> MpcResult:
        """The tail of the previous plan if it still covers this step, else hard braking."""
        prev, road = self._prev, self.p.road
        nan = np.full(self.N, np.nan)
        if prev is not None and self._prev_k is not None:
            shift = state.k - self._prev_k
            if 0 < shift < self.N and prev.status not in (STATUS_FALLBACK_BRAKE,):
                inputs = np.vstack([prev.inputs[shift:],
                                    np.repeat(prev.inputs[-1:], shift, axis=0)])
                e = np.concatenate([[state.energy_j], prev.pred_energy_j[shift + 1:],
                                    np.repeat(prev.pred_energy_j[-1:], shift)])
                first = StepInput(*map(float, inputs[0]))
                return MpcResult(STATUS_FALLBACK_TAIL, first, self._pred_times(state, e), e,
                                 nan, solve_ms, clarabel_ms, iters, solves, 0.0, 0.0, inputs)
        # hard braking at the tyre limit toward v_min, then holding v_min
        brake = self.mass * road.a_min_mps2
        a_e, b_e = energy_step_coefficients(self.p)
        fr = self.p.body.rolling_force_n
        e = np.empty(self.N + 1)
        e[0] = state.energy_j
        e_min = self.e_min_kj * KJ
        for j in range(self.N):  # the plant's braking, resistances included
            e[j + 1] = max(a_e * e[j] + b_e * (brake - fr), e_min)
        inputs = np.zeros((self.N, 3))
        inputs[:, 2] = brake
        first = StepInput(0.0, 0.0, brake)
        return MpcResult(STATUS_FALLBACK_BRAKE, first, self._pred_times(state, e), e, nan,
                         solve_ms, clarabel_ms, iters, solves, 0.0, 0.0, inputs)
