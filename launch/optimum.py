"""The centralised reference of a run: one joint convex problem over every CAV and the whole path.

For a log's arrivals (the scenario's ``arrival_s`` and entry speeds) and its recorded crossing
order, :func:`optimise` plans every CAV's whole trip, s = 0 .. L+S, at once, with the DMPC's
own building blocks, so that only the decentralisation differs:

- each CAV's trip is the local problem of ``vehicle_agent/formulation.MpcFormulation`` with a
  horizon of the whole path (N = α steps of Δs from s = 0), set up by the MPC itself
  (``LocalMpc.prepare``: the E box with the exit-speed band at L+S, the SOC / battery bounds,
  the power bounds on the reference's 1/v); its objective is the MPC's (eq. 27 and the CV /
  BEV analogues) with the run's weights;
- its entry time t_i(0) is a variable, t_i(0) ≥ arrival_i, and the wait is priced at W_time
  (so the sum is the whole-trip objective of ``analysis/objective.py``);
- the safety constraints couple the CAVs, for each CAV i and its predecessors in the recorded
  order (``coordinator/ordering.predecessors_in``: h its lane leader, q the last
  perpendicular, p the last opposite): rear-end t_i(n) − t_h(n) ≥ t_δ and ≥ (v_i − v_h)/|a_min|
  at every grid position, merging-zone exclusion t_i(L) ≥ t_q(L+S), opposite order
  t_i(L) ≥ t_p(L) and t_i(L+S) ≥ t_p(L+S), and the entry rule (``neighbours.entry_hold``:
  t_i(0) − t_h(0) ≥ β(0) + margin, and the leader ``safe_entry_gap_m`` ahead at t_i(0));
- each such constraint is "follower's true time ≥ leader's true time + data". The true time
  of a trip is convex in its energies, so the leader's side is put on its relaxed time Δs·Σζ
  (an upper bound on the true time, and convex), and the follower's side on the tangent of its
  true time (``formulation.tangent_time`` at ``mpc.time_tangents``: a lower bound, as in the
  MPC). The product is conservative: a solution meets the true constraints. The tangents are
  re-taken at each solution and the problem re-solved (a convex–concave sequence), from the
  DMPC's own applied trajectories, until the objective and the speeds stop changing. Every
  coupling row carries a slack at the MPC's penalty ``solver.slack_penalty_per_s``.

A convex–concave sequence finds a local optimum, not necessarily the global one. Started from
the DMPC's trajectories (feasible for the first problem), each step can only lower the
objective, so the optimum is at most the DMPC's up to the model–plant difference of the cost.

The optimum's trajectories are turned into plan messages — time from the grid speeds
(trapezoid, as the plant), consumption and SOC from the real plant (``common/plant.Plant``)
applying the optimum's forces from each of its grid states — and judged by the one
assessment (``analysis/assessment.assess``: the same safety checks, the same objective).

Use::

    from signalfree.launch.optimum import optimise, vehicles_of
    with open_log("run.mcap") as log:
        result = optimise(vehicles_of(log), log.params)
    result.iterations, result.assessment.ok, result.assessment.objectives["v03"].total

``--entry`` says how the entries are treated: ``rule`` (the default, as above), ``free``
(t_i(0) ≥ arrival_i and the rear-end rule from s = 0, no entry rule: what the rule costs) or
``log`` (t_i(0) fixed at the run's own entries: only the control zone is optimised, so the gap
is what the receding horizon and the decentralisation cost there).

``signalfree optimum LOG [--json]`` (:func:`command`) prints the DMPC's objective (from the
log, by its assessment), the optimum's and the gap, per vehicle type and in total. Exit codes:
0 done; 2 a log without the ``scenario`` and ``params`` metadata, or with no completed trip;
3 the sequence failed (a solve without a solution).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.params import Params

# How the joint problem treats each CAV's entry into the control zone (``--entry``):
ENTRY_RULE = "rule"  # t_i(0) ≥ arrival_i under the entry rule (the default)
ENTRY_FREE = "free"  # t_i(0) ≥ arrival_i, rear-end rule from s = 0 only: what the rule costs
ENTRY_LOG = "log"  # t_i(0) = the DMPC's own entry: only the control zone is optimised
ENTRY_MODES = (ENTRY_RULE, ENTRY_FREE, ENTRY_LOG)


@dataclass(frozen=True)
class OptimumVehicle:
    """One CAV of the joint problem: what the run gave it (SI)."""

    vid: str
    vtype: str
    direction: str
    order: int  # crossing order, 1 = first
    arrival_s: float  # reached s = 0 [s]
    v0_mps: float  # speed at s = 0
    energy_ref_j: np.ndarray | None = None  # E at s = 0..L+S to start the sequence from [J]
    entry_s: float | None = None  # when the run's CAV entered the control zone [s]


def vehicles_of(log) -> list[OptimumVehicle]:
    """The completed trips of an open ``RunLog`` (:func:`vehicles_of_run`). ConfigError
    without the ``scenario`` and ``params`` metadata."""
    if log.scenario is None or log.params is None:
        raise ConfigError(f"{log.path}: cannot build the optimum: {log.metadata_note}")
    return vehicles_of_run(log.assessment(), log.scenario, log.params)


def vehicles_of_run(assessment, scenario, params: Params) -> list[OptimumVehicle]:
    """The completed trips of an assessed run, in crossing order, each with its scenario
    arrival and its applied energies (the sequence's start). ConfigError without one."""
    specs = {v.vid: v for v in scenario.vehicles}
    mass = params.body.mass_kg
    out = []
    for vid in assessment.travel:
        trip, spec = assessment.trips[vid], specs.get(vid)
        if spec is None:
            continue
        out.append(OptimumVehicle(vid, trip.vtype, trip.direction, trip.order, spec.arrival_s,
                                  float(trip.v_mps[0]), 0.5 * mass * trip.v_mps**2,
                                  float(trip.t_s[0])))
    if not out:
        raise ConfigError("no completed trip of the scenario to optimise")
    return sorted(out, key=lambda v: (v.order, v.vid))


@dataclass
class OptimumResult:
    """What :func:`optimise` found."""

    vehicles: list[OptimumVehicle]
    plans: dict[str, list]  # vid -> PlanMessage per grid step (the optimum as a record)
    assessment: Any  # analysis.assessment.Assessment of the optimum's record
    iterations: int
    converged: bool
    objective_history: list[float]  # the joint problem's objective after each solve
    max_slack_s: float  # the largest coupling slack left in the last solve [s]
    solve_s: list[float] = field(default_factory=list)  # wall time of each solve [s]
    solve_cpu_s: list[float] = field(default_factory=list)  # CPU time of each solve [s]
    build_s: float = 0.0  # building the problem [s, wall]
    plant_mismatch_j: float = 0.0  # largest |E_plant − E_optimum| after a step [J]
    solution: dict[str, Any] = field(default_factory=dict, repr=False)  # JointProblem.solve()


class JointProblem:
    """The joint problem of ``vehicles`` (in crossing order), built once with Parameters."""

    def __init__(self, vehicles: Sequence[OptimumVehicle], params: Params, *,
                 entry: str = ENTRY_RULE, entry_margin_s: float | None = None) -> None:
        import cvxpy as cp

        from signalfree.common.fits import velocity_upper_fit
        from signalfree.common.scenario import DEFAULT_ENTRY_MARGIN_S, entry_gap_s
        from signalfree.coordinator.ordering import Arrival, predecessors_in
        from signalfree.vehicle_agent.formulation import tangent_time
        from signalfree.vehicle_agent.mpc import LocalMpc

        self.vehicles = list(vehicles)
        self.params = params
        road = params.road
        self.N = N = road.exit_step  # the whole path: positions 1..α are E's N variables
        self.long = params.replace(road={"horizon_steps": N})
        if entry not in ENTRY_MODES:
            raise ConfigError(f"entry must be one of {', '.join(ENTRY_MODES)}, got {entry!r}")
        if entry == ENTRY_LOG and any(v.entry_s is None for v in vehicles):
            raise ConfigError("entry 'log' needs every vehicle's recorded entry_s")
        self.entry = entry
        self.margin_s = DEFAULT_ENTRY_MARGIN_S if entry_margin_s is None else entry_margin_s
        ds = road.ds_m
        n = len(self.vehicles)
        self.mpcs = [LocalMpc(v.vtype, self.long, fast=False) for v in self.vehicles]
        forms = [m.form for m in self.mpcs]
        self.forms = forms
        self.t0 = cp.Variable(n, name="t_entry")
        self.slack = cp.Variable((n, 3), name="slack_s", nonneg=True)  # rear, β, zone
        P = cp.Parameter
        self.tau_c = [P(N, name=f"tau_c{i}") for i in range(n)]
        self.g_prev = [P(N, name=f"g_prev{i}") for i in range(n)]
        self.g_next = [P(N, name=f"g_next{i}") for i in range(n)]
        self.gap_w = [P(N + 1, name=f"gap_w{i}", nonneg=True) for i in range(n)]
        zero = np.zeros(1)
        lo, up = [], []  # each CAV's time at positions 0..N: tangent (≤ true), relaxed (≥ true)
        for i, f in enumerate(forms):
            rel = tangent_time(self.tau_c[i], self.g_prev[i], self.g_next[i], f.E)
            lo.append(self.t0[i] + cp.hstack([zero, rel]))
            up.append(self.t0[i] + cp.hstack([zero, ds * cp.cumsum(f.zeta)]))
        arrivals = [Arrival(v.vid, v.direction, 0.0, v.v0_mps) for v in self.vehicles]
        index = {v.vid: i for i, v in enumerate(self.vehicles)}
        fit = velocity_upper_fit(params.body.mass_kg, road.v_min_mps, road.v_max_mps)
        a_brake = abs(road.a_min_mps2)
        k_in, k_out = road.entry_step, road.exit_step
        arrival = np.array([v.arrival_s for v in self.vehicles])
        cons = [self.t0 >= arrival]
        if entry == ENTRY_LOG:
            cons.append(self.t0 == np.array([v.entry_s for v in self.vehicles]))
        self.leader: list[int | None] = []
        for i, v in enumerate(self.vehicles):
            cons += forms[i].problem.constraints
            h, q, p = (None if x is None else index[x] for x in predecessors_in(arrivals, i))
            self.leader.append(h)
            s_rear, s_beta, s_zone = self.slack[i, 0], self.slack[i, 1], self.slack[i, 2]
            if h is not None:
                cons += [self.t0[i] >= self.t0[h] + road.t_delta_s,
                         lo[i][1:] + s_rear >= up[h][1:] + road.t_delta_s,
                         # β: t_i − t_h ≥ (v_i − v_h)/|a_min|, v_i ≤ f*(E_i), v_h ≥ w_h
                         lo[i][1:] - forms[i].k_beta * forms[i].E + s_beta
                         >= up[h][1:] + (fit.a0_mps - forms[h].wv) / a_brake]
                if entry == ENTRY_RULE:
                    gap = entry_gap_s(v.v0_mps, self.vehicles[h].v0_mps, road,
                                      params.body.mass_kg, self.margin_s, fit)
                    cons += [self.t0[i] >= self.t0[h] + gap,
                             self.t0[i] >= self.gap_w[i] @ up[h]]
            if q is not None:
                cons.append(lo[i][k_in] + s_zone >= up[q][k_out])
            if p is not None:
                cons += [lo[i][k_in] + s_zone >= up[p][k_in],
                         lo[i][k_out] + s_zone >= up[p][k_out]]
        w = params.weights
        cost = (sum(f.problem.objective.expr for f in forms)
                + w.time_per_s * cp.sum(self.t0 - arrival)
                + params.solver.slack_penalty_per_s * cp.sum(self.slack))
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def set_reference(self, refs_kj: Sequence[np.ndarray]) -> None:
        """Take the tangents (and the power bounds' 1/v, and the entry rule's gap position)
        at ``refs_kj``: each CAV's E [kJ] at positions 0..N."""
        from signalfree.common.plant import VehicleState
        from signalfree.vehicle_agent.mpc import TimeBounds, time_tangents
        from signalfree.vehicle_agent.neighbours import safe_entry_gap_m

        road, mass = self.params.road, self.params.body.mass_kg
        for i, (v, mpc, ref) in enumerate(zip(self.vehicles, self.mpcs, refs_kj)):
            ref = np.asarray(ref, dtype=float).copy()
            soc = {"shev": self.params.shev.soc_initial,
                   "bev": self.params.bev.soc_initial}.get(v.vtype)
            state = VehicleState(0, 0.0, 0.5 * mass * v.v0_mps**2, soc, 0.0, 0.0)
            ref[0] = state.energy_j / 1e3
            mpc.prepare(state, TimeBounds.none(self.N), ref)
            tau_c, g_prev, g_next, _ = time_tangents(ref, self.long)
            self.tau_c[i].value, self.g_prev[i].value = tau_c, g_prev
            self.g_next[i].value = g_next
            weights = np.zeros(self.N + 1)
            h = self.leader[i]
            if h is not None:
                v_h = np.sqrt(2.0 * np.asarray(refs_kj[h], dtype=float) * 1e3 / mass)
                # entry_hold's condition 2 on the leader's (reference) grid speeds: the first
                # interval k at whose end the leader is the gap ahead, interpolated within it
                weights[-1] = 1.0
                for k in range(self.N):
                    need = safe_entry_gap_m(v.v0_mps, float(v_h[k]), self.params) / road.ds_m - k
                    if need <= 0.0:
                        weights[-1] = 0.0
                        weights[k] = 1.0
                        break
                    if need < 1.0:
                        weights[-1] = 0.0
                        weights[k], weights[k + 1] = 1.0 - need, need
                        break
            self.gap_w[i].value = weights

    def solve(self) -> dict[str, Any]:
        """One solve; the values, or SignalfreeError without a solution."""
        import cvxpy as cp

        sv = self.params.solver
        try:
            self.problem.solve(solver=cp.CLARABEL, ignore_dpp=True, max_iter=max(sv.max_iter, 200),
                               tol_gap_rel=1e-8, tol_gap_abs=1e-8, tol_feas=1e-8)
        except cp.error.SolverError as exc:
            raise SignalfreeError(f"the joint problem failed to solve: {exc}") from exc
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            raise SignalfreeError(f"the joint problem ended {self.problem.status}")
        out = []
        for v, f in zip(self.vehicles, self.forms):
            vals = {k: np.asarray(x.value, dtype=float) for k, x in f.variables().items()}
            out.append(f.complete(vals, 0.5 * self.params.body.mass_kg * v.v0_mps**2 / 1e3))
        return {"objective": float(self.problem.value), "t0": np.asarray(self.t0.value),
                "slack": np.asarray(self.slack.value), "vehicles": out,
                "status": self.problem.status}


def _record(vehicles, sol, params: Params) -> tuple[dict[str, list], float]:
    """The optimum as plan messages per CAV (see the module docstring), and the largest
    |E_plant − E_optimum| after one step [J]."""
    from signalfree.common.messages import STATUS_EXIT, STATUS_OPTIMAL, PlanMessage
    from signalfree.common.plant import Plant, StepInput, VehicleState

    mass, ds = params.body.mass_kg, params.road.ds_m
    plans: dict[str, list] = {}
    worst = 0.0
    for v, t0, vals in zip(vehicles, sol["t0"], sol["vehicles"]):
        e = np.concatenate([[0.5 * mass * v.v0_mps**2], vals["E"] * 1e3])  # [J]
        speed = np.sqrt(2.0 * np.maximum(e, 0.0) / mass)
        t = float(t0) + np.concatenate([[0.0], np.cumsum(2.0 * ds / (speed[:-1] + speed[1:]))])
        plant = Plant(v.vtype, params)
        state = plant.initial_state(float(t[0]), v.v0_mps)
        msgs = []
        for k in range(e.size):
            last = k == e.size - 1
            msgs.append(PlanMessage(
                vid=v.vid, order=v.order, direction=v.direction, vtype=v.vtype, k=k,
                t=float(t[k]), v=float(speed[k]), fuel_g=state.fuel_g, elec_J=state.elec_j,
                soc=state.soc, pred_t=(), pred_E=(), solve_ms=0.0,
                status=STATUS_EXIT if last else STATUS_OPTIMAL, pid=0))
            if last:
                break
            anchored = VehicleState(k, float(t[k]), float(e[k]), state.soc, state.fuel_g,
                                    state.elec_j)
            inp = StepInput(float(vals["F1"][k] * 1e3), float(vals["F2"][k] * 1e3),
                            float(min(vals["Fb"][k], 0.0) * 1e3))
            state, _ = plant.step(anchored, inp)
            worst = max(worst, abs(state.energy_j - float(e[k + 1])))
        plans[v.vid] = msgs
    return plans, worst


def optimise(vehicles: Sequence[OptimumVehicle], params: Params, *, entry: str = ENTRY_RULE,
             entry_margin_s: float | None = None, max_iterations: int = 30,
             rel_tol: float = 5e-5, speed_tol_mps: float | None = None, scenario=None,
             progress=None) -> OptimumResult:
    """The convex–concave sequence of the joint problem (see the module docstring).

    Starts from each vehicle's ``energy_ref_j`` (else constant speed v0) and stops when the
    objective changes by less than ``rel_tol`` (relative; the default 5e-5 is ~0.05 on the
    paper's 20 CAVs, whose sequence then still descends by about as much again: it converges
    linearly, ~0.8 per solve) with every slack under ``solver.slack_tol_s`` (and, if
    ``speed_tol_mps`` is given, no planned speed moved by more); or after ``max_iterations``
    solves (``converged`` False).
    """
    from signalfree.launch.analysis.assessment import assess

    t_build = time.perf_counter()
    joint = JointProblem(vehicles, params, entry=entry, entry_margin_s=entry_margin_s)
    road, mass = params.road, params.body.mass_kg
    e_min = 0.5 * mass * road.v_min_mps**2 / 1e3
    e_max = 0.5 * mass * road.v_max_mps**2 / 1e3
    refs = []
    for v in vehicles:
        if v.energy_ref_j is not None and len(v.energy_ref_j) == joint.N + 1:
            refs.append(np.clip(np.asarray(v.energy_ref_j, dtype=float) / 1e3, e_min, e_max))
        else:
            refs.append(np.full(joint.N + 1, 0.5 * mass * v.v0_mps**2 / 1e3))
    build_s = 0.0
    history: list[float] = []
    solve_s: list[float] = []
    solve_cpu: list[float] = []
    converged = False
    sol = None
    for it in range(max_iterations):
        joint.set_reference(refs)
        t0, c0 = time.perf_counter(), time.process_time()
        sol = joint.solve()
        solve_s.append(time.perf_counter() - t0)
        solve_cpu.append(time.process_time() - c0)
        if it == 0:
            build_s = t0 - t_build
        history.append(sol["objective"])
        new = [np.concatenate([[r[0]], np.clip(x["E"], e_min, e_max)])
               for r, x in zip(refs, sol["vehicles"])]
        moved = max(float(np.max(np.abs(np.sqrt(2e3 * a / mass) - np.sqrt(2e3 * b / mass))))
                    for a, b in zip(new, refs))
        refs = new
        if progress is not None:
            progress(it, sol["objective"], moved)
        slack_ok = float(np.max(sol["slack"])) <= params.solver.slack_tol_s
        if (len(history) > 1 and slack_ok and (speed_tol_mps is None or moved <= speed_tol_mps)
                and abs(history[-1] - history[-2]) <= rel_tol * abs(history[-1])):
            converged = True
            break
    plans, mismatch = _record(vehicles, sol, params)
    assessment = assess(plans, params, scenario=scenario)
    return OptimumResult(list(vehicles), plans, assessment, len(history), converged, history,
                         float(np.max(sol["slack"])), solve_s, solve_cpu, build_s, mismatch, sol)


# -- the comparison -----------------------------------------------------------------------
TERMS = ("time", "brake", "energy", "soc", "total")  # weighted (TripObjective)
# a gap below −this fraction of the optimum is reported as negative; above it, it is the
# solver's and the plant accounting's noise (~1e-7 of the cost)
NEGATIVE_REL = 1e-5
QUANTITIES = ("entry_delay_s", "control_zone_s", "brake_kj", "fuel_g", "elec_kj")  # summed


def _sums(objectives, vids) -> dict[str, float]:
    rows = [objectives[v] for v in vids]
    out = {term: math.fsum(getattr(o, term) for o in rows) for term in TERMS + QUANTITIES}
    out["n"] = len(rows)
    return out


def comparison(dmpc_objectives, optimum_objectives, vehicles) -> dict[str, Any]:
    """Per vehicle type and in total: the DMPC's and the optimum's summed objective terms and
    the gap (DMPC − optimum, and relative to the optimum)."""
    groups: dict[str, list[str]] = {}
    for v in vehicles:
        if v.vid in dmpc_objectives and v.vid in optimum_objectives:
            groups.setdefault(v.vtype, []).append(v.vid)
    groups_all = [vid for vids in groups.values() for vid in vids]

    def row(vids):
        d, o = _sums(dmpc_objectives, vids), _sums(optimum_objectives, vids)
        gap = d["total"] - o["total"]
        return {"n": d["n"], "dmpc": d, "optimum": o, "gap": gap,
                "gap_rel": gap / o["total"] if o["total"] else None}

    return {"by_type": {t: row(vids) for t, vids in sorted(groups.items())},
            "total": row(groups_all)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP log of a run (with its scenario "
                                                   "and params metadata)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--entry", choices=ENTRY_MODES, default=ENTRY_RULE,
                        help="each CAV's entry time: 'rule' (default) any t ≥ its arrival under "
                             "the entry rule; 'free' any t ≥ its arrival, the rear-end rule "
                             "from s = 0 only (what the entry rule costs); 'log' the run's own "
                             "entries (only the control zone is optimised)")
    parser.add_argument("--max-iterations", type=int, default=30, metavar="N",
                        help="most solves of the convex–concave sequence (default 30)")
    parser.add_argument("--rel-tol", type=float, default=5e-5, metavar="R",
                        help="stop once a solve changes the objective by less than this "
                             "fraction (default 5e-5)")
    parser.add_argument("--progress", action="store_true",
                        help="one line per solve on stderr")


def _print_table(out: dict[str, Any]) -> None:
    print(f"optimum of {out['log']}: {out['n_vehicles']} CAVs, "
          f"{out['iterations']} solves ({'converged' if out['converged'] else 'NOT converged'}"
          f", {sum(out['solve_cpu_s']):.1f} s CPU solving, {out['build_s']:.1f} s building), "
          f"entries: {out['entry']}; largest slack "
          f"{out['max_slack_s']:.2g} s; optimum {'SAFE' if out['optimum_ok'] else 'UNSAFE'} "
          f"by the assessment")
    head = (f"{'type':<6}{'n':>4}  {'DMPC':>10}{'optimum':>10}{'gap':>9}{'gap %':>8}   "
            f"{'time':>15}{'brake':>13}{'energy':>15}{'soc':>13}")
    print(head)
    rows = list(out["by_type"].items()) + [("total", out["total"])]
    for name, r in rows:
        d, o = r["dmpc"], r["optimum"]
        rel = "-" if r["gap_rel"] is None else f"{100 * r['gap_rel']:+.2f}"
        terms = "".join(f"{d[t]:>7.2f}/{o[t]:<7.2f}" for t in ("time", "brake", "energy", "soc"))
        print(f"{name:<6}{r['n']:>4}  {d['total']:>10.2f}{o['total']:>10.2f}{r['gap']:>9.2f}"
              f"{rel:>8}   {terms}")
    t = out["total"]
    n = max(t["n"], 1)
    print(f"mean entry delay {t['dmpc']['entry_delay_s'] / n:.3f} s (DMPC) / "
          f"{t['optimum']['entry_delay_s'] / n:.3f} s (optimum); mean control-zone time "
          f"{t['dmpc']['control_zone_s'] / n:.3f} s / {t['optimum']['control_zone_s'] / n:.3f} s")
    print("terms: DMPC/optimum; cost = the MPC's objective over each trip, time counted from "
          "arrival (launch/analysis/objective.py)")
    negative = [name for name, r in rows
                if r["gap"] < -NEGATIVE_REL * abs(r["optimum"]["total"])]
    if negative:
        print(f"the gap is negative ({', '.join(negative)}): the sequence found a local "
              "optimum worse than the DMPC's run there (a convex–concave sequence is not a "
              "global method, and the cost is the plant's, the optimum plans on the model)")


def command(args: argparse.Namespace) -> int:
    from signalfree.launch.jsonsafe import json_safe
    from signalfree.launch.logs import open_log

    if args.max_iterations < 1:
        raise ConfigError("--max-iterations must be >= 1")
    if not (math.isfinite(args.rel_tol) and args.rel_tol > 0):
        raise ConfigError("--rel-tol must be a positive number")
    with open_log(args.log) as log:
        vehicles = vehicles_of(log)
        dmpc = log.assessment()
        params, scenario = log.params, log.scenario

    def progress(it, value, moved):
        if args.progress:
            print(f"solve {it + 1}: objective {value:.6f}, speeds moved {moved:.3g} m/s",
                  file=sys.stderr)

    result = optimise(vehicles, params, entry=args.entry,
                      entry_margin_s=scenario.entry_margin_s,
                      max_iterations=args.max_iterations, rel_tol=args.rel_tol,
                      scenario=scenario, progress=progress)
    cmp = comparison(dmpc.objectives, result.assessment.objectives, vehicles)
    out = {"log": str(args.log), "n_vehicles": len(vehicles), "iterations": result.iterations,
           "converged": result.converged, "solve_s": result.solve_s,
           "solve_cpu_s": result.solve_cpu_s, "build_s": result.build_s,
           "objective_history": result.objective_history, "max_slack_s": result.max_slack_s,
           "plant_mismatch_j": result.plant_mismatch_j, "entry": args.entry,
           "optimum_ok": result.assessment.ok,
           "optimum_violations": [f.message for f in result.assessment.verdict.violations],
           "optimum_warnings": {k: n for k, n in result.assessment.verdict.counts().items()
                                if n},
           "dmpc_ok": dmpc.ok, **cmp,
           "vehicles": {v.vid: {"vtype": v.vtype, "dmpc": dmpc.objectives[v.vid].to_dict(),
                                "optimum": result.assessment.objectives[v.vid].to_dict()}
                        for v in vehicles if v.vid in result.assessment.objectives
                        and v.vid in dmpc.objectives}}
    if args.json:
        print(json.dumps(json_safe(out)))
    else:
        _print_table(out)
    return 0
