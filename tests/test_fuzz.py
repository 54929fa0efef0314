"""Property-based fuzzing: random and mutated messages never crash a decoder or a handler.

Each test draws ``EXAMPLES`` batches of ``BATCH`` payloads (so ``EXAMPLES * BATCH`` >= 10,000
messages per decoder and handler): random bytes, valid messages of every kind with one field
mutated (another type, NaN/inf, huge, missing, a newer schema, another kind), and valid
messages with arbitrary numbers. A decoder may only raise ``MessageError``; a handler may not
raise at all, nor count an ``internal_error`` (a bug caught by its guard).
"""

from __future__ import annotations

import math
import random

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from signalfree.common.bus import InMemoryBus
from signalfree.common.errors import MessageError
from signalfree.common.keys import RunKeys
from signalfree.common.messages import (
    MESSAGE_TYPES,
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
    decode_message,
)
from signalfree.common.params import Params
from signalfree.common.vocabulary import DropReason
from signalfree.coordinator.node import Coordinator
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec

EXAMPLES, BATCH = 20, 500
KEYS = RunKeys("rfuzz")
P = Params()
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

BASES = [
    AnnounceMessage("v1", "cv", "N", 0.0, 10.0, 7).to_dict(),
    AnnounceMessage("v2", "bev", "E", 1.0, 9.0, 8).to_dict(),
    AssignMessage("v2", 2, "E", 1.0, None, "v1", None).to_dict(),
    AssignMessage("v1", 1, "N", 0.0, None, None, None).to_dict(),
    PlanMessage("v1", 1, "N", "cv", 0, 0.0, 10.0, 0.0, 0.0, None, (0.0, 0.2, 0.4),
                (6e4, 6e4, 6e4), 1.0, "optimal", 7).to_dict(),
    PlanMessage("v1", 1, "N", "cv", 80, 16.0, 10.0, 5.0, 0.0, None, (), (), 0.0, "exit",
                7).to_dict(),
    EventMessage("vanished", "v1", 3.0, "coordinator", {"k": 3}).to_dict(),
]

# msgpack packs integers in [-2**63, 2**64 - 1]; a larger one is the generator's error
msgpack_ints = st.integers(min_value=-2**63, max_value=2**64 - 1)
odd_values = st.one_of(
    st.none(), st.booleans(), msgpack_ints,
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.binary(max_size=12), st.lists(st.floats(allow_nan=True), max_size=5),
    st.lists(st.lists(msgpack_ints, max_size=3), max_size=3),
    st.dictionaries(st.text(max_size=4), msgpack_ints, max_size=3),
    st.sampled_from(["v1", "v2", "ghost", "N", "S", "cv", "exit", "vanished", "", "a/b", "*"]),
)


@st.composite
def mutated(draw) -> bytes:
    msg = dict(draw(st.sampled_from(BASES)))
    for _ in range(draw(st.integers(1, 3))):
        field = draw(st.sampled_from(sorted(msg)))
        action = draw(st.integers(0, 9))
        if action == 0:
            del msg[field]
        elif action == 1:
            msg["schema"] = draw(st.integers(-3, 5))
        elif action == 2:
            msg["kind"] = draw(st.sampled_from(sorted(MESSAGE_TYPES) + ["x", None]))
        else:
            msg[field] = draw(odd_values)
    return msgpack.packb(msg, use_bin_type=True)


@st.composite
def plausible_plan(draw) -> bytes:
    """A well-formed plan of v1 with arbitrary numbers: reaches the books and the checks."""
    n = draw(st.integers(0, 4))
    num = st.floats(allow_nan=True, allow_infinity=True, width=64)
    return PlanMessage(
        "v1", 1, "N", "cv", draw(st.integers(-2, 200)), draw(num), draw(num), draw(num),
        draw(num), None, tuple(draw(num) for _ in range(n)), tuple(draw(num) for _ in range(n)),
        draw(num), draw(st.sampled_from(["optimal", "fallback_tail", "exit"])), 7).encode()


payloads = st.one_of(st.binary(max_size=64), mutated(), plausible_plan(),
                     st.sampled_from([b"", b"\xc1", msgpack.packb({"kind": "plan",
                                                                   "schema": 2})]))

# Drawing 10,000 structured payloads one by one through Hypothesis takes about half a minute
# per test here; so Hypothesis draws a seed and each batch is expanded from it by a plain
# mutator (the same mutations, at Python speed), plus one structured test of its own.
SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 2**63, -1, 1e9]


def odd(rng):
    pick = rng.randrange(10)
    if pick == 0:
        return None
    if pick == 1:
        return rng.choice([True, False])
    if pick == 2:
        return rng.choice(SPECIAL)
    if pick == 3:
        return rng.randint(-2**63, 2**64 - 1)
    if pick == 4:
        return rng.uniform(-1e6, 1e6)
    if pick == 5:
        return rng.choice(["v1", "v2", "ghost", "N", "S", "cv", "exit", "vanished", "", "a/b"])
    if pick == 6:
        return rng.randbytes(rng.randrange(8))
    if pick == 7:
        return [rng.choice(SPECIAL) for _ in range(rng.randrange(5))]
    if pick == 8:
        return {"k": rng.choice(SPECIAL), "x": [1, 2]}
    return [[rng.choice(["v1", 3, None]), rng.randrange(-3, 90)] for _ in range(rng.randrange(3))]


def fast_payload(rng) -> bytes:
    pick = rng.randrange(4)
    if pick == 0:
        return rng.randbytes(rng.randrange(64))
    if pick == 3:
        n = rng.randrange(5)
        num = lambda: rng.choice(SPECIAL) if rng.random() < 0.3 else rng.uniform(-50, 50)
        return PlanMessage("v1", 1, "N", "cv", rng.randrange(-2, 200), num(), num(), num(),
                           num(), None, tuple(num() for _ in range(n)),
                           tuple(num() for _ in range(n)), num(),
                           rng.choice(["optimal", "fallback_tail", "exit"]), 7).encode()
    msg = dict(rng.choice(BASES))
    for _ in range(rng.randint(1, 3)):
        field = rng.choice(sorted(msg))
        action = rng.randrange(10)
        if action == 0:
            del msg[field]
        elif action == 1:
            msg["schema"] = rng.randint(-3, 5)
        elif action == 2:
            msg["kind"] = rng.choice(sorted(MESSAGE_TYPES) + ["x", None])
        else:
            msg[field] = odd(rng)
    return msgpack.packb(msg, use_bin_type=True)


def batch_of(rng) -> list[bytes]:
    return [fast_payload(rng) for _ in range(BATCH)]


seeds = st.integers(0, 2**32 - 1).map(random.Random)


@settings(max_examples=500, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(payloads)
def test_structured_payloads_raise_only_message_errors(data):
    for decode in [decode_message] + [cls.decode for cls in MESSAGE_TYPES.values()]:
        try:
            decode(data)
        except MessageError:
            pass


@FUZZ
@given(seeds)
def test_decoders_raise_only_message_errors(rng):
    for data in batch_of(rng):
        for decode in [decode_message] + [cls.decode for cls in MESSAGE_TYPES.values()]:
            try:
                decode(data)
            except MessageError:
                pass


@FUZZ
@given(seeds)
def test_the_coordinator_survives_anything(rng):
    batch = batch_of(rng)
    kinds = [rng.choice(["announce", "plan"]) for _ in batch]
    with InMemoryBus() as bus:
        coord = Coordinator(bus, KEYS, roster=None)
        coord.start()
        bus.publish(KEYS.announce("v1"), AnnounceMessage("v1", "cv", "N", 0.0, 10.0, 7).encode())
        for data, kind in zip(batch, kinds):
            key = KEYS.announce("v1") if kind == "announce" else KEYS.plan("v1")
            bus.publish(key, data)
        c = coord.counters
        assert DropReason.INTERNAL not in c.dropped
        assert c.plans + c.announces == BATCH + 1
        coord.close()


@FUZZ
@given(seeds)
def test_an_agent_survives_anything(rng):
    batch = batch_of(rng)
    on_assign = [rng.random() < 0.3 for _ in batch]
    with InMemoryBus() as bus:
        core = AgentCore(bus, KEYS, AgentSpec("v2", "bev", "E", 1.0, 9.0), P, pid=8)
        core.start()
        for i, (data, assign) in enumerate(zip(batch, on_assign)):
            if i == BATCH // 2 and core.assign is None:  # the second half with predecessors
                bus.publish(KEYS.assign("v2"), AssignMessage(
                    "v2", 2, "E", 1.0, None, "v1", None).encode())
            bus.publish(KEYS.assign("v2") if assign else KEYS.relay("v2"), data)
            core.ready()
        core.stop()


def record_fuzz(path, rng) -> dict:
    """Record a batch of fuzz through the real recorder; its counts."""
    from signalfree.launch.recorder import Recorder
    from signalfree.launch.recording import LogWriter

    batch = batch_of(rng)
    kinds = [rng.choice(["plan", "announce", "assign", "relay", "event", "agent_event",
                         "other"]) for _ in batch]
    keys_of = {"plan": KEYS.plan("v1"), "announce": KEYS.announce("v1"),
               "assign": KEYS.assign("v1"), "relay": KEYS.relay("v2"), "event": KEYS.event(),
               "agent_event": KEYS.agent_event("v1"), "other": f"{KEYS.prefix}/junk/x"}
    with InMemoryBus() as bus:
        writer = LogWriter(path)
        recorder = Recorder(bus, KEYS, writer, mode="sim")
        recorder.start()
        for data, kind in zip(batch, kinds):
            bus.publish(keys_of[kind], data)
        recorder.stop()
        writer.close()
        return recorder.counts


@FUZZ
@given(seeds)
def test_the_recorder_survives_anything(tmp_path_factory, rng):
    counts = record_fuzz(tmp_path_factory.mktemp("fuzz") / "fuzz.mcap", rng)
    assert sum(counts.values()) == BATCH  # every payload recorded, none lost


def test_a_fuzzed_log_reads(tmp_path):
    from signalfree.launch.logs import open_log

    path = tmp_path / "fuzz.mcap"
    record_fuzz(path, random.Random(0))
    with open_log(path) as run:
        assert sum(len(ms) for ms in run.plans.values()) <= BATCH
        run.dropped_counts()


def test_the_fuzzers_draw_enough():
    assert EXAMPLES * BATCH >= 10_000
