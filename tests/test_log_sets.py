"""Split logs (``recording.LogSetWriter``) read as one run by ``LogReader``, ``open_log`` and
every log command: same messages as one file, missing parts, a truncated last part, a
restarted writer. Logs are rewrites of the session's real 6-CAV run (``small_log``), written
with a fake clock, so nothing depends on wall time."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from conftest import run_cli
from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import ConfigError, LogError
from signalfree.common.keys import RunKeys
from signalfree.launch.log_replay import replay
from signalfree.launch.logs import open_log, recorded_run_id
from signalfree.launch.recorder import RecorderConfig, build_parser, config_from_args
from signalfree.launch.recording import (
    META_PART,
    META_SOFTWARE,
    LogFileReader,
    LogReader,
    LogSetWriter,
    LogWriter,
    PartRecord,
    part_path,
)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _arrival_order(src: Path) -> tuple[str, list, list]:
    """The run id and messages of ``src`` in an order a recorder might receive them: blocks of
    50 reversed, so log times are out of order (as in sim mode, where each agent keeps its
    own sim time) and parts' time ranges overlap."""
    with LogReader(src) as r:
        rid = recorded_run_id(r)
        msgs = list(r.messages())
        meta = [(n, d) for n, d in r.metadata_records() if n not in (META_SOFTWARE, META_PART)]
    out = []
    for i in range(0, len(msgs), 50):
        out.extend(reversed(msgs[i:i + 50]))
    return rid, meta, out


def write_set(src: Path, dst: Path, **limits) -> list[Path]:
    """``src``'s messages, in arrival order, as a split set at ``dst``; its part paths."""
    rid, meta, msgs = _arrival_order(src)
    with LogSetWriter(dst, run_id=rid, clock=FakeClock(), chunk_size=8 * 1024,
                      **limits) as w:
        for name, data in meta:
            w.add_metadata(name, data)
        for rec in msgs:
            w.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
    return w.part_paths


def write_one(src: Path, dst: Path) -> Path:
    """The same messages, same order, as one unsplit file."""
    _rid, meta, msgs = _arrival_order(src)
    with LogWriter(dst, clock=FakeClock(), chunk_size=8 * 1024) as w:
        for name, data in meta:
            w.add_metadata(name, data)
        for rec in msgs:
            w.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
    return dst


@pytest.fixture(scope="module")
def one(small_log, tmp_path_factory) -> Path:
    return write_one(small_log, tmp_path_factory.mktemp("one") / "one.mcap")


@pytest.fixture(scope="module")
def by_size(small_log, tmp_path_factory) -> list[Path]:
    return write_set(small_log, tmp_path_factory.mktemp("size") / "run.mcap",
                     max_bytes=40_000)


@pytest.fixture(scope="module")
def by_time(small_log, tmp_path_factory) -> list[Path]:
    return write_set(small_log, tmp_path_factory.mktemp("time") / "run.mcap",
                     max_duration_s=4.0)


def _same_run(a: Path, b: Path) -> None:
    with LogReader(a) as ra, LogReader(b) as rb:
        assert list(ra.messages()) == list(rb.messages())
        assert ra.topics() == rb.topics()
        assert list(ra.messages("sf/*/cav/v03/plan")) == list(rb.messages("sf/*/cav/v03/plan"))
    with open_log(a) as la, open_log(b) as lb:
        assert la.plans == lb.plans and la.events == lb.events
        assert (la.scenario, la.params) == (lb.scenario, lb.params)
        aa, ab = la.assessment(), lb.assessment()
        assert aa.ok and ab.ok
        assert aa.verdict == ab.verdict
        assert aa.travel == ab.travel and aa.mean_travel_time_s == ab.mean_travel_time_s
        assert la.to_pandas().equals(lb.to_pandas())


@pytest.mark.parametrize("split", ["by_size", "by_time"])
def test_a_split_set_reads_as_the_one_file(split, one, request) -> None:
    parts = request.getfixturevalue(split)
    assert len(parts) >= 3
    assert parts[0].name == "run.mcap" and [p.name for p in parts[1:3]] == [
        "run_1.mcap", "run_2.mcap"]
    _same_run(parts[0], one)
    _same_run(parts[0].parent, one)  # the folder names the set too


def test_every_part_carries_the_metadata_and_its_part_record(by_time) -> None:
    with LogReader(by_time[0]) as whole:
        rid = recorded_run_id(whole)
        meta = whole.metadata()
    firsts = []
    for i, path in enumerate(by_time):
        with LogFileReader(path) as part:
            md = part.metadata()
            records = [PartRecord.from_metadata(d) for n, d in part.metadata_records()
                       if n == META_PART]
            assert {"scenario", "params", META_SOFTWARE} <= set(md)
            assert md["scenario"] == meta["scenario"] and md["params"] == meta["params"]
            opening, closing = records
            assert (opening.index, opening.run_id, opening.set_name) == (i, rid, "run.mcap")
            assert opening.messages is None  # known only when the part is closed
            assert closing.messages == part.message_count() > 0
            assert closing.next == (i < len(by_time) - 1)
            times = [m.log_time_ns for m in part.messages()]
            assert (closing.first_ns, closing.last_ns) == (min(times), max(times))
            firsts.append(closing.first_ns)
        with open_log(path) as alone:  # any part alone is auditable as far as it goes
            assert alone.scenario is not None and alone.params is not None
            assert len(alone.parts) == (len(by_time) if i == 0 else 1)
    assert firsts == sorted(firsts)


def test_duration_windows_bound_the_number_of_parts(by_time) -> None:
    with LogReader(by_time[0]) as r:
        times = [m.log_time_ns for m in r.messages()]
    span_s = (max(times) - min(times)) / 1e9
    assert len(by_time) <= span_s / 4.0 + 1


def test_size_limit_bounds_each_part(by_size) -> None:
    sizes = [p.stat().st_size for p in by_size]
    # the limit is checked per message on the bytes on disk: one chunk (8 KiB uncompressed
    # here) plus the summary may overshoot it
    assert all(s < 40_000 + 20_000 for s in sizes[:-1]), sizes


# -- the commands on a split set -----------------------------------------------------------
def test_info_audit_export_on_a_split_set(by_size, one, capsys, tmp_path) -> None:
    code, out, _ = run_cli(capsys, "info", by_size[0], "--json")
    d = json.loads(out)
    assert code == 0 and [p["index"] for p in d["parts"]] == list(range(len(by_size)))
    assert d["missing_parts"] == [] and not d["truncated"]
    code, ref, _ = run_cli(capsys, "info", one, "--json")
    r = json.loads(ref)
    assert (d["messages"], d["vehicles"], d["verdict"]) == (r["messages"], r["vehicles"],
                                                             r["verdict"])
    code, out, _ = run_cli(capsys, "info", by_size[0])
    assert code == 0 and f"Parts:         {len(by_size)} (run.mcap, run_1.mcap" in out
    code, out, _ = run_cli(capsys, "audit", by_size[0], "--json", "--strict")
    code1, ref, _ = run_cli(capsys, "audit", one, "--json", "--strict")
    a, b = json.loads(out), json.loads(ref)
    assert code == code1 == 0 and a.pop("log") != b.pop("log") and a == b
    assert run_cli(capsys, "export", by_size[0], "--csv", tmp_path / "a.csv")[0] == 0
    assert run_cli(capsys, "export", one, "--csv", tmp_path / "b.csv")[0] == 0
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_recover_merges_a_split_set(by_size, one, capsys, tmp_path) -> None:
    code, out, _ = run_cli(capsys, "recover", by_size[0], "-o", tmp_path / "merged.mcap")
    assert code == 0 and "rewrote all" in out
    with LogFileReader(tmp_path / "merged.mcap") as m:
        assert META_PART not in m.metadata()  # one file now, no part of a set
        assert m.metadata()["recovered"]["parts"] == str(len(by_size))
    _same_run(tmp_path / "merged.mcap", one)
    code, _, err = run_cli(capsys, "recover", by_size[0], "-o", by_size[1], "--overwrite")
    assert code == 2 and "part of the split set" in err


def test_replay_and_check_on_a_split_set(by_time, one, capsys) -> None:
    keys = RunKeys("replayset")
    got: dict[str, list] = {}
    for name, src in (("set", by_time[0]), ("one", one)):
        with InMemoryBus() as bus:
            seen: list = []
            bus.subscribe(keys.everything(), lambda k, p, seen=seen: seen.append((k, p)))
            replay(src, bus, keys, rate=0)
            got[name] = seen
    assert got["set"] == got["one"] and len(got["set"]) > 1000
    code, out, _ = run_cli(capsys, "replay", "--check", by_time[0], "--vehicles", "v01,v04")
    assert code == 0 and "OK" in out


def test_plot_and_foxglove_on_a_split_set(by_time, capsys, tmp_path) -> None:
    code, _, _ = run_cli(capsys, "plot", by_time[0].parent, "-o", tmp_path / "fig",
                           "--format", "png", "--dpi", "40")
    assert code == 0 and list((tmp_path / "fig").glob("*.png"))
    code, _out, _ = run_cli(capsys, "foxglove", by_time[0], "-o", tmp_path / "view.mcap")
    assert code == 0 and (tmp_path / "view.mcap").stat().st_size > 0


# -- damaged sets ----------------------------------------------------------------------------
def _copy_set(parts: list[Path], dst: Path) -> list[Path]:
    dst.mkdir()
    return [Path(shutil.copy(p, dst / p.name)) for p in parts]


def test_a_missing_middle_part_is_reported_and_the_rest_read(by_time, one, tmp_path, capsys,
                                                             caplog) -> None:
    parts = _copy_set(by_time, tmp_path / "gap")
    with LogFileReader(parts[1]) as lost:
        lost_n = lost.message_count()
    parts[1].unlink()
    with caplog.at_level(logging.WARNING):
        with LogReader(parts[0]) as r, LogReader(one) as ref:
            assert r.missing_parts == [1]
            assert r.message_count() == ref.message_count() - lost_n
        warned = [m for m in caplog.messages if "missing" in m]
        assert len(warned) == 1 and "run_1.mcap" in warned[0]  # one line (stderr in the CLI)
        caplog.clear()
        code, out, _ = run_cli(capsys, "info", parts[0])
        assert code == 0 and "MISSING part(s) 1" in out
        code, out, _ = run_cli(capsys, "audit", parts[0])
        assert code in (0, 1)  # judged on what is there
        assert len([m for m in caplog.messages if "missing 1 part(s)" in m]) == 2


def test_a_missing_last_part_is_seen_from_the_one_before(by_time, tmp_path) -> None:
    parts = _copy_set(by_time, tmp_path / "end")
    parts[-1].unlink()
    with LogReader(parts[0]) as r:  # the part before says `next: true`
        assert r.missing_parts == [len(parts) - 1]


def test_a_missing_first_part_reads_the_rest(by_time, tmp_path, capsys) -> None:
    parts = _copy_set(by_time, tmp_path / "head")
    parts[0].unlink()
    with open_log(parts[0]) as run:
        assert run.missing_parts == [0] and run.scenario is not None
        assert [p.index for p in run.parts] == list(range(1, len(by_time)))
    code, out, _ = run_cli(capsys, "info", tmp_path / "head")
    assert code == 0 and "MISSING part(s) 0" in out


def test_no_part_left_is_exit_2(tmp_path, capsys) -> None:
    code, _, err = run_cli(capsys, "audit", tmp_path / "none.mcap")
    assert code == 2 and "no such file" in err


def test_a_foreign_part_is_not_joined(by_time, tmp_path, caplog) -> None:
    parts = _copy_set(by_time, tmp_path / "foreign")
    _rid, _meta, msgs = _arrival_order(by_time[0])
    parts[-1].unlink()
    with LogSetWriter(tmp_path / "other.mcap", run_id="someoneelse", clock=FakeClock()) as w:
        w.write(msgs[0].topic, msgs[0].payload, 1, 1)
    # a file named as the next part, but of another set: never read as this run's
    with LogWriter(parts[-1], clock=FakeClock()) as w:
        w.add_metadata(META_PART, PartRecord(len(parts) - 1, "someoneelse",
                                             "run.mcap").to_metadata())
        w.write(msgs[0].topic, msgs[0].payload, 1, 1)
    with caplog.at_level(logging.WARNING), LogReader(parts[0]) as r:
        assert [p.index for p in r.parts()] == list(range(len(parts) - 1))
        assert r.missing_parts == [len(parts) - 1]
    assert any("not a part of this set" in m for m in caplog.messages)


def test_a_killed_writer_loses_at_most_the_flush_interval_of_its_last_part(
        small_log, tmp_path) -> None:
    """The bytes a kill -9 leaves: the closed parts whole, the open one up to its last flush
    (the fake clock stands for wall time: 1 s flush interval, messages 0.1 s apart)."""
    rid, meta, msgs = _arrival_order(small_log)
    clock = FakeClock()
    w = LogSetWriter(tmp_path / "run.mcap", run_id=rid, clock=clock, flush_interval_s=1.0,
                     max_duration_s=4.0)
    for name, data in meta:
        w.add_metadata(name, data)
    written_at: list[float] = []
    for rec in msgs[:900]:
        clock.now += 0.1
        w.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
        written_at.append(clock.now)
    assert len(w.part_paths) >= 2
    killed = tmp_path / "killed"
    killed.mkdir()
    for p in w.part_paths:  # a snapshot of the disk with the writer still open
        (killed / p.name).write_bytes(p.read_bytes())
    w.close()
    with LogReader(killed / "run.mcap") as r:
        assert r.truncated and not r.missing_parts
        assert [p.truncated for p in r.parts()] == [False] * (len(w.part_paths) - 1) + [True]
        kept = r.message_count()
    lost_s = clock.now - written_at[kept - 1] if kept else clock.now
    assert 0 < 900 - kept and lost_s <= 1.0 + 1e-9  # only the last flush interval is gone
    with LogReader(w.path) as whole:
        assert whole.message_count() == 900 and not whole.truncated


def test_a_restarted_writer_continues_in_a_new_part(small_log, tmp_path) -> None:
    rid, meta, msgs = _arrival_order(small_log)
    path = tmp_path / "run.mcap"
    first = LogSetWriter(path, run_id=rid, clock=FakeClock(), max_duration_s=4.0)
    for rec in msgs[:400]:
        first.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
    n_first = len(first.part_paths)
    before = {p: p.read_bytes() for p in first.part_paths}  # "crashes": never closed
    with pytest.raises(LogError, match="exists"):
        LogSetWriter(path, run_id=rid, overwrite=False, clock=FakeClock())
    with LogSetWriter(path, run_id=rid, resume=True, clock=FakeClock()) as again:
        for name, data in meta:
            again.add_metadata(name, data)
        assert again.current_path == part_path(path, n_first)
        for rec in msgs[400:]:
            again.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
    assert all(p.read_bytes() == data for p, data in before.items())  # nothing overwritten
    with LogReader(path) as r:
        assert [p.index for p in r.parts()] == list(range(n_first + 1))
        assert r.truncated  # the crashed writer's last part
        assert r.message_count() <= len(msgs)
    first.close()
    with LogReader(path) as r:
        assert r.message_count() == len(msgs) and not r.truncated
        assert sorted(m.log_time_ns for m in r.messages()) == [
            m.log_time_ns for m in r.messages()]


def test_overwrite_removes_the_stale_parts_of_its_own_set_only(small_log, tmp_path) -> None:
    parts = write_set(small_log, tmp_path / "run.mcap", max_duration_s=4.0)
    (tmp_path / "run_99.mcap").write_bytes(b"not ours")
    with LogSetWriter(parts[0], run_id="fresh", clock=FakeClock()) as w:
        w.write("sf/fresh/coord/event", b"x", 1, 1)
    assert not any(p.exists() for p in parts[1:]) and (tmp_path / "run_99.mcap").exists()
    with LogReader(parts[0]) as r:
        assert r.message_count() == 1


def test_split_flags_of_the_recorder(tmp_path) -> None:
    args = build_parser().parse_args(["--endpoint", "tcp/127.0.0.1:7447", "--run-id", "r1",
                                      "--out", str(tmp_path / "r.mcap"),
                                      "--max-log-duration", "600", "--max-log-size", "50"])
    cfg = config_from_args(args)
    assert (cfg.max_log_duration_s, cfg.max_log_size_mb) == (600.0, 50.0)
    for bad in ({"max_log_duration_s": 0}, {"max_log_size_mb": -1.0},
                {"max_log_size_mb": float("inf")}):
        with pytest.raises(ConfigError):
            RecorderConfig(endpoint="tcp/127.0.0.1:7447", run_id="r1", out=tmp_path / "r",
                           **bad)
    with pytest.raises(LogError):
        LogSetWriter(tmp_path / "x.mcap", run_id="r1", max_duration_s=float("nan"))


def test_a_folder_of_two_logs_is_exit_2(one, by_size, tmp_path, capsys) -> None:
    folder = tmp_path / "two"
    folder.mkdir()
    shutil.copy(one, folder / "a.mcap")
    shutil.copy(by_size[0], folder / "b.mcap")
    code, _, err = run_cli(capsys, "info", folder)
    assert code == 2 and "2 logs" in err


def test_recover_of_a_cut_part_in_place_keeps_it_in_its_set(by_time, tmp_path, capsys) -> None:
    parts = _copy_set(by_time, tmp_path / "cut")
    data = parts[-1].read_bytes()
    parts[-1].write_bytes(data[: len(data) * 3 // 4])
    with LogReader(parts[0]) as r:
        assert r.truncated and [p.truncated for p in r.parts()][-1]
    code, out, _ = run_cli(capsys, "recover", parts[-1], "-o", parts[-1], "--overwrite")
    assert code == 0 and "was truncated" in out
    with LogReader(parts[0]) as r:  # joined again, now complete
        assert not r.truncated and [p.index for p in r.parts()] == list(range(len(parts)))


def test_the_recorder_writes_a_split_set_that_reads_as_its_run(small_log, tmp_path) -> None:
    """The recorder's handler over an InMemoryBus, the real run's messages published in
    arrival order: the split log reads as the run (same plans, same assessment)."""
    from signalfree.launch.recorder import Recorder

    rid, meta, msgs = _arrival_order(small_log)
    path = tmp_path / "rec.mcap"
    with InMemoryBus() as bus, LogSetWriter(path, run_id=rid, clock=FakeClock(),
                                            max_duration_s=3.0) as writer:
        for name, data in meta:
            writer.add_metadata(name, data)
        with Recorder(bus, RunKeys(rid), writer) as rec:
            for m in msgs:
                bus.publish(m.topic, m.payload)
            assert rec.wait_for_messages(len(msgs), timeout_s=30.0)
    assert len(writer.part_paths) >= 4
    with open_log(path) as split, open_log(small_log) as ref:
        assert split.plans == ref.plans and split.events == ref.events
        assert split.assessment().verdict == ref.assessment().verdict
        assert split.assessment().travel == ref.assessment().travel


@pytest.mark.slow
def test_a_split_distributed_run_equals_the_unsplit_one(tmp_path) -> None:
    """``signalfree run`` with ``--max-log-duration``: the same applied states and verdict as
    the same deterministic run recorded to one file (and the summary read from the set)."""
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate
    from signalfree.launch.run import RunConfig, main

    P = Params()
    sc = generate(8, 700, 2, "mixed", P.road, P.body)
    got = {}
    for name, kw in (("one", {}), ("split", {"max_log_duration_s": 4.0})):
        out = tmp_path / f"{name}.mcap"
        summary, code = main(RunConfig(sc, P, out, f"split{name}", progress=False,
                                       timeout_s=300, **kw))
        assert code == 0, summary
        with open_log(out) as run:
            got[name] = (len(run.parts), {v: [(m.k, m.t, m.v, m.soc, m.status) for m in ms]
                                          for v, ms in run.plans.items()},
                         run.assessment().verdict)
    assert got["one"][0] == 1 and got["split"][0] >= 3
    assert got["one"][1:] == got["split"][1:]


@pytest.mark.parametrize("argv", [["--max-log-size", "-1"], ["--max-log-duration", "nan"],
                                  ["--max-log-duration", "0"]])
def test_bad_split_flags_are_exit_2(argv, capsys) -> None:
    code, _, err = run_cli(capsys, "run", *argv, "--vehicles", "2", "--print-config")
    assert code == 2 and err.count("\n") == 1 and "must be a positive number" in err
