"""``signalfree baseline LOG``: SUMO and the floor on a recorded log's own arrivals."""

from __future__ import annotations

import json

import pytest
from conftest import run_cli
from signalfree.launch import baseline as baseline_cmd
from signalfree.launch import open_log, sumo_baseline
from signalfree.launch.recording import LogReader, LogWriter

needs_sumo = pytest.mark.skipif(not sumo_baseline.available(),
                                reason="SUMO not installed (pip install 'signalfree[sumo]')")


@pytest.mark.slow
@needs_sumo
def test_baseline_of_a_log_uses_its_own_arrivals(small_log, capsys) -> None:
    code, out, err = run_cli(capsys, "baseline", small_log, "--json")
    assert code == 0, err
    rows = {r["name"]: r for r in json.loads(out)}
    assert list(rows) == ["signalfree fifo (this log)", "floor (each axis alone)",
                          "solo (each CAV alone)", "SUMO actuated signal", "SUMO static signal"]
    with open_log(small_log) as log:
        a = log.assessment()
        n = len(log.scenario.vehicles)
    own = rows["signalfree fifo (this log)"]
    assert own["n"] == n and own["mean_s"] == pytest.approx(a.mean_travel_time_s)
    assert own["violations"] == 0 and own["stops_per_veh"] is not None
    for name in ("SUMO actuated signal", "SUMO static signal", "floor (each axis alone)"):
        assert rows[name]["n"] == n  # every vehicle of the log crossed
    # nothing beats each CAV alone on an empty road, and a signal makes someone wait
    assert min(r["mean_s"] for r in rows.values()) == rows["solo (each CAV alone)"]["mean_s"]
    assert rows["SUMO static signal"]["mean_s"] > own["mean_s"]
    # the CV model beside HBEFA's, over the log's own CV trips
    model, hbefa = own["extra"]["CV fuel, model [g]"], own["extra"]["CV fuel, HBEFA [g]"]
    assert model > 0 and hbefa > 0
    code, out, _ = run_cli(capsys, "baseline", small_log)
    assert code == 0 and "SUMO actuated signal" in out and "stops/veh" in out
    assert "CV fuel, HBEFA [g]" in out


def test_cv_scorers_get_the_logs_cv_trips_and_add_columns(small_log) -> None:
    seen = {}

    def scorer(cv_trips):
        seen.update(cv_trips)
        return {"cv fuel [g]": sum(t.fuel_g for t in cv_trips.values())}

    with open_log(small_log) as log:
        row = baseline_cmd.log_row(log, [scorer])
        cvs = {vid for vid, t in log.trips.items() if t.vtype == "cv"}
        total = sum(log.trips[v].fuel_g for v in cvs)
    assert cvs and set(seen) == cvs
    assert row.extra == {"cv fuel [g]": pytest.approx(total)}


def test_missing_sumo_is_one_line_and_exit_2(small_log, monkeypatch, capsys) -> None:
    monkeypatch.setattr(sumo_baseline.shutil, "which", lambda name: None)
    monkeypatch.setitem(__import__("sys").modules, "sumo", None)  # the wheel's module: absent
    code, out, err = run_cli(capsys, "baseline", small_log)
    assert code == 2 and not out
    assert err.strip().splitlines() == [
        "ConfigError: SUMO is not installed: pip install 'signalfree[sumo]'"]


@needs_sumo
def test_a_log_without_metadata_is_one_line_and_exit_2(small_log, tmp_path, capsys) -> None:
    bare = tmp_path / "bare.mcap"
    with LogReader(small_log) as r, LogWriter(bare) as w:
        for rec in r.messages():
            w.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
    code, out, err = run_cli(capsys, "baseline", bare)
    assert code == 2 and not out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "needs the log's scenario and params metadata" in lines[0]


@needs_sumo
def test_a_file_that_is_not_a_log_exits_2(tmp_path, capsys) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a log\n")
    code, _, err = run_cli(capsys, "baseline", junk)
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(capsys, "baseline", tmp_path / "absent.mcap")
    assert code == 2 and "no such file" in err
