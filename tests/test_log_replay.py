"""``signalfree replay``: re-publishing a log under a new run id, and ``replay --check``.

The replay runs over an InMemoryBus and over real Zenoh sessions on loopback (a router on a
free 127.0.0.1 port, client sessions from ``common/zenoh_config``); the check re-solves the
shared 6-CAV ``small_log`` (about 5 s per full check).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading

import pytest

from signalfree.common.bus import InMemoryBus, key_expr_regex
from signalfree.common.keys import RunKeys
from signalfree.common.messages import PlanMessage, decode_message
from signalfree.launch.recording import LogReader, LogWriter
from signalfree.launch import cli
from signalfree.launch.log_replay import (
    PLANT,
    PRED,
    SEQUENCE,
    USED,
    ReplayConfig,
    StopFlag,
    check_log,
    main,
    recorded_run_id,
    replay,
)

WAIT_S = 20.0  # the longest any wait for a message may take [s, wall]


def _recorded(path):
    with LogReader(path) as reader:
        return recorded_run_id(reader), list(reader.messages())


def _collector(bus, keys):
    got: list[tuple[str, bytes]] = []
    bus.subscribe(keys.everything(), lambda key, payload: got.append((key, payload)))
    return got


def _copy_with(src, dst, change):
    """Write ``dst``: every metadata record and message of ``src``, with ``change(topic,
    payload)`` -> new payload, or None to drop the message."""
    with LogReader(src) as reader, LogWriter(dst, stamp=False) as writer:
        for name, data in reader.metadata_records():
            writer.add_metadata(name, data)
        for rec in reader.messages():
            payload = change(rec.topic, rec.payload)
            if payload is not None:
                writer.write(rec.topic, payload, rec.publish_time_ns, rec.log_time_ns)
    return dst


def _alter_plan(vid, k, **fields):
    """A ``change`` for :func:`_copy_with` that rewrites one plan on ``vid``'s own plan key
    (the relayed copies stay as they were)."""
    def change(topic, payload):
        if topic.endswith(f"/cav/{vid}/plan"):
            msg = decode_message(payload)
            if msg.k == k:
                new = {name: (f(getattr(msg, name)) if callable(f) else f)
                       for name, f in fields.items()}
                return dataclasses.replace(msg, **new).encode()
        return payload
    return change


# -- replay over the in-memory bus -------------------------------------------------------------
def test_replay_delivers_every_message_once_in_order_under_the_new_prefix(small_log):
    old, recorded = _recorded(small_log)
    keys = RunKeys("replay1")
    with InMemoryBus() as bus:
        got = _collector(bus, keys)
        stats = replay(small_log, bus, keys, rate=0)
    old_prefix = RunKeys(old).prefix + "/"
    assert got == [(keys.prefix + "/" + rec.topic[len(old_prefix):], rec.payload)
                   for rec in recorded]
    assert stats.published == len(recorded) > 1000
    assert stats.passes == 1 and not stats.stopped and stats.skipped == 0
    times = [rec.log_time_ns for rec in recorded]
    assert times == sorted(times)  # log-time order, which the bus saw unchanged


def test_replay_topics_filter_on_the_key_without_run_prefix(small_log):
    old, recorded = _recorded(small_log)
    keys = RunKeys("replay2")
    plan = key_expr_regex(RunKeys(old).all_plans())
    expected = [rec.payload for rec in recorded if plan.match(rec.topic)]
    with InMemoryBus() as bus:
        got = _collector(bus, keys)
        stats = replay(small_log, bus, keys, rate=0, topics=["cav/*/plan"])
    assert [p for _, p in got] == expected
    assert all(key_expr_regex(keys.all_plans()).match(k) for k, _ in got)
    assert stats.filtered == len(recorded) - len(expected) > 0
    assert set(stats.per_topic) == {f"cav/v0{i}/plan" for i in range(1, 7)}


def test_replay_keeps_the_recorded_timing_scaled_by_rate(small_log):
    _, recorded = _recorded(small_log)
    now = [100.0]
    at: list[float] = []

    def sleep(s):
        assert s > 0
        now[0] += s

    keys = RunKeys("replay3")
    with InMemoryBus() as bus:
        bus.subscribe(keys.everything(), lambda key, payload: at.append(now[0]))
        replay(small_log, bus, keys, rate=4.0, clock=lambda: now[0], sleep=sleep)
    t0 = recorded[0].log_time_ns
    expected = [100.0 + (rec.log_time_ns - t0) / 1e9 / 4.0 for rec in recorded]
    assert at == pytest.approx(expected, abs=1e-9)
    assert at[-1] - at[0] == pytest.approx((recorded[-1].log_time_ns - t0) / 4e9)


def test_replay_loops_until_stopped(small_log):
    _, recorded = _recorded(small_log)
    n = len(recorded)
    target = (5 * n + 1) // 2  # halfway through the third pass
    keys = RunKeys("replay4")
    stop = StopFlag()
    with InMemoryBus() as bus:
        got = _collector(bus, keys)
        bus.subscribe(keys.everything(),
                      lambda *_: stop.set() if len(got) >= target else None)
        stats = replay(small_log, bus, keys, rate=0, loop=True, stop_event=stop)
    assert stats.stopped and stats.passes == 2
    assert len(got) == stats.published == target
    assert got[n][1] == recorded[0].payload  # each pass starts again at the first message


def test_replay_refuses_a_filter_that_matches_nothing_and_a_bad_rate(small_log):
    keys = RunKeys("replay5")
    with InMemoryBus() as bus:
        with pytest.raises(ValueError, match="matches no topic"):
            replay(small_log, bus, keys, rate=0, topics=["nothing/*"])
        with pytest.raises(ValueError, match="rate"):
            replay(small_log, bus, keys, rate=-1)


# -- replay over Zenoh ---------------------------------------------------------------------
def test_replay_reaches_a_zenoh_subscriber(small_log, capsys):
    from signalfree.common.zenoh_bus import ZenohBus, open_router
    from signalfree.common.zenoh_config import client_config

    _, recorded = _recorded(small_log)
    keys = RunKeys("zreplay")
    got: list[str] = []
    lock = threading.Lock()
    all_in = threading.Event()

    def on_message(key, payload):
        with lock:
            got.append(key)
            if len(got) >= len(recorded):
                all_in.set()

    with open_router() as router, \
            ZenohBus.open(client_config(router.endpoint)) as viewer, \
            ZenohBus.open(client_config(router.endpoint)) as probe:
        viewer.subscribe(keys.everything(), on_message)
        # The viewer plays the recorder's part: its token, declared after its subscriber on
        # the same session, reaches another session only once the router routes to it.
        viewer.liveliness_token(keys.recorder_alive())
        routed = threading.Event()
        probe.watch_liveliness(keys.recorder_alive(), lambda _k: routed.set(), lambda _k: None)
        assert routed.wait(WAIT_S)
        code = main(ReplayConfig(log=small_log, rate=1000.0, run_id=keys.run_id,
                                 endpoint=router.endpoint))
        assert code == 0
        assert all_in.wait(WAIT_S), f"{len(got)} of {len(recorded)} messages arrived"
    assert len(got) == len(recorded)
    assert all(k.startswith(keys.prefix + "/") for k in got)
    out = capsys.readouterr().out
    assert f"replay done: {len(recorded)} message(s) published as run zreplay" in out


def test_replay_own_router_prints_its_endpoint(small_log, capsys):
    old, recorded = _recorded(small_log)
    events = sum(rec.topic == RunKeys(old).event() for rec in recorded)
    code = main(ReplayConfig(log=small_log, rate=0, topics=("coord/event",), json=True))
    assert code == 0
    out, err = capsys.readouterr()
    assert "replay router ready tcp/127.0.0.1:" in err
    stats = json.loads(out)
    assert stats["published"] == events > 0 and stats["per_topic"] == {"coord/event": events}
    assert stats["run_id"] != old


def test_replay_refuses_the_recorded_run_id(small_log, capsys):
    old, _ = _recorded(small_log)
    code = cli.main(["replay", str(small_log), "--run-id", old, "--rate", "0"])
    assert code == 2
    assert "ConfigError" in capsys.readouterr().err


def test_ctrl_c_stops_a_looping_replay_cleanly(small_log):
    proc = subprocess.Popen(
        [sys.executable, "-m", "signalfree.launch.cli", "replay", str(small_log), "--loop",
         "--rate", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        started = threading.Event()
        lines: list[str] = []

        def read():
            for line in proc.stdout:
                lines.append(line)
                if line.startswith("replaying "):
                    started.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        assert started.wait(WAIT_S), lines
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(WAIT_S) == 0, proc.stderr.read()
        reader.join(WAIT_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(WAIT_S)
        proc.stdout.close()
        proc.stderr.close()
    assert lines[0].startswith("replay router ready tcp/127.0.0.1:")
    assert any(line.startswith("replay stopped:") for line in lines)


# -- replay --check ----------------------------------------------------------------------------
def test_check_an_untouched_log_re_verifies_every_step(small_log, capsys):
    code = cli.main(["replay", "--check", str(small_log), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0, report["mismatches"][:3]
    assert report["ok"] and report["mismatch_count"] == 0 and report["mismatches"] == []
    assert report["steps_checked"] == 6 * 80
    assert report["vehicles"] == {f"v0{i}": 80 for i in range(1, 7)}
    assert report["plans_by"] == "time"
    # the same code on the same floats: not just within tolerance, identical
    assert report["max_dt_s"] == 0.0 and report["max_de_rel"] == 0.0


def test_check_reports_an_altered_prediction(small_log, tmp_path, capsys):
    bad = _copy_with(small_log, tmp_path / "altered.mcap",
                     _alter_plan("v03", 10, pred_E=lambda e: e[:5] + (e[5] + 1.0,) + e[6:]))
    code = cli.main(["replay", "--check", str(bad)])
    out = capsys.readouterr().out
    assert code == 1
    assert "MISMATCH v03 k=10 [pred]" in out
    assert "FAILED" in out
    report = check_log(bad, vehicles=["v03"])
    first = report.mismatches[0]
    assert (first.vid, first.k, first.kinds) == ("v03", 10, [PRED])
    assert first.de_j == pytest.approx(1.0)
    # k = 11 is warm-started from the altered plan, so it may differ too; nothing else does
    assert {(m.vid, m.k) for m in report.mismatches} <= {("v03", 10), ("v03", 11)}


def test_check_reports_an_altered_state_and_used_list(small_log, tmp_path):
    def change(topic, payload):
        payload = _alter_plan("v03", 20, fuel_g=lambda f: f + 1e-3)(topic, payload)
        return _alter_plan("v03", 30, used=())(topic, payload)

    bad = _copy_with(small_log, tmp_path / "altered2.mcap", change)
    report = check_log(bad, vehicles=["v03"])
    kinds = {m.k: m.kinds for m in report.mismatches}
    assert PLANT in kinds[19]  # the plant from k = 19 does not reach the recorded k = 20
    assert kinds[30] == [USED]
    found = next(m for m in report.mismatches if m.k == 30)
    assert found.used[0] == [] and found.used[1]


def test_check_reports_a_missing_plan(small_log, tmp_path):
    bad = _copy_with(small_log, tmp_path / "gap.mcap",
                     lambda topic, payload: None if topic.endswith("/cav/v02/plan")
                     and PlanMessage.decode(payload).k == 40 else payload)
    report = check_log(bad, vehicles=["v02"])
    assert [(m.k, m.kinds) for m in report.mismatches] == [(40, [SEQUENCE])]
    assert report.vehicles == {"v02": 40}


def test_check_unknown_vehicle_is_a_usage_error(small_log, capsys):
    assert cli.main(["replay", "--check", str(small_log), "--vehicles", "v99"]) == 2
    assert "v99" in capsys.readouterr().err


def test_check_not_an_mcap_file(tmp_path, capsys):
    path = tmp_path / "notes.mcap"
    path.write_text("not a log\n")
    assert cli.main(["replay", "--check", str(path)]) == 2
    assert "NotALogError" in capsys.readouterr().err
    assert cli.main(["replay", str(path), "--rate", "0"]) == 2
