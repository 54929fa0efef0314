"""``signalfree replay --check``: the real AgentCore re-run on a log's recorded inputs.

Tampered logs are copies of the shared 6-CAV ``small_log`` rewritten as valid MCAP logs with
one recorded value changed; each must be caught at the right vehicle and step, and nowhere
else. Exit codes: 0 no difference, 1 a difference, 2 an unreadable log.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
from conftest import run_cli, truncated_copy

from signalfree.common.messages import PlanMessage, decode_message
from signalfree.launch.recording import LogReader, LogWriter
from signalfree.launch.log_check import COMPARED, NOT_IN_LOG, check_log

VEHICLES = [f"v0{i}" for i in range(1, 7)]


def _copy_with(src, dst, change=None, metadata=None):
    """Write ``dst``: every metadata record and message of ``src``, with ``change(topic,
    payload)`` -> new payload (None drops the message) and ``metadata(name, record)`` -> new
    record."""
    with LogReader(src) as reader, LogWriter(dst, stamp=False) as writer:
        for name, data in reader.metadata_records():
            writer.add_metadata(name, metadata(name, data) if metadata else data)
        for rec in reader.messages():
            payload = change(rec.topic, rec.payload) if change else rec.payload
            if payload is not None:
                writer.write(rec.topic, payload, rec.publish_time_ns, rec.log_time_ns)
    return dst


def _alter_plans(topic_suffix, select, **fields):
    """A ``change`` that rewrites the plans on keys ending in ``topic_suffix`` for which
    ``select(plan)`` holds: each field a new value or a function of the old one."""
    def change(topic, payload):
        if topic.endswith(topic_suffix):
            msg = decode_message(payload)
            if isinstance(msg, PlanMessage) and select(msg):
                new = {name: (f(getattr(msg, name)) if callable(f) else f)
                       for name, f in fields.items()}
                return dataclasses.replace(msg, **new).encode()
        return payload
    return change


def _only(report, vid):
    """The one vehicle that differs must be ``vid``."""
    bad = [v for v, c in report.vehicles.items() if not c.ok]
    assert bad == [vid], {v: c.first for v, c in report.vehicles.items() if c.first}
    return report.vehicles[vid]


def test_a_fresh_log_is_reproduced_bit_for_bit(small_log, capsys):
    code, out, _ = run_cli(capsys, "replay", "--check", small_log, "--json")
    report = json.loads(out)
    assert code == 0, report["mismatches"][:3]
    assert report["ok"] and report["mismatch_count"] == 0 and report["mismatches"] == []
    assert report["plans_by"] == "time"
    assert "solve_ms" not in report["compared"] and "pid" not in report["compared"]
    assert {"k", "t", "v", "fuel_g", "elec_J", "soc", "pred_t", "pred_E", "status", "used",
            "order"} <= set(report["compared"])
    # every step of every vehicle, k = 0..80 and the exit plan, made by the re-run agent
    assert report["steps_checked"] == 6 * 81
    assert set(report["vehicles"]) == set(VEHICLES)
    for c in report["vehicles"].values():
        assert (c["rerun"], c["recorded"], c["differing"], c["stopped"]) == (81, 81, 0, "")
    code, out, _ = run_cli(capsys, "replay", "--check", small_log)
    assert code == 0 and "OK: every plan reproduced bit for bit" in out


def test_a_changed_prediction_is_caught_at_its_vehicle_and_step(small_log, tmp_path, capsys):
    bad = _copy_with(small_log, tmp_path / "pred.mcap", _alter_plans(
        "/cav/v03/plan", lambda p: p.k == 10, pred_E=lambda e: e[:5] + (e[5] + 1.0,) + e[6:]))
    code, out, _ = run_cli(capsys, "replay", "--check", bad)
    assert code == 1
    assert "DIFFERS v03: 1 step(s), first at k=10: pred_E max|Δ| 1 at [5]" in out
    assert "FAILED" in out
    c = _only(check_log(bad), "v03")
    # the re-run agent made the original plan: only the changed step differs
    assert (c.differing, c.first.k, c.first.fields) == (1, 10, ["pred_E"])
    assert c.first.values["pred_E"] == {"max_abs": pytest.approx(1.0), "at": 5}


def test_a_changed_state_and_used_list_are_caught(small_log, tmp_path):
    def change(topic, payload):
        payload = _alter_plans("/cav/v05/plan", lambda p: p.k == 20,
                               fuel_g=lambda f: f + 1e-9)(topic, payload)
        return _alter_plans("/cav/v05/plan", lambda p: p.k == 30, used=())(topic, payload)

    c = _only(check_log(_copy_with(small_log, tmp_path / "state.mcap", change)), "v05")
    assert (c.differing, c.first.k, c.first.fields) == (2, 20, ["fuel_g"])
    recorded, rerun = c.first.values["fuel_g"]
    assert recorded - rerun == pytest.approx(1e-9)


def test_changed_inputs_change_the_re_run(small_log, tmp_path):
    """The relayed copies of v02's plans that reach v03 (its lateral predecessor) are
    shifted 3 s later: v03's re-run agent must then plan otherwise than it did."""
    bad = _copy_with(small_log, tmp_path / "relay.mcap", _alter_plans(
        "/cav/v03/relay", lambda p: p.vid == "v02", t=lambda t: t + 3.0,
        pred_t=lambda ts: tuple(t + 3.0 for t in ts)))
    c = _only(check_log(bad), "v03")
    assert c.differing > 0


def test_a_missing_plan_is_reported(small_log, tmp_path):
    bad = _copy_with(small_log, tmp_path / "gap.mcap",
                     lambda topic, payload: None if topic.endswith("/cav/v02/plan")
                     and PlanMessage.decode(payload).k == 40 else payload)
    report = check_log(bad, vehicles=["v02"])
    c = report.vehicles["v02"]
    assert list(report.vehicles) == ["v02"]
    assert (c.differing, c.first.k, c.first.fields) == (1, 40, [NOT_IN_LOG])
    assert (c.rerun, c.recorded) == (81, 80)


def test_the_params_come_from_the_log(small_log, tmp_path, capsys):
    def t_delta(value):
        def metadata(name, record):
            if name != "params":
                return record
            road = json.loads(record["road"])
            if value is None:
                del road["t_delta_s"]
            else:
                road["t_delta_s"] = value
            return {**record, "road": json.dumps(road)}
        return metadata

    # other recorded params, same messages: the re-run follows the record, and differs
    other = _copy_with(small_log, tmp_path / "params.mcap", metadata=t_delta(3.0))
    code, out, _ = run_cli(capsys, "replay", "--check", other, "--json")
    report = json.loads(out)
    assert code == 1 and report["mismatch_count"] > 0
    # a record without a field is refused, not completed with the default
    partial = _copy_with(small_log, tmp_path / "partial.mcap", metadata=t_delta(None))
    code, _, err = run_cli(capsys, "replay", "--check", partial)
    assert code == 2 and "road.t_delta_s" in err


def test_a_truncated_log_checks_up_to_its_end(small_log, tmp_path):
    report = check_log(truncated_copy(small_log, tmp_path / "cut.mcap"))
    assert report.truncated and report.ok, {v: c.first for v, c in report.vehicles.items()}
    assert any(c.stopped for c in report.vehicles.values())
    assert 0 < report.steps_checked < 6 * 81


def test_unknown_vehicle_and_unreadable_logs_exit_2(small_log, tmp_path, capsys):
    code, _, err = run_cli(capsys, "replay", "--check", small_log, "--vehicles", "v99")
    assert code == 2 and "v99" in err
    path = tmp_path / "notes.mcap"
    path.write_text("not a log\n")
    code, _, err = run_cli(capsys, "replay", "--check", path)
    assert code == 2 and "NotALogError" in err
    code, _, err = run_cli(capsys, "replay", "--check", tmp_path / "none.mcap")
    assert code == 2 and "no such file" in err


def test_compared_fields_are_every_plan_field_but_the_unreproducible():
    assert set(COMPARED) == set(PlanMessage.FIELDS) - {"solve_ms", "pid"}


@pytest.mark.slow
def test_a_real_time_run_is_reproduced(tmp_path, capsys):
    """A multi-process ``run --realtime`` log: each agent is re-run as a real-time agent,
    fed, before each step, the relayed plans its recorded ``used`` names."""
    log = tmp_path / "rt.mcap"
    code, _, _ = run_cli(capsys, "run", "--vehicles", "4", "--realtime", "4", "--out", log)
    assert code == 0
    code, out, _ = run_cli(capsys, "replay", "--check", log, "--json")
    report = json.loads(out)
    assert report["plans_by"] == "used"
    assert code == 0 and report["steps_checked"] == 4 * 81, report["mismatches"]
