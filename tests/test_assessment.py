"""One assessment: every command gives the same verdict on a log, broken logs included, and
none of them exits 3; travel time is arrival to exit, over completed trips only."""

from __future__ import annotations

import json
import math

import msgpack
import pytest

from conftest import make_log, run_cli, truncated_copy
from signalfree.common.messages import PlanMessage, decode_message
from signalfree.common.params import Params
from signalfree.launch import open_log
from signalfree.launch.analysis.assessment import assess
from signalfree.launch.analysis.prices import OCT_2022, price
from signalfree.launch.log_audit import audit
from signalfree.launch.recording import LogReader, LogWriter
from signalfree.launch.run import summarise_log


def changed(msg: PlanMessage, **fields) -> bytes:
    """``msg`` with some fields replaced, encoded (bypassing nothing the decoder checks)."""
    return msgpack.packb({**msg.to_dict(), **fields}, use_bin_type=True)


def rewrite(src, dst, edit):
    """Copy the log ``src`` to ``dst``, each plan-topic payload through ``edit(topic, msg)``,
    which returns the payloads to write in its place (``[]`` drops it)."""
    with LogReader(src) as r, LogWriter(dst, stamp=False, clock=lambda: 0.0) as w:
        for name, data in r.metadata_records():
            w.add_metadata(name, data)
        for rec in r.messages():
            payloads = [rec.payload]
            if rec.topic.endswith("/plan"):
                payloads = edit(rec.topic, decode_message(rec.payload))
            for p in payloads:
                w.write(rec.topic, p, rec.publish_time_ns, rec.log_time_ns)
    return dst


def _duplicate_order(topic, m):
    return [changed(m, order=1) if m.vid == "v02" else m.encode()]


def _missing_steps(topic, m):
    return [] if m.vid == "v03" and 10 <= m.k <= 20 else [m.encode()]


def _nan(topic, m):
    return [changed(m, t=math.nan) if m.vid == "v02" and m.k == 30 else m.encode()]


def _junk(topic, m):
    out = [m.encode()]
    if m.k == 5 and m.vid == "v01":
        out += [b"\xc1 not msgpack", changed(m, vid="v04"), m.encode()]  # + a duplicate
    return out


def _rear_end(topic, m):
    # v03 shifted 0.9 s earlier in time: closer to whoever is ahead of it in its lane
    return [changed(m, t=m.t - 20.0) if m.vid == "v03" else m.encode()]


BROKEN = {"duplicate_order": _duplicate_order, "missing_steps": _missing_steps,
          "nan": _nan, "junk": _junk, "shifted": _rear_end}


@pytest.fixture(scope="module")
def logs(tmp_path_factory, small_log):
    root = tmp_path_factory.mktemp("broken")
    out = {"fresh": small_log,
           "truncated": truncated_copy(small_log, root / "truncated.mcap")}
    for name, edit in BROKEN.items():
        out[name] = rewrite(small_log, root / f"{name}.mcap", edit)
    return out


@pytest.mark.parametrize("name", ["fresh", "truncated", *BROKEN])
def test_run_summary_and_audit_give_the_same_verdict(logs, name):
    summary = summarise_log(logs[name], price(OCT_2022))
    with open_log(logs[name]) as log:
        audited = audit(log)
    assert summary["safety"]["ok"] == audited["ok"]
    assert summary["safety"]["violations"] == audited["violations"]
    assert summary["safety"]["warnings"] == audited["warnings"]


def test_broken_invariants_are_findings(logs):
    kinds = {}
    for name in ["fresh", *BROKEN]:
        with open_log(logs[name]) as log:
            v = log.assessment().verdict
            kinds[name] = ({f.kind for f in v.violations}, {f.kind for f in v.warnings})
    assert kinds["fresh"][0] == set()
    assert "duplicate_order" in kinds["duplicate_order"][0]
    assert "missing_steps" in kinds["missing_steps"][1]
    assert "non_finite" in kinds["nan"][0]
    assert {"undecodable", "duplicate_plans"} <= kinds["junk"][1]
    assert kinds["shifted"][0] & {"rear_end", "order", "lateral"}


@pytest.mark.parametrize("name", ["fresh", "truncated", *BROKEN])
def test_no_log_command_exits_3(logs, name, capsys, tmp_path):
    path = logs[name]
    with open_log(path) as log:
        unsafe = not log.assessment().ok
    code, out, _ = run_cli(capsys, "audit", path, "--json")
    assert code == (1 if unsafe else 0)
    assert json.loads(out)["ok"] is not unsafe
    for argv in (["info", path], ["info", path, "--json"],
                 ["export", path, "--csv", tmp_path / "run.csv"],
                 ["plot", path, "-o", tmp_path / "plots", "--format", "svg"],
                 ["foxglove", path, "-o", tmp_path / "view.mcap", "--overwrite"]):
        code, _, err = run_cli(capsys, *argv)
        assert code == 0, (argv, err)


def test_travel_time_is_arrival_to_exit_over_completed_trips(small_log):
    with open_log(small_log) as log:
        plans = {v: list(p) for v, p in log.plans.items()}
        scenario, params = log.scenario, log.params
    a = assess(plans, params, scenario=scenario)
    road = params.road
    for v in scenario.vehicles:
        tt = a.travel[v.vid]
        ms = plans[v.vid]
        assert tt.arrival_s == v.arrival_s
        assert tt.entry_s == ms[0].t and tt.exit_s == ms[road.exit_step].t
        assert tt.total_s == pytest.approx(tt.entry_delay_s + tt.control_zone_s)
        assert tt.entry_delay_s >= -1e-12
    assert a.mean_travel_time_s == pytest.approx(
        sum(t.total_s for t in a.travel.values()) / len(scenario.vehicles))
    # an unfinished trip is counted apart, not averaged in
    cut = dict(plans, v02=plans["v02"][:40])
    b = assess(cut, params, scenario=scenario)
    assert "v02" in b.incomplete and "v02" not in b.travel
    assert b.mean_travel_time_s == pytest.approx(
        sum(t.total_s for v, t in a.travel.items() if v != "v02") / (len(scenario.vehicles) - 1))
    # a CAV of the scenario with no plan at all is missing, and a warning
    gone = {v: p for v, p in plans.items() if v != "v04"}
    c = assess(gone, params, scenario=scenario)
    assert c.missing == ("v04",) and "no_plans" in {f.kind for f in c.verdict.warnings}


def test_tolerances_come_from_the_params(small_log):
    with open_log(small_log) as log:
        plans, scenario, params = log.plans, log.scenario, log.params
    strict = params.replace(tolerances={"relax_gap": 1e-12})
    loose = assess(plans, params, scenario=scenario).verdict.warnings
    tight = assess(plans, strict, scenario=scenario).verdict.warnings
    assert not any(f.kind == "relax_gap" for f in loose)
    assert any(f.kind == "relax_gap" for f in tight)


def test_summary_costs_use_the_run_battery_pack(tmp_path):
    params = Params().replace(shev={"battery_capacity_as": 2 * 17960.0})
    path = make_log(tmp_path / "pack.mcap", n=3, seed=2, fleet="shev", params=params)
    with open_log(path) as log:
        big = log.assessment()
        default = assess(log.plans, Params(), scenario=log.scenario, price=price(OCT_2022))
    vid = next(iter(big.costs))
    assert big.costs[vid].pence_soc_correction != pytest.approx(
        default.costs[vid].pence_soc_correction)


def test_open_log_to_pandas(small_log):
    pytest.importorskip("pandas")
    with open_log(small_log) as log:
        df = log.to_pandas()
        n_plans = sum(len(p) for p in log.plans.values())
        road = log.road
    assert len(df) == n_plans
    assert list(df.columns)[:8] == ["vid", "vtype", "direction", "order", "k", "s_m", "t_s",
                                    "v_mps"]
    one = df[df.vid == "v01"].sort_values("k")
    assert one.k.tolist() == list(range(road.exit_step + 1))
    assert one.s_m.iloc[-1] == pytest.approx(road.control_zone_m + road.merging_zone_m)
    assert (one.status.iloc[-1]) == "exit"


def _after_exit(topic, m):
    # a forged plan of v01 at a new k after its exit plan, and a repeat of that exit plan
    if m.vid == "v01" and m.status == "exit":
        return [m.encode(), changed(m, k=m.k + 1, status="optimal", pred_t=[m.t, m.t + 1.0],
                                    pred_E=[1e4, 1e4]), m.encode()]
    return [m.encode()]


@pytest.mark.parametrize("name", ["fresh", "truncated", *BROKEN, "after_exit"])
def test_the_streamed_assessment_is_the_assessment(logs, name, tmp_path):
    """``assess_log`` (the run's summary: one CAV's plans at a time) gives what
    ``open_log(...).assessment()`` gives, on broken logs and on a plan after an exit too."""
    from signalfree.launch.logs import assess_log

    path = logs.get(name) or rewrite(logs["fresh"], tmp_path / "after_exit.mcap", _after_exit)
    streamed = assess_log(path, price(OCT_2022))
    with open_log(path) as log:
        whole = log.assessment(price(OCT_2022))
        assert streamed.dropped == log.dropped_counts()
        assert streamed.truncated == log.truncated
        assert streamed.lacks == log.lacks() and streamed.parts == len(log.parts)
    assert streamed.assessment.to_dict() == whole.to_dict()
    assert list(streamed.assessment.trips) == list(whole.trips)
    if name == "after_exit":  # the plan after the exit plan was read again, not lost
        assert whole.trips["v01"].k[-1] == Params().road.exit_step + 1
        assert streamed.assessment.trips["v01"].k[-1] == whole.trips["v01"].k[-1]
