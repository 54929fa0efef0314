"""The local MPC: DPP, fast path = fresh solve, neighbour constraints on the APPLIED trajectory,
exit speed, SOC bounds, fallback, relaxation tightness."""

import dataclasses

import numpy as np
import pytest

from signalfree.common.messages import STATUS_EXIT, PlanMessage
from signalfree.common.params import Params
from signalfree.common.plant import VehicleState
from signalfree.vehicle_agent.controller import VehicleController, run_solo
from signalfree.vehicle_agent.mpc import LocalMpc, TimeBounds
from signalfree.vehicle_agent.neighbours import PredecessorTrack, build_bounds, entry_hold

P = Params()
ROAD = P.road
N = ROAD.horizon_steps
M = P.body.mass_kg


def scripted_plans(vid, direction, t0, speeds, *, predict="constant", order=1):
    """Plans of a scripted predecessor that follows ``speeds`` (one per grid point 0..80).

    ``predict="constant"``: each plan predicts its current speed held (so braking is a
    surprise); ``"true"``: each plan predicts the script.
    """
    speeds = np.asarray(speeds, dtype=float)
    dt = 2 * ROAD.ds_m / (speeds[:-1] + speeds[1:])
    times = t0 + np.concatenate([[0.0], np.cumsum(dt)])
    plans = []
    for k in range(ROAD.exit_step + 1):
        common = dict(vid=vid, order=order, direction=direction, vtype="cv", k=k,
                      t=float(times[k]), v=float(speeds[k]), fuel_g=0.0, elec_J=0.0, soc=None,
                      solve_ms=0.0, pid=1)
        if k == ROAD.exit_step:
            plans.append(PlanMessage(**common, pred_t=(), pred_E=(), status=STATUS_EXIT))
            continue
        if predict == "true":
            idx = np.minimum(np.arange(k, k + N + 1), ROAD.exit_step)
            v = speeds[idx]
        else:
            v = np.full(N + 1, speeds[k])
        t = times[k] + np.concatenate([[0.0], np.cumsum(2 * ROAD.ds_m / (v[:-1] + v[1:]))])
        plans.append(PlanMessage(**common, pred_t=tuple(t), pred_E=tuple(0.5 * M * v**2),
                                 status="optimal"))
    return plans, times


def profile(segments):
    """Speeds at grid points from (n_points, v_start, v_end) linear-in-v² segments."""
    out = []
    for n, v0, v1 in segments:
        out += list(np.sqrt(np.linspace(v0**2, v1**2, n)))
    assert len(out) == ROAD.exit_step + 1, len(out)
    return out


def drive(vtype, t0, v0, *, leader=None, lateral=None, opposite=None):
    tracks = {}
    for name, plans in (("leader", leader), ("lateral", lateral), ("opposite", opposite)):
        if plans is not None:
            tr = PredecessorTrack(plans[0].vid, P)
            for m in plans:
                assert tr.add(m)
            tracks[name] = tr
    t_entry = entry_hold(tracks.get("leader"), t0, v0, P)
    ctl = VehicleController(vtype, P, t0_s=t_entry, v0_mps=v0)
    times = [ctl.state.t_s]
    while not ctl.done:
        b = build_bounds(ctl.state, P, leader=tracks.get("leader"),
                         lateral=tracks.get("lateral"), opposite=tracks.get("opposite"))
        step = ctl.step(b.bounds)
        times.append(step.state_after.t_s)
    return ctl, np.array(times)


@pytest.mark.parametrize("vtype", ["shev", "cv", "bev"])
def test_problem_is_dpp(vtype):
    assert LocalMpc(vtype, P).form.problem.is_dpp()


@pytest.mark.parametrize("vtype", ["shev", "cv", "bev"])
def test_fast_resolve_equals_fresh_solve(vtype):
    soc = None if vtype == "cv" else 0.6
    b = TimeBounds(np.full(N, np.nan), np.full(N, np.nan), lateral_exit_t_s=14.0)
    fast = LocalMpc(vtype, P, fast=True)
    for k, v in ((10, 9.0), (11, 9.5), (12, 10.0)):  # re-solves: Clarabel's data is updated
        fast.solve(VehicleState(k, 0.2 * k, 0.5 * M * v**2, soc, 1.0, 0.0), b)
    fresh = LocalMpc(vtype, P, fast=False)  # a new problem, solved through cvxpy
    fresh._prev, fresh._prev_k = fast._prev, fast._prev_k  # the same reference plan
    state = VehicleState(13, 2.8, 0.5 * M * 10.5**2, soc, 1.0, 0.0)
    r1 = fast.solve(state, b)
    r2 = fresh.solve(state, b)
    assert r1.status == r2.status == "optimal"
    np.testing.assert_allclose(r1.pred_energy_j, r2.pred_energy_j, rtol=1e-5)
    np.testing.assert_allclose(r1.pred_t_s, r2.pred_t_s, rtol=1e-6)


@pytest.mark.parametrize("vtype", ["shev", "cv", "bev"])
@pytest.mark.parametrize("v0", [0.1, 5.0, 15.0])
def test_solo_exit_speed_tightness_soc(vtype, v0):
    r = run_solo(vtype, v0, P)
    assert r.v_exit == pytest.approx(ROAD.v_exit_mps, abs=1e-3)
    assert r.max_relax_gap <= 1e-3
    assert r.max_applied_relax_gap <= 1e-3
    assert set(r.status_counts) == {"optimal"}
    if vtype == "shev":
        assert P.shev.soc_min <= r.soc_end <= P.shev.soc_max
    if vtype == "bev":
        assert P.bev.soc_min <= r.soc_end <= P.bev.soc_max
    # a CAV alone at 15 m/s max cannot beat 160 m / 15 m/s
    assert r.travel_time_s >= 160 / 15 - 1e-6


def _gaps(follower_times, leader_times):
    return follower_times - leader_times


@pytest.mark.parametrize("vtype", ["shev", "bev"])
def test_leader_brakes_hard_then_crawls(vtype):
    # cruise 10 m/s, brake at about a_min to 1 m/s, crawl 30 grid steps, accelerate, exit at 10
    speeds = profile([(21, 10, 10), (4, 8, 1), (30, 1, 1), (26, 1.5, 10)])
    leader, lt = scripted_plans("h1", "N", 0.0, speeds)
    ctl, ft = drive(vtype, 1.6, 10.0, leader=leader)
    gap = _gaps(ft, lt)
    assert gap.min() >= ROAD.t_delta_s - 1e-9, (gap.min(), int(gap.argmin()))
    assert ctl.state.speed_mps(M) == pytest.approx(10.0, abs=1e-3)


def test_fast_follower_behind_crawling_leader():
    speeds = profile([(60, 1, 1), (21, 1, 10)])
    leader, lt = scripted_plans("h1", "N", 0.0, speeds, predict="true")
    ctl, ft = drive("cv", 2.0, 15.0, leader=leader)  # entry is held until it is safe
    assert ft[0] > 2.0
    gap = _gaps(ft, lt)
    assert gap.min() >= ROAD.t_delta_s - 1e-9, (gap.min(), int(gap.argmin()))


def test_perpendicular_predecessor_that_must_wait():
    # q crawls through the merging zone late: i must wait several seconds before s = L
    speeds = profile([(70, 10, 3), (11, 3, 10)])
    q, qt = scripted_plans("q1", "E", 5.0, speeds, predict="true")
    q_exit = qt[ROAD.exit_step]
    ctl, ft = drive("shev", 6.0, 12.0, lateral=q)
    solo = run_solo("shev", 12.0, P)
    assert 6.0 + solo.travel_time_s < q_exit  # alone it would be early by seconds
    t_enter = ft[ROAD.entry_step]
    assert t_enter >= q_exit - 1e-9
    assert t_enter - (6.0 + 150 / 12) > 3.0  # it really waited
    assert ctl.state.speed_mps(M) == pytest.approx(10.0, abs=1e-3)
    assert max(s.result.relax_gap for s in ctl.steps) <= 1e-3


def test_opposite_predecessor_order():
    speeds = profile([(81, 6, 6)])
    p_plans, pt = scripted_plans("p1", "S", 0.0, speeds, predict="true")
    ctl, ft = drive("bev", 1.0, 15.0, opposite=p_plans)
    assert ft[ROAD.entry_step] >= pt[ROAD.entry_step]
    assert ft[ROAD.exit_step] >= pt[ROAD.exit_step]


def test_infeasible_state_gives_fallback_not_exception():
    mpc = LocalMpc("shev", P)
    # 20 m/s is above v_max and cannot be braked to 15 m/s within one 2 m step
    state = VehicleState(5, 1.0, 0.5 * M * 20.0**2, 0.6, 0.0, 0.0)
    r = mpc.solve(state, TimeBounds.none(N))
    assert r.status == "fallback_brake"
    assert r.first_input.brake_n == pytest.approx(M * ROAD.a_min_mps2)
    assert len(r.pred_t_s) == N + 1 and np.all(np.diff(r.pred_t_s) > 0)
    # with a previous plan, the tail of that plan is applied
    ok = mpc.solve(VehicleState(6, 1.2, 0.5 * M * 10.0**2, 0.6, 0.0, 0.0), TimeBounds.none(N))
    assert ok.status == "optimal"
    r2 = mpc.solve(VehicleState(7, 1.4, 0.5 * M * 20.0**2, 0.6, 0.0, 0.0), TimeBounds.none(N))
    assert r2.status == "fallback_tail"
    # the tail shifted by one step: its first input is the previous plan's second, every force
    assert dataclasses.astuple(r2.first_input) == pytest.approx(tuple(ok.inputs[1]), abs=1e-9)


def test_impossible_time_bound_is_reported_as_slack():
    mpc = LocalMpc("cv", P)
    state = VehicleState(0, 0.0, 0.5 * M * 10.0**2, None, 0.0, 0.0)
    rear = np.full(N, np.nan)
    rear[0] = 50.0  # the leader reaches the next grid point 50 s from now: impossible
    r = mpc.solve(state, TimeBounds(rear, np.full(N, 1.0)))
    assert r.status == "slack" and r.slack_s > 1.0
    assert r.solves == 1 + P.solver.max_relinearisations


def test_follower_never_enters_before_a_leader_whose_entry_was_held():
    # the leader's plans start at 5 s although the follower was scheduled for 3 s
    speeds = profile([(81, 8, 8)])
    leader, lt = scripted_plans("h1", "N", 5.0, speeds, predict="true")
    t_entry = entry_hold(PredecessorTrack("h1", P), 3.0, 8.0, P)  # nothing known yet
    assert t_entry is None  # wait for the leader's first plan
    ctl, ft = drive("cv", 3.0, 8.0, leader=leader)
    assert ft[0] >= lt[0] + ROAD.t_delta_s
    assert np.min(ft - lt) >= ROAD.t_delta_s - 1e-9


def test_trip_soc_reference_keeps_the_shev_charge_sustaining():
    drain = {}
    for ref in ("horizon", "trip"):
        p = P.replace(weights={"soc_reference": ref})
        drain[ref] = P.shev.soc_initial - run_solo("shev", 8.0, p).soc_end
    assert drain["trip"] < 0.5 * drain["horizon"]


def test_terminal_soc_term_makes_the_shev_trip_charge_sustaining():
    # W4's square alone settles at ΔSOC ≈ −λ/(2 W4) (λ ≈ 303 g per unit SOC); the terminal
    # term, above λ, puts the charge back by the exit
    p = P.replace(weights={"soc_terminal": 3000.0})
    assert LocalMpc("shev", p).form.problem.is_dpp()
    quadratic = P.shev.soc_initial - run_solo("shev", 8.0, P).soc_end
    terminal = P.shev.soc_initial - run_solo("shev", 8.0, p).soc_end
    assert quadratic > 2e-3
    assert abs(terminal) < 0.2 * quadratic


def test_terminal_soc_term_holds_a_slow_start_on_the_battery_to_the_exit():
    # From 3.5 m/s at a low time weight the W4 square lets the start draw 0.012 of SOC; the
    # terminal row counts the kinetic energy above the exit's as charge and charge at the
    # pack's rate at its charging limit (docs/models.md §8), so the trip ends at SOC_0
    p = P.replace(weights={"soc_terminal": 3000.0, "time_per_s": 0.3})
    end = run_solo("shev", 3.5, p).soc_end
    assert abs(end - P.shev.soc_initial) < 1e-4
    assert P.shev.soc_initial - run_solo("shev", 3.5, p.replace(
        weights={"soc_terminal": 0.0})).soc_end > 1e-2


def test_the_charge_rate_at_the_charging_limit_is_below_the_fits():
    from signalfree.common.models import shev_a_soc_per_j, shev_charge_rate_per_j

    a_fit, a_ch = shev_a_soc_per_j(P), shev_charge_rate_per_j(P)
    assert a_ch < 0 and a_fit < 0
    assert abs(a_ch) / abs(a_fit) == pytest.approx(0.925, abs=2e-3)  # the fit's 8 % bias


@pytest.mark.parametrize("vtype", ["shev", "cv", "bev"])
def test_time_bounds_on_the_relaxed_time_are_met_by_inflating_zeta(vtype):
    # solver.time_bounds = "relaxed" (the paper as printed): a bound that asks for a wait is
    # cheapest met by ζ > 1/v, "waiting" at speed; on the tangent (default) the plan slows down
    soc = None if vtype == "cv" else 0.6
    b = TimeBounds(np.full(N, np.nan), np.full(N, np.nan), lateral_exit_t_s=12.0)
    state = VehicleState(60, 5.0, 0.5 * M * 10.0**2, soc, 1.0, 0.0)  # 30 m before L at 10 m/s
    paper = P.replace(solver={"time_bounds": "relaxed"})
    assert LocalMpc(vtype, paper).form.problem.is_dpp()
    loose = LocalMpc(vtype, paper).solve(state, b)
    tight = LocalMpc(vtype, P).solve(state, b)
    assert tight.status == "optimal" and tight.relax_gap <= 1e-3
    assert loose.relax_gap > 1e-2
    j = ROAD.entry_step - state.k
    assert loose.pred_t_s[j] < 12.0 - 1.0  # it promises to wait, and its speeds do not
    assert tight.pred_t_s[j] >= 12.0
