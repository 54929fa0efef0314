"""The plan entry rule (``entry_rule = "plan"``, ``neighbours.entry_hold_plan``): a CAV enters
once its lane leader's current plan lets the MPC's rear-end constraint hold over the horizon
from the entry state; exact, event-driven, and safe in whole runs (with FIFO and mindelay)."""

import numpy as np
import pytest

from signalfree.common.fits import velocity_upper_fit
from signalfree.common.params import Params
from signalfree.common.scenario import ENTRY_RULE_PLAN, generate, with_entry_rule
from signalfree.vehicle_agent.config import AgentSpec
from signalfree.vehicle_agent.neighbours import braking_witness, entry_hold, entry_hold_plan

from signalfree.common.messages import STATUS_EXIT, PlanMessage
from test_entry_rule import track_of

P = Params()
ROAD = P.road
M = P.body.mass_kg
FIT = velocity_upper_fit(M, ROAD.v_min_mps, ROAD.v_max_mps)


def leader_plans(t0, speeds):
    """Plans of a leader that drives ``speeds`` (one per grid point 0..exit) exactly as it
    predicts: each plan's prediction is its own future over the horizon."""
    n_p = ROAD.horizon_steps
    speeds = np.asarray(speeds, dtype=float)
    times = t0 + np.concatenate([[0.0], np.cumsum(2 * ROAD.ds_m / (speeds[:-1] + speeds[1:]))])
    out = []
    for k in range(ROAD.exit_step + 1):
        last = k == ROAD.exit_step
        ahead = slice(k, min(k + n_p, ROAD.exit_step) + 1)
        out.append(PlanMessage(
            vid="h1", order=1, direction="N", vtype="cv", k=k, t=float(times[k]),
            v=float(speeds[k]), fuel_g=0.0, elec_J=0.0, soc=None,
            pred_t=() if last else tuple(map(float, times[ahead])),
            pred_E=() if last else tuple(float(0.5 * M * v * v) for v in speeds[ahead]),
            solve_ms=0.0, status=STATUS_EXIT if last else "optimal", pid=1))
    return out, times


def slack_s(track, t, v0):
    """Least (t_i − t_h − β − μ) over the witness's positions, the plan current at t."""
    tau, v = braking_witness(v0, P)
    n = np.arange(tau.size)
    t_h, v_h, _ = track.times_at(n, t)
    beta = np.maximum((FIT(0.5 * M * v**2) - v_h) / abs(ROAD.a_min_mps2), ROAD.t_delta_s)
    return float(np.min(t + tau - t_h - beta - P.solver.estimate_margin_s))


def test_no_leader_or_one_long_gone_enters_on_schedule():
    assert entry_hold_plan(None, 3.25, 10.0, P) == 3.25
    plans, _ = leader_plans(0.0, np.full(ROAD.exit_step + 1, 15.0))
    assert entry_hold_plan(track_of(plans), 30.0, 15.0, P) == 30.0


def test_behind_a_steady_leader_the_gap_is_t_delta_plus_mu_not_the_papers():
    # same speed, 15 m/s: β = t_δ everywhere, so the rule asks t_δ + μ = 1.05 s at s = 0;
    # the paper's rule asks β(0) + 0.5 s = 1.5 s
    plans, _ = leader_plans(1.0, np.full(ROAD.exit_step + 1, 15.0))
    track = track_of(plans)
    t = entry_hold_plan(track, 1.2, 15.0, P)
    assert t == pytest.approx(1.0 + ROAD.t_delta_s + P.solver.estimate_margin_s, abs=1e-9)
    assert entry_hold(track, 1.2, 15.0, P) == pytest.approx(2.5, abs=1e-9)


def test_a_fast_follower_behind_a_slow_leader_waits_the_least_that_is_feasible():
    speeds = np.minimum(np.sqrt(1.0 + 2 * 3.0 * np.arange(ROAD.exit_step + 1) * ROAD.ds_m), 15)
    plans, _ = leader_plans(1.0, speeds)  # enters at 1 m/s, accelerates at 3 m/s²
    track = track_of(plans)
    t = entry_hold_plan(track, 1.1, 15.0, P)
    assert t > 1.1 + 1.0
    assert slack_s(track, t, 15.0) >= -1e-9  # the witness meets every bound at t ...
    assert slack_s(track, t - 1e-3, 15.0) < 0  # ... and not a millisecond earlier
    # and it is held less than by the paper's rule, on the same leader
    assert t < entry_hold(track, 1.1, 15.0, P)


def test_it_waits_for_the_plan_current_at_its_entry():
    speeds = np.full(ROAD.exit_step + 1, 4.0)
    plans, times = leader_plans(0.0, speeds)
    n = int(np.searchsorted(times, 1.0))  # the plans up to t = 1 s only
    assert entry_hold_plan(track_of(plans, n=n), 0.5, 12.0, P) is None
    full = entry_hold_plan(track_of(plans), 0.5, 12.0, P)
    assert full is not None and full > 0.5
    # once the deciding plan is there, the answer is that of the whole track
    k = int(np.searchsorted(times, full)) + 1
    assert entry_hold_plan(track_of(plans, n=k), 0.5, 12.0, P) == full


def test_the_plan_rule_admits_at_arrival_and_reaches_the_agent():
    sc = generate(20, 700.0, seed=1, road=ROAD, body=P.body)
    plan = with_entry_rule(sc, ENTRY_RULE_PLAN, ROAD, P.body)
    assert plan.entry_rule == "plan" and sc.delayed() and not plan.delayed(1e-3 + 1e-9)
    assert {v.vid: v.arrival_s for v in plan.vehicles} == \
        {v.vid: v.arrival_s for v in sc.vehicles}
    assert AgentSpec.of(plan, "v03").entry_rule == "plan"
    assert AgentSpec.of(sc, "v03").entry_rule == "delay"


def _judge(sc, r):
    from signalfree.launch.analysis.assessment import assess

    a = assess(r.plans, P, scenario=sc)
    assert a.ok, [f.message for f in a.verdict.violations]
    assert len(a.travel) == len(sc.vehicles)
    gaps = [m.relax_gap for ms in r.plans.values() for m in ms if m.status != "exit"]
    assert max(gaps) <= P.tolerances.relax_gap  # ζ·v − 1
    # 1,200 veh/h/lane: CAVs come close behind each other, so the rule holds some entries
    assert any(r.plans[v.vid][0].t > v.admit_s for v in sc.vehicles)


def test_a_fifo_run_under_the_plan_rule_is_safe_and_tight():
    from signalfree.launch.inprocess import run_inprocess

    sc = generate(6, 1200.0, seed=2, road=ROAD, body=P.body, entry_rule="plan")
    _judge(sc, run_inprocess(sc, P))


def test_a_reordered_run_under_the_plan_rule_is_safe_and_its_log_audits(tmp_path, capsys):
    from signalfree.common.messages import ReassignMessage, decode_message
    from signalfree.launch import cli
    from signalfree.launch.analysis.run_metadata import params_record, scenario_record
    from signalfree.launch.inprocess import run_inprocess
    from signalfree.launch.recording import LogReader

    sc = generate(6, 1200.0, seed=3, road=ROAD, body=P.body, entry_rule="plan")
    out = tmp_path / "plan.mcap"
    r = run_inprocess(sc, P, order="mindelay", record_path=str(out), metadata={
        "scenario": scenario_record(sc, P),
        "params": params_record(P, extra={"order": "mindelay"})})
    assert r.ordering["reordered"] >= 1
    _judge(sc, r)
    with LogReader(out) as reader:
        sent = [decode_message(m.payload) for m in reader.messages()
                if m.topic.endswith("/assign")]
    assert any(isinstance(m, ReassignMessage) for m in sent)  # the reassignments are logged
    assert cli.main(["audit", str(out)]) == 0  # and the audit judges the orders they made
    assert "SAFE" in capsys.readouterr().out
