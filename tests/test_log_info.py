"""``signalfree info`` and the shared log opener ``launch/logs.py``."""

from __future__ import annotations

import json
import shutil

import pytest

from signalfree.common.errors import ConfigError, NotALogError, SchemaVersionError
from signalfree.common.keys import RunKeys
from signalfree.launch.recording import LogReader, LogWriter

from conftest import run_cli as run
from conftest import truncated_copy
from signalfree.launch.logs import open_log, plan_vid


@pytest.fixture
def truncated_log(small_log, tmp_path):
    """The first 60 % of the bytes of a small-chunked copy of ``small_log``."""
    return truncated_copy(small_log, tmp_path / "cut.mcap")


def test_info_lists_vehicles_and_topics(capsys, small_log):
    code, out, err = run(capsys, "info", small_log)
    assert code == 0, err
    assert err == ""
    assert "Truncated:     no" in out
    with LogReader(small_log) as r:
        topics = r.topics()
        total = r.message_count()
    assert f"Messages:      {total}" in out
    for topic, count in topics.items():
        line = next(ln for ln in out.splitlines() if ln.split()[:1] == [topic])
        assert f" {count} msgs" in line
    for vid in ("v01", "v02", "v03", "v04", "v05", "v06"):
        row = next(ln for ln in out.splitlines() if ln.split()[:1] == [vid])
        assert row.split()[-2:] == ["yes", "81"]
    assert "seed 3" in out and "fleet mixed" in out and "t_delta 1 s" in out


def test_info_json(capsys, small_log):
    code, out, _ = run(capsys, "info", small_log, "--json")
    assert code == 0
    d = json.loads(out)
    assert d["truncated"] is False
    assert d["time_base"] == "sim"
    assert [v["vid"] for v in d["vehicles"]] == ["v01", "v02", "v03", "v04", "v05", "v06"]
    assert [v["order"] for v in d["vehicles"]] == [1, 2, 3, 4, 5, 6]
    assert all(v["complete"] and v["plans"] == 81 for v in d["vehicles"])
    assert all(v["travel_time_s"] > 0 and v["admit_from"] == "plan" for v in d["vehicles"])
    assert d["messages"] == sum(t["count"] for t in d["topics"])
    plan = next(t for t in d["topics"] if t["topic"].endswith("/v01/plan"))
    assert plan["count"] == 81
    assert plan["rate_hz"] == pytest.approx(81 / d["duration_s"])
    assert d["end_s"] - d["start_s"] == pytest.approx(d["duration_s"])
    sc = d["scenario"]
    assert (sc["L_m"], sc["S_m"], sc["ds_m"], sc["Np"], sc["t_delta_s"]) == (150, 10, 2, 30, 1)
    assert (sc["seed"], sc["rate_veh_h_lane"], sc["fleet"]) == (3, 700, "mixed")
    assert d["software"]["schema_version"] == 1 and d["software"]["version"]


def test_info_on_a_truncated_copy_says_so(capsys, small_log, tmp_path):
    data = small_log.read_bytes()  # a raw cut: whatever its chunks, this is truncated
    cut_log = tmp_path / "cut.mcap"
    cut_log.write_bytes(data[:int(len(data) * 0.6)])
    code, out, err = run(capsys, "info", cut_log)
    assert code == 0, err
    assert "Truncated:     yes" in out
    assert "truncated" in err and "Traceback" not in err


def test_info_on_a_truncated_log_describes_its_complete_part(capsys, truncated_log):
    code, out, err = run(capsys, "info", truncated_log, "--json")
    assert code == 0
    d = json.loads(out)
    assert d["truncated"] is True
    assert 0 < d["read"]["bytes_read"] < d["read"]["bytes_total"]
    assert 0 < d["messages"] < 1236
    assert any(v["plans"] for v in d["vehicles"])
    assert any(not v["complete"] for v in d["vehicles"])  # cut off, or no plan at all
    assert len(d["vehicles"]) == 6  # the scenario's vehicles without plans are listed too
    assert err.count("\n") == 1 and "truncated" in err


def test_info_on_a_text_file_exits_2_with_one_line(capsys, tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a log\n")
    code, out, err = run(capsys, "info", text)
    assert code == 2
    assert out == ""
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith("NotALogError: ") and "Traceback" not in err


def test_info_on_a_missing_file_exits_2(capsys, tmp_path):
    code, _, err = run(capsys, "info", tmp_path / "nope.mcap")
    assert code == 2
    assert err.startswith("ConfigError: ") and len(err.strip().splitlines()) == 1


def test_info_on_a_newer_schema_exits_2(capsys, tmp_path):
    path = tmp_path / "future.mcap"
    with LogWriter(path, stamp=False, clock=lambda: 0.0) as w:
        w.add_metadata("signalfree", {"version": "9.0", "schema_version": "99"})
    code, _, err = run(capsys, "info", path)
    assert code == 2
    assert err.startswith("SchemaVersionError: ") and len(err.strip().splitlines()) == 1


def test_info_without_metadata_or_messages(capsys, tmp_path):
    path = tmp_path / "empty.mcap"
    with LogWriter(path, clock=lambda: 0.0):
        pass
    code, out, err = run(capsys, "info", path)
    assert code == 0, err
    assert "Messages:      0" in out and "Scenario:      unknown" in out


# --- launch/logs.py ------------------------------------------------------------------------

def test_open_log_collects_plans_and_trips(small_log):
    with open_log(small_log) as run_log:
        assert not run_log.truncated
        assert sorted(run_log.plans) == ["v01", "v02", "v03", "v04", "v05", "v06"]
        for vid, plans in run_log.plans.items():
            assert [m.k for m in plans] == list(range(81))
            assert all(m.vid == vid for m in plans)
        assert list(run_log.trips) == ["v01", "v02", "v03", "v04", "v05", "v06"]  # by order
        assert all(t.complete for t in run_log.trips.values())
        assert run_log.scenario is not None and run_log.params is not None
        assert run_log.metadata_note == ""
        assert run_log.undecodable == 0 and run_log.duplicates == 0
        assert run_log.road.t_delta_s == 1.0


def test_open_log_skips_and_counts_bad_plans(tmp_path, small_log):
    keys = RunKeys("bad")
    path = tmp_path / "bad.mcap"
    with open_log(small_log) as good:
        first = good.plans["v01"][0]
    with LogWriter(path, clock=lambda: 0.0) as w:
        w.write(keys.plan("v01"), first.encode(), 0, 0)
        w.write(keys.plan("v01"), first.encode(), 0, 0)  # a duplicate k
        w.write(keys.plan("v01"), b"\xc1 not msgpack", 1, 1)
        w.write(keys.plan("v09"), first.encode(), 2, 2)  # v01's plan on v09's topic
        w.write(keys.relay("v02"), first.encode(), 3, 3)  # relayed copies are not plans
    with open_log(path) as run_log:
        assert list(run_log.plans) == ["v01"] and len(run_log.plans["v01"]) == 1
        assert run_log.undecodable == 2 and run_log.duplicates == 1
        assert run_log.scenario is None and run_log.params is None
        assert "no 'scenario' and 'params' metadata" in run_log.metadata_note


def test_a_plan_from_another_pid_than_the_announce_is_skipped(tmp_path, small_log):
    # a compromised vehicle's second process forges plans on its own key: the first announce
    # names the process whose plans count, as the coordinator's wrong_pid rule does
    from dataclasses import replace

    from signalfree.common.messages import AnnounceMessage

    keys = RunKeys("pid")
    path = tmp_path / "forged.mcap"
    with open_log(small_log) as good:
        genuine = good.plans["v01"][:3]
    pid = genuine[0].pid
    forged = replace(genuine[2], k=79, pid=pid + 1)
    with LogWriter(path, clock=lambda: 0.0) as w:
        w.write(keys.plan("v01"), forged.encode(), 0, 0)  # claims a time before the announce
        w.write(keys.announce("v01"), AnnounceMessage("v01", genuine[0].vtype,
                genuine[0].direction, genuine[0].t, genuine[0].v, pid).encode(), 1, 1)
        w.write(keys.plan("v01"), replace(genuine[1], pid=pid + 1).encode(), 1, 1)
        for i, plan in enumerate(genuine):
            w.write(keys.plan("v01"), plan.encode(), 2 + i, 2 + i)
    with open_log(path) as run_log:
        assert [m.k for m in run_log.plans["v01"]] == [0, 1, 2]
        assert all(m.pid == pid for m in run_log.plans["v01"])
        assert run_log.wrong_pid == 2 and run_log.skipped == {"wrong_pid": 2}
        assert run_log.duplicates == 0
        assert run_log.dropped_counts() == {"wrong_pid_in_log": 2}


def test_open_log_errors(tmp_path):
    with pytest.raises(ConfigError):
        open_log(tmp_path / "missing.mcap")
    with pytest.raises(ConfigError):
        open_log(tmp_path)
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(NotALogError):
        open_log(tmp_path / "x.txt")
    path = tmp_path / "future.mcap"
    with LogWriter(path, stamp=False, clock=lambda: 0.0) as w:
        w.add_metadata("signalfree", {"version": "9.0", "schema_version": "99"})
    with pytest.raises(SchemaVersionError):
        open_log(path)


def test_plan_vid():
    assert plan_vid("sf/r1/cav/v03/plan") == "v03"
    assert plan_vid("sf/r1/cav/v03/relay") is None
    assert plan_vid("sf/r1/coord/event") is None


def test_open_log_on_a_copy_leaves_the_source_alone(small_log, tmp_path):
    copy = shutil.copy(small_log, tmp_path / "copy.mcap")
    with open_log(copy) as run_log:
        assert run_log.start_ns == 0 and run_log.end_ns > 0
