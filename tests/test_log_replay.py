"""``signalfree replay``: re-publishing a log under a new run id (``replay --check``:
``test_log_check.py``).

The replay runs over an InMemoryBus and over real Zenoh sessions on loopback (a router on a
free 127.0.0.1 port, client sessions from ``common/zenoh_config``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import pytest

from signalfree.common.bus import InMemoryBus, key_expr_regex
from signalfree.common.keys import RunKeys
from signalfree.launch.recording import LogReader
from signalfree.launch import cli
from signalfree.launch.log_replay import ReplayConfig, StopFlag, main, replay
from signalfree.launch.logs import recorded_run_id

WAIT_S = 20.0  # the longest any wait for a message may take [s, wall]


def _recorded(path):
    with LogReader(path) as reader:
        return recorded_run_id(reader), list(reader.messages())


def _collector(bus, keys):
    got: list[tuple[str, bytes]] = []
    bus.subscribe(keys.everything(), lambda key, payload: got.append((key, payload)))
    return got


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


def test_replay_not_an_mcap_file(tmp_path, capsys):
    path = tmp_path / "notes.mcap"
    path.write_text("not a log\n")
    assert cli.main(["replay", str(path), "--rate", "0"]) == 2
    assert "NotALogError" in capsys.readouterr().err
