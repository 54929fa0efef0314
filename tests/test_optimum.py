"""``launch/optimum.py``: the joint problem on small cases of known structure, its record
judged by the one assessment, and ``signalfree optimum``'s bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from signalfree.common.params import Params
from signalfree.common.scenario import entry_gap_s, from_vehicles
from signalfree.launch.analysis.assessment import assess
from signalfree.launch.analysis.run_metadata import params_record, scenario_record
from signalfree.launch.inprocess import run_inprocess
from signalfree.launch.optimum import ENTRY_LOG, comparison, optimise, vehicles_of_run
from signalfree.launch.recording import LogWriter
from tests.conftest import run_cli

# a coarse grid (Δs = 5 m: 32 steps to L+S) keeps each run and each solve small
P = Params().replace(road={"ds_m": 5.0})


def _run(traffic):
    scenario = from_vehicles(traffic, P.road, P.body)
    plans = run_inprocess(scenario, P).plans
    dmpc = assess(plans, P, scenario=scenario)
    return scenario, dmpc


@pytest.fixture(scope="module")
def three():
    """Two CAVs on N close together (the entry rule binds) and one on E between them."""
    scenario, dmpc = _run([
        {"arrival_s": 0.0, "v0_mps": 6.0, "direction": "N", "vtype": "cv"},
        {"arrival_s": 0.8, "v0_mps": 11.0, "direction": "E", "vtype": "bev"},
        {"arrival_s": 1.0, "v0_mps": 12.0, "direction": "N", "vtype": "shev"}])
    vehicles = vehicles_of_run(dmpc, scenario, P)
    result = optimise(vehicles, P, entry_margin_s=scenario.entry_margin_s, scenario=scenario)
    return scenario, dmpc, vehicles, result


def test_a_lone_cav_optimum_equals_or_beats_its_mpc_run():
    scenario, dmpc = _run([{"arrival_s": 0.0, "v0_mps": 5.0, "direction": "N",
                            "vtype": "shev"}])
    vehicles = vehicles_of_run(dmpc, scenario, P)
    result = optimise(vehicles, P, scenario=scenario)
    assert result.converged and result.max_slack_s <= P.solver.slack_tol_s
    opt, mpc = result.assessment.objectives["v01"], dmpc.objectives["v01"]
    # the whole path at once can only do as well as the receding horizon, up to the
    # solver's tolerance on a cost of ~40
    assert opt.total <= mpc.total + 1e-6
    assert opt.entry_delay_s == pytest.approx(0.0, abs=1e-6)  # nobody to wait for
    assert result.assessment.ok


def test_the_optimum_keeps_every_rule_by_the_assessment(three):
    scenario, dmpc, vehicles, result = three
    assert result.converged and result.max_slack_s <= P.solver.slack_tol_s
    verdict = result.assessment.verdict
    assert verdict.ok, [f.message for f in verdict.violations]
    kinds = {f.kind for f in verdict.warnings}
    # the β rule, the exit speed, the SOC and speed bounds and the grid times hold too
    assert not kinds & {"speed_gap", "opposite_order", "exit_speed", "speed_bounds",
                        "soc_bounds", "time_step", "incomplete"}, kinds
    t0 = {v.vid: float(t) for v, t in zip(vehicles, result.solution["t0"])}
    v0 = {v.vid: v.v0_mps for v in vehicles}
    arrival = {v.vid: v.arrival_s for v in vehicles}
    assert all(t0[v] >= arrival[v] - 1e-9 for v in t0)
    # the entry rule's condition 1 behind the lane leader
    need = entry_gap_s(v0["v03"], v0["v01"], P.road, P.body.mass_kg, scenario.entry_margin_s)
    assert t0["v03"] - t0["v01"] >= need - 1e-6


def test_the_optimum_is_no_worse_than_the_dmpc_it_started_from(three):
    _, dmpc, vehicles, result = three
    cmp = comparison(dmpc.objectives, result.assessment.objectives, vehicles)
    assert cmp["total"]["n"] == 3
    assert cmp["total"]["gap"] >= -1e-3 * cmp["total"]["optimum"]["total"]
    hist = result.objective_history
    assert all(b <= a + 1e-6 * abs(a) for a, b in zip(hist, hist[1:]))  # a descent sequence


def test_entries_fixed_at_the_run_s_own(three):
    """``entry="log"``: the run's entries are kept, only the control zone is optimised; the
    optimum can then only be worse than with its entries free under the rule."""
    scenario, dmpc, vehicles, free = three
    fixed = optimise(vehicles, P, entry=ENTRY_LOG, scenario=scenario)
    assert fixed.assessment.ok
    for v in vehicles:
        assert fixed.assessment.travel[v.vid].entry_s == pytest.approx(v.entry_s, abs=1e-7)
    total = {name: sum(o.total for o in r.assessment.objectives.values())
             for name, r in (("fixed", fixed), ("free", free))}
    assert total["free"] <= total["fixed"] + 1e-3
    assert total["fixed"] <= sum(o.total for o in dmpc.objectives.values()) + 1e-3


def test_the_assessed_brake_work_is_the_optimum_s_own(three):
    """The objective's energy balance gives back the friction brake the optimum planned, where
    the plant applies the planned forces as they are (the CV's: its power limit never binds
    here; the sHEV and BEV ride their power limits, which the plant applies at the speed
    inside the step, so their record differs from the plan by what the plant clipped)."""
    _, _, vehicles, result = three
    for v, vals in zip(vehicles, result.solution["vehicles"]):
        if v.vtype != "cv":
            continue
        planned_kj = float(np.sum(-np.minimum(vals["Fb"], 0.0)) * P.road.ds_m)
        got = result.assessment.objectives[v.vid].brake_kj
        assert got == pytest.approx(planned_kj, rel=1e-3, abs=1e-3), v.vid
    # what the plant clipped is small against the kinetic energy (~100 kJ)
    assert result.plant_mismatch_j < 200.0


def test_optimum_cli_json_on_a_log(tmp_path, capsys):
    scenario = from_vehicles([{"arrival_s": 0.0, "v0_mps": 9.0, "direction": "S",
                               "vtype": "cv"}], P.road, P.body)
    path = tmp_path / "one.mcap"
    run_inprocess(scenario, P, record_path=str(path), metadata={
        "scenario": scenario_record(scenario, P), "params": params_record(P)})
    code, out, err = run_cli(capsys, "optimum", path, "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["n_vehicles"] == 1 and data["optimum_ok"] and data["converged"]
    row = data["total"]
    assert row["gap"] == pytest.approx(row["dmpc"]["total"] - row["optimum"]["total"])
    assert set(data["by_type"]) == {"cv"}
    code, out, err = run_cli(capsys, "optimum", path, "--entry", "log")
    assert code == 0, err
    assert "entries: log" in out and out.splitlines()[-1].startswith("terms: DMPC/optimum")
    assert any(line.startswith("total") for line in out.splitlines())


def test_optimum_cli_needs_the_metadata(tmp_path, capsys):
    path = tmp_path / "bare.mcap"
    with LogWriter(path, clock=lambda: 0.0):
        pass
    code, out, err = run_cli(capsys, "optimum", path)
    assert code == 2 and out == ""
    assert err.startswith("ConfigError: ") and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(capsys, "optimum", tmp_path / "absent.mcap")
    assert code == 2 and len(err.strip().splitlines()) == 1
