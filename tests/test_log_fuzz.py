"""Fuzzing the log readers (hypothesis): random and mutated payloads on plan, event, relay
and assign topics never break a log. ``open_log``, the assessment, ``audit``, ``info``,
``LogReader.decoded`` and ``replay --check``'s collector read every fuzzed log with no
exception (the documented ones concern the metadata, which is not fuzzed here); what they
cannot read is counted and skipped. Deterministic (``derandomize``): the same examples on
every machine."""

from __future__ import annotations

import json
import math
import random
import tempfile
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from signalfree.common.keys import RunKeys
from signalfree.launch.log_audit import audit
from signalfree.launch.log_check import _collect
from signalfree.launch.log_info import format_info, info
from signalfree.launch.logs import open_log, recorded_run_id
from signalfree.launch.recording import (
    MAX_PAYLOAD_BYTES,
    SKIP_FOREIGN,
    SKIP_OVERSIZED,
    LogReader,
    LogWriter,
    decode_payload,
)

N_LOGS = 20  # fuzzed logs
PER_LOG = 520  # fuzzed messages in each (>= 10,000 in all)
# no shrinking: a failure prints its draws at once (shrinking a log of junk takes minutes)
FUZZ = settings(max_examples=N_LOGS, deadline=None, derandomize=True, database=None,
                phases=[Phase.explicit, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class _Clock:
    def __call__(self) -> float:
        return 0.0


@pytest.fixture(scope="module")
def base(small_log):
    """The real run's metadata and messages, and samples of its plan/event/relay payloads."""
    with LogReader(small_log) as r:
        rid = recorded_run_id(r)
        meta = [(n, d) for n, d in r.metadata_records() if n != "signalfree"]
        msgs = list(r.messages())
    samples = {kind: [m.payload for m in msgs if m.topic.endswith("/" + kind)][:40]
               for kind in ("plan", "event", "relay", "assign")}
    return rid, meta, msgs, samples


# -- payloads ----------------------------------------------------------------------------------
# Hypothesis draws a seed and a pool of odd values per log; the ~200 payloads of a log are
# then made from them by a Random it seeded (a strategy draw per payload field would take
# minutes for 10,000 messages).
values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-2**63, max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
    | st.binary(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=4),
    max_leaves=8)
ODD = [None, True, False, 0, -1, 2**63, -2**63, 2**64 - 1, 1e308, -0.0, math.nan, math.inf,
       -math.inf, "", "x" * 40, "v01", "exit", b"\x00", [], {}, [math.nan] * 3, {"a": []}]
KINDS = ["plan", "event", "relay", "assign", "announce", "exit", "nope"]


class Fuzzer:
    """Mutated and random payloads, from the run's own ``samples`` and a ``pool`` of values."""

    def __init__(self, rnd: random.Random, samples: dict[str, list[bytes]], pool: list) -> None:
        self.rnd, self.samples, self.pool = rnd, samples, ODD + pool

    def value(self):
        return self.rnd.choice(self.pool)

    def mutate_fields(self, src: bytes) -> bytes:
        obj = msgpack.unpackb(src, strict_map_key=False)
        rnd = self.rnd
        for _ in range(rnd.randint(1, 3)):
            key = rnd.choice(sorted(obj))
            what = rnd.choice(["set", "set", "delete", "schema", "kind", "item"])
            if what == "set":
                obj[key] = self.value()
            elif what == "delete":
                obj.pop(key, None)
            elif what == "schema":
                obj["schema"] = rnd.choice([0, -1, 2, 3, 2**40, "1", None])
            elif what == "kind":
                obj["kind"] = rnd.choice(KINDS)
            elif isinstance(obj.get(key), list) and obj[key]:
                obj[key][rnd.randrange(len(obj[key]))] = self.value()
        return msgpack.packb(obj, use_bin_type=True)

    def mutate_bytes(self, src: bytes) -> bytes:
        rnd, b = self.rnd, bytearray(src)
        what = rnd.choice(["flip", "cut", "append", "splice"])
        if what == "flip":
            for _ in range(rnd.randint(1, 4)):
                b[rnd.randrange(len(b))] = rnd.randrange(256)
        elif what == "cut":
            b = b[:rnd.randrange(len(b) + 1)]
        elif what == "append":
            b += rnd.randbytes(rnd.randint(1, 16))
        else:
            i = rnd.randrange(len(b) + 1)
            b[i:i] = rnd.randbytes(rnd.randint(1, 16))
        return bytes(b)

    def payload(self) -> bytes:
        rnd = self.rnd
        how = rnd.choice(["fields", "fields", "fields", "bytes", "bytes", "random", "map",
                          "foreign", "deep", "oversized"])
        if how in ("fields", "bytes"):
            src = rnd.choice(self.samples[rnd.choice(sorted(self.samples))])
            return self.mutate_fields(src) if how == "fields" else self.mutate_bytes(src)
        if how == "random":
            return rnd.randbytes(rnd.randint(0, 64))
        if how == "map":
            keys = ["kind", "schema", "vid", "t", "k", "v", "event", "detail", "source"]
            return msgpack.packb({k: (rnd.choice(KINDS) if k == "kind" else self.value())
                                  for k in rnd.sample(keys, rnd.randint(0, len(keys)))},
                                 use_bin_type=True)
        if how == "foreign":  # issue 12: this one payload made a log unreadable for good
            return msgpack.packb({"kind": rnd.choice(["plan", "event", "relay"]),
                                  "schema": rnd.randint(2, 10)})
        if how == "deep":  # nested arrays, deep enough for a recursive decoder to give up
            return b"\x91" * rnd.choice([10, 1000, 100_000]) + b"\xc0"
        # rare: a payload past the readers' limit (few, to keep the logs small)
        return b"\x00" if rnd.random() < 0.97 else b"\xc4" * (MAX_PAYLOAD_BYTES + 1)


def fuzzed_messages(base, fuzzer: Fuzzer, n: int) -> list[tuple[str, bytes, int]]:
    rid, _, msgs, _ = base
    keys = RunKeys(rid)
    rnd = fuzzer.rnd
    vids = ["v01", "v02", "v03", "v04", "v05", "v06", "x9"]
    out = []
    for _ in range(n):
        vid = rnd.choice(vids)
        topic = rnd.choice([keys.plan(vid), keys.plan(vid), keys.event(), keys.relay(vid),
                            keys.assign(vid)])
        t_ns = rnd.randint(0, msgs[-1].log_time_ns + 10**9)
        out.append((topic, fuzzer.payload(), t_ns))
    return out


def _fuzzer(base, data) -> Fuzzer:
    rnd = data.draw(st.randoms(use_true_random=True))
    return Fuzzer(rnd, base[3], data.draw(st.lists(values, min_size=1, max_size=8)))


def test_decode_payload_never_raises(base) -> None:
    seen = {"n": 0}

    @FUZZ
    @given(st.data())
    def one_batch(data) -> None:
        fuzzer = _fuzzer(base, data)
        for _ in range(PER_LOG):
            msg, reason = decode_payload(fuzzer.payload())
            assert (msg is None) == (reason is not None)
            seen["n"] += 1

    one_batch()
    assert seen["n"] >= 10_000
    assert decode_payload(msgpack.packb({"kind": "plan", "schema": 2})) == (None, SKIP_FOREIGN)
    assert decode_payload(b"\x00" * (MAX_PAYLOAD_BYTES + 1)) == (None, SKIP_OVERSIZED)


def test_fuzzed_logs_are_read_and_audited(base) -> None:
    rid, meta, msgs, _ = base
    keys = RunKeys(rid)
    seen = {"fuzzed": 0, "skipped": 0, "logs": 0}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.mcap"

        @FUZZ
        @given(st.data())
        def one_log(data) -> None:
            fuzz = fuzzed_messages(base, _fuzzer(base, data), PER_LOG)
            with LogWriter(path, clock=_Clock()) as w:
                for name, d in meta:
                    w.add_metadata(name, d)
                for m in msgs:
                    w.write(m.topic, m.payload, m.publish_time_ns, m.log_time_ns)
                for topic, p, t_ns in fuzz:
                    w.write(topic, p, t_ns, t_ns)
            with open_log(path) as run:
                assessment = run.assessment()
                assert assessment.verdict is not None
                json.dumps(audit(run), allow_nan=False)  # what `audit --json` prints
                format_info(info(run))
                run.to_pandas()
                run.dropped_counts()
                n_plans = sum(map(len, run.plans.values()))
                seen["skipped"] += sum(run.skipped.values())
                assert n_plans > 0
                for vid in run.plans:  # every genuine plan survives the junk beside it
                    assert {m.k for m in run.plans[vid]} >= set(range(0, 81, 10)) or \
                        vid not in {"v01", "v02", "v03", "v04", "v05", "v06"}
            with LogReader(path) as r:
                decoded = sum(1 for _ in r.decoded())
                assert decoded + r.undecodable == r.message_count()
                _collect(r, keys, None)  # replay --check's reader of plans and inputs
            seen["fuzzed"] += len(fuzz)
            seen["logs"] += 1

        one_log()
    assert seen["fuzzed"] >= 10_000 and seen["logs"] == N_LOGS
    assert seen["skipped"] > 0


def test_the_16_byte_plan_of_issue_12_no_longer_breaks_a_log(base, tmp_path, capsys) -> None:
    """``{"kind": "plan", "schema": 2}`` on a plan key made ``info``, ``audit`` and ``audit``
    after ``recover`` fail on the log for good; now it is one skipped, counted payload."""
    from conftest import run_cli
    from signalfree.common.errors import MessageError
    from signalfree.common.messages import decode_message

    rid, meta, msgs, _ = base
    path = tmp_path / "forged.mcap"
    with LogWriter(path, clock=_Clock()) as w:
        for name, d in meta:
            w.add_metadata(name, d)
        for i, m in enumerate(msgs):
            w.write(m.topic, m.payload, m.publish_time_ns, m.log_time_ns)
            if i == 300:
                w.write(RunKeys(rid).plan("v03"), msgpack.packb({"kind": "plan", "schema": 2}),
                        m.log_time_ns, m.log_time_ns)
                w.write(RunKeys(rid).plan("v04"), b"\x91" * 100_000 + b"\xc0",
                        m.log_time_ns, m.log_time_ns)
    code, out, _ = run_cli(capsys, "info", path, "--json")
    assert code == 0 and json.loads(out)["skipped"] == {"foreign_schema": 1, "undecodable": 1}
    code, out, _ = run_cli(capsys, "audit", path, "--json")
    kinds = {f["kind"] for f in json.loads(out)["warnings"]}
    assert code == 0 and "undecodable" in kinds and json.loads(out)["counts"]
    assert run_cli(capsys, "recover", path, "-o", tmp_path / "fixed.mcap")[0] == 0
    assert run_cli(capsys, "audit", tmp_path / "fixed.mcap")[0] == 0
    with pytest.raises(MessageError, match="deeply"):
        decode_message(b"\x91" * 100_000 + b"\xc0")
