"""End to end: real processes on loopback Zenoh, one per CAV, recorded to MCAP.

Marked slow (each 20-CAV run takes ~15–25 s on 2 cores); CI runs them too.
"""

from __future__ import annotations

import numpy as np
import pytest

from signalfree.common.messages import PlanMessage, decode_message
from signalfree.common.params import Params
from signalfree.launch.recording import LogReader
from signalfree.common.scenario import generate
from signalfree.launch.run import RunConfig, main

pytestmark = pytest.mark.slow
P = Params()


def plans_of(path) -> dict[str, list[PlanMessage]]:
    out: dict[str, list[PlanMessage]] = {}
    with LogReader(path) as reader:
        for rec in reader.messages():
            if rec.topic.endswith("/plan"):
                msg = decode_message(rec.payload)
                out.setdefault(msg.vid, []).append(msg)
    return {v: sorted(m, key=lambda m: m.k) for v, m in out.items()}


def applied(plans: dict[str, list[PlanMessage]]):
    """Everything of the applied states that must be reproducible (not solve_ms, pid)."""
    return {vid: [(m.k, m.t, m.v, m.fuel_g, m.elec_J, m.soc, m.pred_t, m.pred_E, m.status,
                   m.used, m.order, m.direction, m.vtype) for m in ms]
            for vid, ms in plans.items()}


def run(tmp_path, seed, n=20, name=None, **kw):
    sc = generate(n, 700, seed, "mixed", P.road, P.body)
    out = tmp_path / (name or f"seed{seed}.mcap")
    summary, code = main(RunConfig(sc, P, out, f"t{seed}{name or ''}"[:30].replace(".", ""),
                                   progress=False, timeout_s=300, **kw))
    return sc, out, summary, code


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    return {seed: run(tmp, seed) for seed in (1, 2, 3)}


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_twenty_cavs_cross_safely_each_in_its_own_process(runs, seed):
    sc, out, summary, code = runs[seed]
    assert code == 0, summary["safety"]["violations"]
    plans = plans_of(out)
    assert len(plans) == 20
    pids = {vid: {m.pid for m in ms} for vid, ms in plans.items()}
    assert all(len(p) == 1 for p in pids.values())  # one process per CAV...
    assert len(set.union(*pids.values())) == 20  # ...and no two CAVs share one
    road = P.road
    t_entry = {}
    for vid, ms in plans.items():
        assert [m.k for m in ms] == list(range(road.exit_step + 1))
        assert ms[-1].status == "exit"
        assert ms[-1].v == pytest.approx(road.v_exit_mps, abs=1e-2)
        t_entry[vid] = (ms[0].order, ms[road.entry_step].t)
    # FIFO: the merging zone is entered in crossing order, which is admission order
    by_order = [t for _, t in sorted(t_entry.values())]
    assert by_order == sorted(by_order)
    assert [v.vid for v in sc.vehicles] == sorted(plans, key=lambda v: plans[v][0].order)
    # same lane: gap >= t_δ at every grid position; perpendicular: disjoint MZ intervals
    lanes: dict[str, list] = {}
    for vid, ms in sorted(plans.items(), key=lambda kv: kv[1][0].order):
        lanes.setdefault(ms[0].direction, []).append(np.array([m.t for m in ms]))
    for times in lanes.values():
        for ahead, behind in zip(times, times[1:]):
            assert np.min(behind - ahead) >= road.t_delta_s - 1e-9
    perp = {"N": "EW", "S": "EW", "E": "NS", "W": "NS"}
    zone = {vid: (ms[0].direction, ms[road.entry_step].t, ms[road.exit_step].t)
            for vid, ms in plans.items()}
    for a, (da, ia, oa) in zone.items():
        for b, (db, ib, ob) in zone.items():
            if db in perp[da]:
                assert oa <= ib + 1e-9 or ob <= ia + 1e-9, (a, b)
    assert summary["safety"]["ok"] and summary["max_relax_gap"] <= 1e-3


def test_same_seed_gives_bit_identical_applied_states(runs, tmp_path):
    _, out1, _, _ = runs[1]
    _, out2, _, code = run(tmp_path, 1, name="again.mcap")
    assert code == 0
    assert applied(plans_of(out1)) == applied(plans_of(out2))


def test_in_process_run_is_bit_identical_to_the_distributed_run(runs):
    from signalfree.launch.inprocess import run_inprocess

    sc, out, _, _ = runs[2]
    result = run_inprocess(sc, P)
    assert applied(result.plans) == applied(plans_of(out))


def test_killed_recorder_leaves_a_readable_log(tmp_path):
    # kill -9 once the log on disk holds 100 of the run's 20 x 81 plans; flushed every 0.1 s,
    # while the run's solves alone take seconds, so the trigger comes long before the end
    sc, out, summary, code = run(tmp_path, 4, n=20, kill_recorder_at_plans=100,
                                 recorder_flush_interval_s=0.1)
    kill = summary["_stats"]["killed_recorder"]
    assert kill["killed"], kill
    durable = {tuple(vk) for vk in kill["plans_on_disk"]}
    assert len(durable) >= 100
    with LogReader(out) as reader:
        assert reader.truncated
        metadata = reader.metadata()
    after = {(m.vid, m.k) for ms in plans_of(out).values() for m in ms}
    assert durable <= after  # every plan on disk before the kill is still in the log
    assert summary["log_truncated"]
    assert "scenario" in metadata and "params" in metadata


def test_vanished_predecessor_does_not_block_its_followers(tmp_path):
    # v01 SIGKILLs itself right after publishing its plan of step 20 (AgentConfig.crash_at_k)
    sc, out, summary, code = run(tmp_path, 5, n=6, kill_after={"v01": 20})
    assert summary["run"]["agent_exitcodes"] == {"v01": -9}
    assert not summary["_stats"]["recorder_terminated"]  # it stopped at every CAV's end
    plans = plans_of(out)
    v01 = [m.k for m in plans["v01"]]
    assert v01 == list(range(len(v01))) and v01[-1] <= 20  # its last plan may die with it
    assert plans["v01"][-1].status != "exit"
    others = [v.vid for v in sc.vehicles if v.vid != "v01"]
    assert all(plans[v][-1].status == "exit" for v in others)
    assert all([m.k for m in plans[v]] == list(range(P.road.exit_step + 1)) for v in others)
    with LogReader(out) as reader:
        assert not reader.truncated  # the recorder stopped by itself: every CAV's end logged
        events = [decode_message(r.payload) for r in reader.messages()
                  if r.topic.endswith("/coord/event")]
    vanished = [e for e in events if e.event == "vanished"]
    assert [e.vid for e in vanished] == ["v01"]
    assert vanished[0].detail["k"] <= v01[-1]
    assert summary["safety"]["ok"], summary["safety"]["violations"]


def test_a_reordering_policy_is_safe_recorded_and_bit_identical_in_process(tmp_path):
    from signalfree.common.messages import AssignMessage, ReassignMessage
    from signalfree.launch.analysis.run_metadata import load_run
    from signalfree.launch.inprocess import run_inprocess
    from signalfree.launch.recording import metadata_values

    sc, out, summary, code = run(tmp_path, 1, name="mindelay.mcap", order="mindelay")
    assert code == 0 and summary["safety"]["ok"], summary["safety"]["violations"]
    plans = plans_of(out)
    with LogReader(out) as reader:
        assert metadata_values(reader.metadata()["params"])["order"] == "mindelay"
        load_run(reader.metadata())  # the extra key does not break the parameters
        sent = [decode_message(r.payload) for r in reader.messages()
                if r.topic.endswith("/assign")]
    assigned = {m.vid: m.order for m in sent if isinstance(m, AssignMessage)}
    assert assigned == {vid: ms[0].order for vid, ms in plans.items()}
    assert any(isinstance(m, ReassignMessage) for m in sent)
    # the crossing order is no longer the admission order: some CAV passes an earlier one
    assert sorted(plans, key=lambda v: plans[v][0].order) != [v.vid for v in sc.vehicles]
    assert applied(run_inprocess(sc, P, order="mindelay").plans) == applied(plans)


def test_formulation_paper_reproduces_the_loose_relaxation(tmp_path, capsys):
    # the paper as printed (time bounds on Σζ, ...): on the 20-sHEV scenario of seed 1 its plans
    # promise waits at speed (ζ·v − 1 > 1e-2 on >= 5 % of the steps) and the audit says so
    from signalfree.launch import cli, open_log

    out = tmp_path / "paper.mcap"
    cli.main(["run", "--formulation", "paper", "--fleet", "shev", "--seed", "1", "--out",
              str(out), "--no-progress", "--json"])
    with open_log(out) as log:
        gaps = [m.relax_gap for ms in log.plans.values() for m in ms]
        warnings = log.assessment().verdict.warnings
    assert sum(g > 1e-2 for g in gaps) >= 0.05 * len(gaps)
    assert any(w.kind == "relax_gap" for w in warnings)


def test_agents_start_shortly_before_arrival_and_results_do_not_change(tmp_path):
    """Sparse traffic, a short lead: never all ten agents alive at once, and the applied
    states are bit-identical to a run that starts every agent at once (an infinite lead).
    No exit linger here: a process that outlives its exit plan by a wall-time linger would
    make the live count depend on the machine's speed."""
    sc = generate(10, 200, 5, "mixed", P.road, P.body)
    results = {}
    for name, lead in (("late", 0.5), ("all", 1e9)):
        out = tmp_path / f"{name}.mcap"
        summary, code = main(RunConfig(sc, P, out, f"lead{name}", progress=False,
                                       timeout_s=300, start_lead_s=lead,
                                       agent_exit_linger_s=0.0))
        assert code == 0 and summary["completed"] == 10
        results[name] = (summary["run"]["agent_processes"], applied(plans_of(out)))
    late, everyone = results["late"][0], results["all"][0]
    assert late["live_peak"] < 10 and late["reaped"] == 10
    assert everyone["live_peak"] == 10
    assert results["late"][1] == results["all"][1]
