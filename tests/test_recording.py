"""MCAP logs: write/read round trip, truncated files, recovery, flushing, decoding."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from signalfree.common.errors import (
    LogError,
    MessageError,
    MissingTopicError,
    NotALogError,
    SchemaVersionError,
)
from signalfree.common.keys import RunKeys
from signalfree.common.messages import SCHEMA_VERSION, EventMessage, PlanMessage
from signalfree.launch.recording import (
    META_RECOVERED,
    META_SOFTWARE,
    LogReader,
    LogWriter,
    RecordedMessage,
    metadata_values,
    recover,
    scenario_metadata,
)

KEYS = RunKeys("rrec")
SCENARIO = {"name": "four-way", "n_cavs": 3, "seed": 7, "arrivals": [["v1", "N", 0.0]],
            "real_time": False}


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def plan(vid: str, k: int, status: str = "optimal") -> PlanMessage:
    return PlanMessage(vid=vid, order=1, direction="N", vtype="shev", k=k, t=0.5 * k, v=10.0,
                       fuel_g=0.1 * k, elec_J=0.0, soc=0.6,
                       pred_t=() if status == "exit" else (0.5 * k,),
                       pred_E=() if status == "exit" else (6e4,),
                       solve_ms=3.0, status=status, pid=1)


def ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def write_log(path: Path, n: int = 60, per_chunk: int = 10) -> list[RecordedMessage]:
    """A log of ``n`` messages over 3 topics, a chunk every ``per_chunk`` messages (explicit
    flushes; the fake clock never moves, so no other), log times increasing; returns what was
    written, in order."""
    written = []
    with LogWriter(path, clock=FakeClock()) as log:
        log.add_metadata("scenario", scenario_metadata(SCENARIO))
        log.add_metadata("params", {"road": '{"ds_m": 2.0}'})
        for i in range(n):
            vid = f"v{i % 3}"
            rec = RecordedMessage(KEYS.plan(vid), plan(vid, i).encode(), ns(0.5 * i),
                                  ns(0.5 * i) + 1)
            log.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
            written.append(rec)
            if i % per_chunk == per_chunk - 1:
                log.flush()
    return written


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    return tmp_path / "run.mcap"


# -- round trip ----------------------------------------------------------------------------
def test_round_trip_with_metadata(log_path: Path) -> None:
    written = write_log(log_path)
    with LogReader(log_path) as log:
        assert not log.truncated
        meta = log.metadata()
        assert meta[META_SOFTWARE]["schema_version"] == str(SCHEMA_VERSION)
        assert metadata_values(meta["scenario"]) == SCENARIO
        assert meta["params"] == {"road": '{"ds_m": 2.0}'}
        assert log.topics() == {KEYS.plan("v0"): 20, KEYS.plan("v1"): 20, KEYS.plan("v2"): 20}
        assert list(log.messages()) == written
        assert log.message_count() == 60
        assert log.read_stats()["chunks"] >= 6


def test_the_file_is_plain_mcap(log_path: Path) -> None:
    write_log(log_path, n=12)
    with open(log_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
        assert {c.schema_id for c in summary.channels.values()} == {0}
        assert {c.topic for c in summary.channels.values()} == {KEYS.plan(f"v{i}")
                                                               for i in range(3)}
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert sum(1 for _ in reader.iter_messages()) == 12
        assert {m.name for m in reader.iter_metadata()} == {META_SOFTWARE, "scenario", "params"}


def test_messages_come_in_log_time_order(log_path: Path) -> None:
    with LogWriter(log_path, clock=FakeClock()) as log:
        for i, t in enumerate([5, 1, 3, 3, 0]):
            log.write(KEYS.event(), bytes([i]), publish_time_ns=t, log_time_ns=t)
            log.flush()  # several chunks, overlapping in time
    with LogReader(log_path) as log:
        got = [(m.log_time_ns, m.payload) for m in log.messages()]
    assert got == [(0, b"\x04"), (1, b"\x01"), (3, b"\x02"), (3, b"\x03"), (5, b"\x00")]


def test_topic_filter_takes_key_expressions(log_path: Path) -> None:
    write_log(log_path, n=9)
    with LogWriter(log_path.with_suffix(".2.mcap"), clock=FakeClock()) as log:
        log.write(KEYS.plan("v1"), b"p", 1, 1)
        log.write(KEYS.event(), b"e", 2, 2)
    with LogReader(log_path) as log:
        assert {m.topic for m in log.messages(KEYS.plan("v1"))} == {KEYS.plan("v1")}
        assert len(list(log.messages([KEYS.all_plans()]))) == 9
        assert len(list(log.messages(KEYS.everything()))) == 9
        with pytest.raises(MissingTopicError, match="event"):
            list(log.messages([KEYS.event()]))
    with LogReader(log_path.with_suffix(".2.mcap")) as log:
        assert [m.payload for m in log.messages([KEYS.event()])] == [b"e"]


def test_scenario_metadata_round_trip_and_errors() -> None:
    meta = scenario_metadata(SCENARIO)
    assert all(isinstance(v, str) for v in meta.values())
    assert meta["name"] == '"four-way"'  # every value is JSON, strings too
    assert metadata_values(meta) == SCENARIO
    with pytest.raises(LogError):
        scenario_metadata({"x": object()})
    with pytest.raises(LogError):
        scenario_metadata({"x": float("nan")})
    with pytest.raises(LogError):
        metadata_values({"x": "not json"})


def test_writer_rejects_bad_input(log_path: Path) -> None:
    log = LogWriter(log_path, clock=FakeClock())
    with pytest.raises(LogError):
        log.add_metadata("scenario", {"n": 3})  # type: ignore[dict-item]
    with pytest.raises(LogError):
        log.write(KEYS.event(), b"x", publish_time_ns=-1, log_time_ns=0)
    with pytest.raises(LogError):
        log.write(KEYS.event(), b"x", publish_time_ns=0, log_time_ns=1.5)  # type: ignore
    with pytest.raises(LogError):
        log.write("", b"x", 0, 0)
    log.close()
    log.close()  # idempotent
    with pytest.raises(LogError, match="closed"):
        log.write(KEYS.event(), b"x", 0, 0)
    with pytest.raises(LogError):
        LogWriter(log_path, compression="bz2")


def test_concurrent_writers(log_path: Path) -> None:
    per_thread, threads = 200, 4

    def work(j: int) -> None:
        for i in range(per_thread):
            log.write(KEYS.plan(f"v{j}"), b"%d" % i, i, i)

    with LogWriter(log_path, chunk_size=2048) as log:
        workers = [threading.Thread(target=work, args=(j,)) for j in range(threads)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
    with LogReader(log_path) as log:
        assert log.topics() == {KEYS.plan(f"v{j}"): per_thread for j in range(threads)}
        for j in range(threads):
            assert [m.payload for m in log.messages(KEYS.plan(f"v{j}"))] == \
                [b"%d" % i for i in range(per_thread)]


# -- not a log, truncated logs, recovery ----------------------------------------------------
@pytest.mark.parametrize("content", [b"", b"\x89MCA", b"hello, world\n" * 10,
                                     b"PK\x03\x04" + bytes(100)])
def test_not_a_log(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(NotALogError):
        LogReader(path)


def test_missing_file_is_a_log_error(tmp_path: Path) -> None:
    with pytest.raises(LogError):
        LogReader(tmp_path / "nope.mcap")


def test_truncated_log_yields_the_complete_chunks(log_path: Path, tmp_path: Path) -> None:
    written = write_log(log_path, n=60, per_chunk=10)
    data = log_path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    previous = -1
    for cut in [8, 9, 40, 200] + list(range(300, len(data), 131)) + [len(data) - 1]:
        cut_path.write_bytes(data[:cut])
        with open(cut_path, "rb") as f, pytest.raises((McapError, OSError, struct.error)):
            list(make_reader(f).iter_messages())  # the normal mcap reader rejects it
        with LogReader(cut_path) as log:
            assert log.truncated
            got = list(log.messages())
            stats = log.read_stats()
        assert got == written[:len(got)]  # a prefix: nothing reordered or invented
        assert len(got) % 10 == 0 and len(got) == 10 * stats["chunks"]  # whole chunks only
        assert len(got) >= previous
        assert stats["bytes_read"] <= cut == stats["bytes_total"]
        previous = len(got)
    assert previous == 60  # cutting only the footer loses no message


def test_truncated_log_keeps_its_metadata(log_path: Path, tmp_path: Path) -> None:
    write_log(log_path)
    data = log_path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[:len(data) // 2])
    with LogReader(cut_path) as log:
        assert log.truncated
        assert metadata_values(log.metadata()["scenario"]) == SCENARIO
        assert set(log.metadata()) == {META_SOFTWARE, "scenario", "params"}
        assert sum(log.topics().values()) == log.message_count() > 0


def test_recover_writes_a_valid_file(log_path: Path, tmp_path: Path) -> None:
    written = write_log(log_path)
    data = log_path.read_bytes()
    cut_path, fixed = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    cut_path.write_bytes(data[:len(data) * 2 // 3])
    with LogReader(cut_path) as log:
        expected = list(log.messages())
    stats = recover(cut_path, fixed)
    assert stats.truncated and stats.messages == len(expected) > 0
    assert stats.metadata == 3 and stats.topics == 3 and stats.corrupt_chunks == 0
    assert stats.bytes_read < stats.bytes_total == len(data) * 2 // 3
    with open(fixed, "rb") as f:  # the normal reader accepts it
        reader = make_reader(f)
        assert sum(1 for _ in reader.iter_messages()) == len(expected)
        names = [m.name for m in reader.iter_metadata()]
    assert names == [META_SOFTWARE, "scenario", "params", META_RECOVERED]
    with LogReader(fixed) as log:
        assert not log.truncated
        assert list(log.messages()) == expected == written[:len(expected)]
        assert log.metadata()[META_RECOVERED]["truncated"] == "true"


def test_recover_in_place(log_path: Path) -> None:
    write_log(log_path, n=20)
    data = log_path.read_bytes()
    log_path.write_bytes(data[:-30])
    stats = recover(log_path, log_path)
    assert stats.messages == 20
    with LogReader(log_path) as log:
        assert not log.truncated and log.message_count() == 20
    assert [p.name for p in log_path.parent.iterdir()] == [log_path.name]  # no temp left


def test_corrupt_chunk_is_skipped_and_counted(log_path: Path, tmp_path: Path) -> None:
    written = write_log(log_path, n=30, per_chunk=10)
    with open(log_path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    second = sorted(chunks, key=lambda c: c.chunk_start_offset)[1]
    data = bytearray(log_path.read_bytes())
    data[second.chunk_start_offset + second.chunk_length - 5] ^= 0xFF  # inside its data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data[:-40]))  # and truncated, so it is read record by record
    with LogReader(bad) as log:
        got = list(log.messages())
        assert log.read_stats()["corrupt_chunks"] == 1
    assert got == written[:10] + written[20:]


# -- flushing ------------------------------------------------------------------------------
def on_disk(path: Path, tmp_path: Path) -> LogReader:
    """Read the bytes a killed writer would leave: a copy of the file as it is now."""
    copy = tmp_path / f"copy-{os.urandom(4).hex()}.mcap"
    copy.write_bytes(path.read_bytes())
    return LogReader(copy)


def test_a_chunk_reaches_disk_after_the_flush_interval(log_path: Path, tmp_path: Path) -> None:
    clock = FakeClock()
    with LogWriter(log_path, clock=clock, flush_interval_s=1.0) as log:
        log.write(KEYS.event(), b"first", 0, 0)
        clock.now = 0.5
        assert not log.flush_if_due()
        with on_disk(log_path, tmp_path) as seen:
            assert seen.truncated and seen.message_count() == 0  # still in memory
            assert META_SOFTWARE in seen.metadata()  # metadata is flushed at once
        clock.now = 1.1
        assert log.flush_if_due()
        with on_disk(log_path, tmp_path) as seen:
            assert [m.payload for m in seen.messages()] == [b"first"]
        # a write past the interval flushes by itself too
        log.write(KEYS.event(), b"second", 1, 1)
        clock.now = 2.3
        log.write(KEYS.event(), b"third", 2, 2)
        with on_disk(log_path, tmp_path) as seen:
            assert [m.payload for m in seen.messages()] == [b"first", b"second", b"third"]


def test_background_flusher_needs_no_writes(log_path: Path, tmp_path: Path) -> None:
    with LogWriter(log_path, flush_interval_s=0.2) as log:
        before = log.flushes
        log.write(KEYS.event(), b"lonely", 0, 0)
        assert log.wait_for_flush(before + 1, timeout_s=30.0)  # the event; 30 s: a safety net
        with on_disk(log_path, tmp_path) as seen:
            assert [m.payload for m in seen.messages()] == [b"lonely"]


KILLED_WRITER = """
import sys
from signalfree.launch.recording import LogWriter
log = LogWriter(sys.argv[1], flush_interval_s=60)
log.add_metadata("scenario", {"name": '"killed"'})
for i in range(50):
    log.write("sf/rk/cav/v1/plan", b"%d" % i, i, i)
log.flush()
for i in range(50, 80):
    log.write("sf/rk/cav/v1/plan", b"%d" % i, i, i)   # never flushed
print("flushed", flush=True)
sys.stdin.read()
"""


def test_a_killed_writer_leaves_a_readable_log(log_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(log_path)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        line = proc.stdout.readline().strip()  # the child prints or dies; no hang either way
        assert line == "flushed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdin.close()
        proc.stdout.close()
    with LogReader(log_path) as log:
        assert log.truncated
        assert [m.payload for m in log.messages()] == [b"%d" % i for i in range(50)]
        assert log.metadata()["scenario"] == {"name": '"killed"'}


# -- decoding ------------------------------------------------------------------------------
def test_decoded_skips_and_counts_undecodable(log_path: Path) -> None:
    event = EventMessage(event="left", vid="v1", t=3.0, source="coordinator")
    with LogWriter(log_path, clock=FakeClock()) as log:
        log.write(KEYS.plan("v1"), plan("v1", 1).encode(), 1, 1)
        log.write(KEYS.plan("v1"), b"\xc1garbage", 2, 2)
        log.write(KEYS.event(), event.encode(), 3, 3)
    with LogReader(log_path) as log:
        got = list(log.decoded())
        assert [msg for _, msg in got] == [plan("v1", 1), event]
        assert [rec.topic for rec, _ in got] == [KEYS.plan("v1"), KEYS.event()]
        assert log.undecodable == 1
        with pytest.raises(MessageError, match="garbage|msgpack"):
            list(log.decoded(strict=True))
        assert [m.KIND for _, m in log.decoded(KEYS.event())] == ["event"]


def test_decoded_newer_message_schema(log_path: Path) -> None:
    import msgpack

    data = plan("v1", 1).to_dict()
    data["schema"] = SCHEMA_VERSION + 1
    with LogWriter(log_path, clock=FakeClock()) as log:
        log.write(KEYS.plan("v1"), msgpack.packb(data), 1, 1)
    with LogReader(log_path) as log:  # one foreign message is skipped, never fatal
        assert list(log.decoded()) == []
        assert log.undecodable == 1 and log.skipped == {"foreign_schema": 1}
        with pytest.raises(SchemaVersionError):
            list(log.decoded(strict=True))


def test_decoded_newer_log_schema(log_path: Path) -> None:
    with LogWriter(log_path, clock=FakeClock(), stamp=False) as log:
        log.add_metadata(META_SOFTWARE, {"version": "9.0", "schema_version":
                                         str(SCHEMA_VERSION + 1)})
        log.write(KEYS.plan("v1"), plan("v1", 1).encode(), 1, 1)
    with LogReader(log_path) as log:
        assert log.schema_version() == SCHEMA_VERSION + 1
        with pytest.raises(SchemaVersionError, match="newer|schema"):
            next(log.decoded())
        assert len(list(log.messages())) == 1  # raw reading still works


def test_overwrite_false_keeps_an_existing_file(log_path: Path) -> None:
    log_path.write_bytes(b"precious")
    with pytest.raises(LogError, match="exists"):
        LogWriter(log_path, overwrite=False)
    assert log_path.read_bytes() == b"precious"
    with LogWriter(log_path, clock=FakeClock()) as log:  # the default replaces it
        log.write(KEYS.event(), b"x", 0, 0)
    with LogReader(log_path) as log:
        assert log.message_count() == 1


def test_compact_keeps_every_message_in_order_and_shrinks_repeats(tmp_path: Path) -> None:
    """A relay recorded chunks after the plan it copies (a history replay) compresses only
    once the log is in log-time order: compact() rewrites it so, and every reader sees the
    same messages, in the same order (ties too), and the same metadata records."""
    from signalfree.launch.recording import compact

    path = tmp_path / "arrival-order.mcap"
    plans = [(KEYS.plan(f"v{i % 7}"), plan(f"v{i % 7}", i).encode(), ns(0.01 * i))
             for i in range(400)]
    with LogWriter(path, clock=FakeClock()) as log:
        log.add_metadata("scenario", scenario_metadata(SCENARIO))
        for i, (topic, payload, t) in enumerate(plans):
            log.write(topic, payload, t, t)
            if i % 20 == 19:
                log.flush()  # a chunk a second, as the recorder's flush interval makes
        for topic, payload, t in plans:  # the same bytes again, late: a replay
            log.write(KEYS.relay("w"), payload, t, t)
        log.add_metadata("part", {"index": "0"})
    with LogReader(path) as r:
        before, meta = list(r.messages()), r.metadata_records()
    size_before, size_after = compact(path)
    with LogReader(path) as r:
        assert list(r.messages()) == before
        assert r.metadata_records() == meta
        assert not r.truncated
    assert size_after == os.path.getsize(path) < 0.8 * size_before


def test_compact_leaves_a_truncated_log_as_it_is(log_path: Path, tmp_path: Path) -> None:
    from signalfree.launch.recording import compact

    write_log(log_path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log_path.read_bytes()[: int(log_path.stat().st_size * 0.7)])
    data = cut.read_bytes()
    assert compact(cut) == (len(data), len(data))
    assert cut.read_bytes() == data
