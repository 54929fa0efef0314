"""``signalfree audit``: the verdict from the log alone, on real and hand-made logs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from signalfree.common.keys import RunKeys
from signalfree.common.messages import PlanMessage
from signalfree.common.params import Params
from signalfree.launch.recording import LogWriter
from signalfree.launch.analysis.run_metadata import params_record, scenario_record
from signalfree.common.scenario import Scenario, VehicleSpec

from conftest import run_cli as run
from conftest import truncated_copy

PARAMS = Params()
DS = PARAMS.road.ds_m  # 2 m; k = 75 is the merging-zone entry (150 m), k = 80 its exit
N_STEPS = PARAMS.road.exit_step + 1


def times(t0: float, v: np.ndarray) -> np.ndarray:
    """Times consistent with the speeds (trapezoid rule), so no time_step warning."""
    return t0 + np.concatenate([[0.0], np.cumsum(2 * DS / (v[:-1] + v[1:]))])


def _hand_made_vehicles() -> dict[str, dict]:
    """Six CAVs; every one but n1 breaks one rule, each at a known place (see the tests)."""
    v10 = np.full(N_STEPS, 10.0)  # 10 m/s = v̄: 0.2 s per step, 1 s across the merging zone
    n2 = v10.copy()
    n2[:46] = 12.0  # catches up on n1: the gap shrinks from 2 s to its least at k = 46
    n2[46:80] = 9.0
    s6 = v10.copy()
    s6[20:31] = 16.0  # above v_max = 15 m/s, worst at k = 25
    s6[25] = 17.0
    return {
        # vid: direction, order, t0, speeds, {k: plan overrides}
        "n1": dict(direction="N", order=1, t0=10.0, v=v10, extra={}),  # MZ [25, 26] s
        "n2": dict(direction="N", order=2, t0=12.0, v=n2, extra={}),  # rear-end on n1 at k 46
        "e3": dict(direction="E", order=3, t0=11.8, v=v10, extra={}),  # MZ [26.8, 27.8]: n2's
        "w4": dict(direction="W", order=4, t0=25.0, v=v10,  # MZ [40, 41]
                   extra={30: {"relax_gap": 0.01}, 60: {"slack_s": 0.002}}),
        "e5": dict(direction="E", order=5, t0=23.0, v=v10, extra={}),  # MZ [38, 39]: before w4
        "s6": dict(direction="S", order=6, t0=30.0, v=s6,
                   extra={40: {"status": "fallback_brake"}}),
    }


def write_hand_made_log(path, vids=None, *, metadata=True, keep_exit=True):
    cars = {vid: c for vid, c in _hand_made_vehicles().items() if vids is None or vid in vids}
    keys = RunKeys("hand")
    records = []
    for vid, c in cars.items():
        t = times(c["t0"], c["v"])
        for k in range(N_STEPS):
            last = k == N_STEPS - 1
            if last and not keep_exit:
                break
            fields = dict(vid=vid, order=c["order"], direction=c["direction"], vtype="cv", k=k,
                          t=float(t[k]), v=float(c["v"][k]), fuel_g=0.01 * k, elec_J=0.0,
                          soc=None, pred_t=() if last else (float(t[k]), float(t[k]) + 3.0),
                          pred_E=() if last else (1.0, 1.0), solve_ms=1.0,
                          status="exit" if last else "optimal", pid=4242)
            fields.update(c["extra"].get(k, {}))
            records.append((fields["t"], keys.plan(vid), PlanMessage(**fields).encode()))
    records.sort(key=lambda r: r[0])
    with LogWriter(path, clock=lambda: 0.0, chunk_size=4096) as w:
        if metadata:
            specs = sorted((VehicleSpec(vid, "cv", c["direction"], c["t0"], float(c["v"][0]),
                                        c["t0"]) for vid, c in cars.items()),
                           key=lambda s: s.admit_s)
            scenario = Scenario(seed=None, rate_veh_h_lane=None, fleet="mixed",
                                vehicles=tuple(specs), source="explicit")
            w.add_metadata("scenario", scenario_record(scenario, PARAMS))
            w.add_metadata("params", params_record(PARAMS))
        for t, topic, payload in records:
            w.write(topic, payload, round(t * 1e9), round(t * 1e9))
    return path


def findings(out: str, kind: str, which: str = "violations") -> list[dict]:
    return [f for f in json.loads(out)[which] if f["kind"] == kind]


# --- the real run ---------------------------------------------------------------------------

def test_audit_small_log_is_safe(capsys, small_log):
    code, out, err = run(capsys, "audit", small_log)
    assert code == 0, out + err
    assert "SAFE: 0 violation(s)" in out
    assert "VIOLATION" not in out
    assert err == ""  # the log carries its params: no defaults warning


def test_audit_small_log_json(capsys, small_log):
    code, out, _ = run(capsys, "audit", small_log, "--json")
    assert code == 0
    d = json.loads(out)
    assert d["ok"] is True and d["violations"] == []
    assert d["n_vehicles"] == 6 and d["params_from"] == "log" and d["truncated"] is False


def test_audit_truncated_log(capsys, small_log, tmp_path):
    cut = truncated_copy(small_log, tmp_path / "cut.mcap")
    code, out, err = run(capsys, "audit", cut, "--json")
    assert code == 0, out
    d = json.loads(out)
    assert d["truncated"] is True and d["ok"] is True
    assert "truncated" in err
    incomplete = findings(out, "incomplete", "warnings") + findings(out, "no_plans", "warnings")
    assert incomplete  # the cut-off vehicles: warnings, not violations
    assert d["n_vehicles"] >= 1
    # --strict turns those warnings into a failed audit
    assert run(capsys, "audit", cut, "--strict")[0] == 1


# --- a hand-made log with known faults ---------------------------------------------------------

@pytest.fixture(scope="module")
def hand_log(tmp_path_factory):
    return write_hand_made_log(tmp_path_factory.mktemp("hand") / "faults.mcap")


def test_hand_made_log_violations_are_each_reported(capsys, hand_log):
    code, out, err = run(capsys, "audit", hand_log, "--json")
    assert code == 1, out + err
    d = json.loads(out)
    assert d["ok"] is False

    # two same-lane CAVs: n2 closes to a 0.49 s gap on n1 at k = 46 (92 m)
    v1 = _hand_made_vehicles()
    gap = times(12.0, v1["n2"]["v"]) - times(10.0, v1["n1"]["v"])
    assert int(np.argmin(gap)) == 46 and gap.min() < 0.5
    [rear] = findings(out, "rear_end")
    assert (rear["vid"], rear["other_vid"], rear["position_m"]) == ("n2", "n1", 92.0)
    assert rear["margin"] == pytest.approx(gap.min() - 1.0)

    # perpendicular e3 and n2 in the merging zone together: n2 [26.14, 27.23], e3 [26.8, 27.8]
    [lat] = findings(out, "lateral")
    assert (lat["vid"], lat["other_vid"], lat["position_m"]) == ("e3", "n2", 150.0)
    t_n2 = times(12.0, v1["n2"]["v"])
    assert lat["margin"] == pytest.approx(26.8 - t_n2[80])

    # e5 (order 5) enters the merging zone 2 s before w4 (order 4)
    [order] = findings(out, "order")
    assert (order["vid"], order["other_vid"], order["position_m"]) == ("e5", "w4", 150.0)
    assert order["margin"] == pytest.approx(-2.0)
    assert len(d["violations"]) == 3


def test_hand_made_log_warnings_are_each_reported(capsys, hand_log):
    code, out, _ = run(capsys, "audit", hand_log, "--json")
    assert code == 1
    [speed] = findings(out, "speed_bounds", "warnings")
    assert (speed["vid"], speed["position_m"], speed["margin"]) == ("s6", 50.0, -2.0)
    [relax] = findings(out, "relax_gap", "warnings")
    assert (relax["vid"], relax["position_m"]) == ("w4", 60.0)
    assert relax["margin"] == pytest.approx(1e-3 - 0.01)
    [slack] = findings(out, "slack", "warnings")
    assert (slack["vid"], slack["position_m"]) == ("w4", 120.0)
    [fallback] = findings(out, "fallback", "warnings")
    assert (fallback["vid"], fallback["position_m"]) == ("s6", 80.0)
    [opp] = findings(out, "opposite_order", "warnings")  # e5 also leaves before w4
    assert (opp["vid"], opp["other_vid"]) == ("e5", "w4")
    kinds = {f["kind"] for f in json.loads(out)["warnings"]}
    assert not kinds & {"time_step", "exit_speed", "incomplete", "no_plans"}  # clean otherwise


def test_hand_made_log_text_output(capsys, hand_log):
    code, out, _ = run(capsys, "audit", hand_log)
    assert code == 1
    lines = out.splitlines()

    def line(kind: str) -> str:
        [hit] = [ln for ln in lines if ln.split()[1:2] == [kind]]
        return hit

    assert line("rear_end").startswith("VIOLATION") and "n2 (vs n1)" in line("rear_end")
    assert "92 m" in line("rear_end") and "margin -0.5" in line("rear_end")
    assert "e3 (vs n2)" in line("lateral") and "150 m" in line("lateral")
    assert "e5 (vs w4)" in line("order") and "margin -2 s" in line("order")
    assert line("speed_bounds").startswith("warning") and "s6" in line("speed_bounds")
    assert "50 m" in line("speed_bounds") and "margin -2 m/s" in line("speed_bounds")
    assert "w4" in line("relax_gap") and "60 m" in line("relax_gap")
    assert lines[-1].startswith("UNSAFE: 3 violation(s)")


def test_warnings_alone_pass_unless_strict(capsys, tmp_path):
    path = write_hand_made_log(tmp_path / "s6.mcap", ["s6"])
    code, out, _ = run(capsys, "audit", path)
    assert code == 0, out
    assert "speed_bounds" in out and "fallback" in out
    assert run(capsys, "audit", path, "--strict")[0] == 1


def test_without_metadata_the_defaults_are_used_with_a_warning(capsys, tmp_path):
    path = write_hand_made_log(tmp_path / "bare.mcap", ["n1", "n2"], metadata=False)
    code, out, err = run(capsys, "audit", path, "--json")
    assert code == 1
    assert json.loads(out)["params_from"] == "defaults"
    assert "default parameters" in err and err.count("\n") == 1
    [rear] = findings(out, "rear_end")
    assert (rear["vid"], rear["position_m"]) == ("n2", 92.0)


def test_incomplete_trips_are_warnings(capsys, tmp_path):
    path = write_hand_made_log(tmp_path / "noexit.mcap", ["n1", "e3"], keep_exit=False)
    code, out, _ = run(capsys, "audit", path, "--json")
    assert code == 0
    assert {f["vid"] for f in findings(out, "incomplete", "warnings")} == {"n1", "e3"}


def test_duplicate_orders_are_a_violation(capsys, tmp_path):
    path = tmp_path / "dup.mcap"
    keys = RunKeys("dup")
    with LogWriter(path, clock=lambda: 0.0) as w:
        for vid, t0 in (("a", 0.0), ("b", 5.0)):
            v = np.full(N_STEPS, 10.0)
            t = times(t0, v)
            for k in range(N_STEPS):
                last = k == N_STEPS - 1
                msg = PlanMessage(vid=vid, order=1, direction="N", vtype="cv", k=k,
                                  t=float(t[k]), v=10.0, fuel_g=0.0, elec_J=0.0, soc=None,
                                  pred_t=(), pred_E=(), solve_ms=0.0,
                                  status="exit" if last else "optimal", pid=1)
                w.write(keys.plan(vid), msg.encode(), round(t[k] * 1e9), round(t[k] * 1e9))
    code, out, _ = run(capsys, "audit", path, "--json")
    assert code == 1
    [dup] = findings(out, "duplicate_order")
    assert {dup["vid"], dup["other_vid"]} == {"a", "b"}


def test_audit_text_file_exits_2(capsys, tmp_path):
    text = tmp_path / "a.txt"
    text.write_text("hello")
    code, out, err = run(capsys, "audit", text)
    assert code == 2 and out == ""
    assert err.startswith("NotALogError: ") and len(err.splitlines()) == 1


def test_audit_imports_nothing_of_the_controller():
    import ast
    from pathlib import Path

    import signalfree.launch.log_audit as mod
    import signalfree.launch.logs as logs

    for source in (mod.__file__, logs.__file__):
        tree = ast.parse(Path(source).read_text())
        names = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        names += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [n for n in names if "vehicle_agent" in n or "coordinator" in n], source


def test_audit_of_a_log_without_plans_exits_2(capsys, tmp_path):
    path = tmp_path / "empty.mcap"
    with LogWriter(path, clock=lambda: 0.0) as w:
        w.write("sf/r1/coord/event", b"x", 0, 0)
    code, out, err = run(capsys, "audit", path)
    assert code == 2 and out == ""
    assert err.startswith("LogError: ") and "no plan message" in err
