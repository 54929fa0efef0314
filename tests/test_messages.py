"""Every bus message: round trip, and every way a payload can be unusable."""

from __future__ import annotations

import dataclasses

import msgpack
import pytest

from signalfree.common.errors import MessageError, SchemaVersionError
from signalfree.common.messages import (
    MESSAGE_TYPES,
    PLAN_STATUSES,
    SCHEMA_VERSION,
    AnnounceMessage,
    AssignMessage,
    EventMessage,
    PlanMessage,
    ReassignMessage,
    RejoinMessage,
    decode_message,
    message_fields,
)

ANNOUNCE = AnnounceMessage(vid="v01", vtype="shev", direction="N", t=1.25, v=11.0, pid=4242)
ASSIGN = AssignMessage(vid="v03", order=3, direction="E", t=2.5, leader=None, lateral="v02",
                       opposite="v01")
PLAN = PlanMessage(vid="v03", order=3, direction="E", vtype="cv", k=7, t=3.0, v=9.5,
                   fuel_g=1.5, elec_J=0.0, soc=None, pred_t=(3.0, 3.2, 3.4),
                   pred_E=(5.4e4, 5.5e4, 5.6e4), solve_ms=12.5, status="optimal", pid=77,
                   used=(("v01", 6), ("v02", 5)), relax_gap=1e-6, slack_s=0.0)
EXIT = PlanMessage(vid="v04", order=4, direction="S", vtype="bev", k=80, t=16.0, v=10.0,
                   fuel_g=0.0, elec_J=2.1e5, soc=0.59, pred_t=(), pred_E=(), solve_ms=0.0,
                   status="exit", pid=78)
EVENT = EventMessage(event="vanished", vid="v02", t=4.5, source="coordinator",
                     detail={"k": 12, "plans": 13, "assigned": True})
REASSIGN = ReassignMessage(vid="v03", order=4, direction="E", t=4.0, leader=None,
                           lateral="v05", opposite=None, policy="mindelay")
REJOIN = RejoinMessage(vid="v03", vtype="cv", direction="E", t=2.5, v=9.0, pid=77, order=3,
                       leader=None, lateral="v02", opposite="v01",
                       inherited=(("lateral", "v00"),), part=1, parts=3, source="v02",
                       plans=(PLAN.encode(), EXIT.encode()), vanished=False)
SAMPLES = [ANNOUNCE, ASSIGN, REASSIGN, PLAN, EXIT, EVENT, REJOIN]


def test_a_rejoin_carries_its_own_plans_in_part_0_only() -> None:
    with pytest.raises(ValueError, match="part 0"):
        dataclasses.replace(REJOIN, part=0)
    with pytest.raises(ValueError, match="part 0"):
        dataclasses.replace(REJOIN, source="v03")
    with pytest.raises(ValueError, match="part 3 of 3"):
        dataclasses.replace(REJOIN, part=3)


def raw(msg) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def pack(data: dict) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: f"{m.KIND}-{m.vid}")
def test_round_trip(msg) -> None:
    data = msg.encode()
    assert type(msg).decode(data) == msg
    assert decode_message(data) == msg
    assert raw(msg)["schema"] == SCHEMA_VERSION and raw(msg)["kind"] == msg.KIND


def test_every_message_type_has_a_sample() -> None:
    assert {m.KIND for m in SAMPLES} == set(MESSAGE_TYPES)
    for cls in MESSAGE_TYPES.values():
        assert set(message_fields(cls)) == set(cls.FIELDS)


@pytest.mark.parametrize("status", PLAN_STATUSES)
def test_every_plan_status_round_trips(status: str) -> None:
    msg = dataclasses.replace(PLAN, status=status)
    assert decode_message(msg.encode()) == msg


def test_int_is_accepted_where_a_float_is_expected() -> None:
    data = raw(ANNOUNCE)
    data["t"], data["v"] = 1, 11
    msg = AnnounceMessage.decode(pack(data))
    assert msg.t == 1.0 and isinstance(msg.t, float)


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", b"not msgpack at all \xff\xfe",
                                     pack([1, 2, 3]), pack("plan"), pack(None)])
def test_malformed_bytes(payload: bytes) -> None:
    with pytest.raises(MessageError):
        decode_message(payload)


@pytest.mark.parametrize("schema", [0, -1, "1", None, [1]])
def test_wrong_schema_is_a_message_error(schema) -> None:
    data = raw(PLAN)
    data["schema"] = schema
    with pytest.raises(MessageError):
        decode_message(pack(data))


def test_missing_schema() -> None:
    data = raw(PLAN)
    del data["schema"]
    with pytest.raises(MessageError, match="schema"):
        decode_message(pack(data))


def test_newer_schema_is_a_schema_version_error() -> None:
    data = raw(PLAN)
    data["schema"] = SCHEMA_VERSION + 1
    with pytest.raises(SchemaVersionError, match="newer"):
        decode_message(pack(data))
    with pytest.raises(SchemaVersionError):
        PlanMessage.decode(pack(data))


def test_unknown_and_wrong_kind() -> None:
    data = raw(PLAN)
    data["kind"] = "telemetry"
    with pytest.raises(MessageError, match="unknown message kind"):
        decode_message(pack(data))
    with pytest.raises(MessageError, match="expected a 'announce'"):
        AnnounceMessage.decode(PLAN.encode())


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: f"{m.KIND}-{m.vid}")
def test_missing_field(msg) -> None:
    for name in msg.FIELDS:
        data = raw(msg)
        del data[name]
        with pytest.raises(MessageError, match=f"missing field.*{name}"):
            decode_message(pack(data))


@pytest.mark.parametrize("name,value", [
    ("vid", 3), ("order", 1.5), ("order", True), ("k", "7"), ("t", "3.0"), ("t", True),
    ("soc", "full"), ("pred_t", 3.0), ("pred_t", [1.0, "x", 2.0]), ("used", [["v01"]]),
    ("used", [["v01", 1.5]]), ("used", [[1, 2]]), ("status", 1), ("pid", None),
])
def test_wrong_type_in_a_plan(name: str, value) -> None:
    data = raw(PLAN)
    data[name] = value
    with pytest.raises(MessageError, match=name):
        decode_message(pack(data))


@pytest.mark.parametrize("name,value", [("leader", 1), ("order", "3")])
def test_wrong_type_in_an_assign(name: str, value) -> None:
    data = raw(ASSIGN)
    data[name] = value
    with pytest.raises(MessageError):
        decode_message(pack(data))


def test_wrong_type_in_an_event_detail() -> None:
    data = raw(EVENT)
    data["detail"] = [1, 2]
    with pytest.raises(MessageError, match="detail"):
        decode_message(pack(data))


@pytest.mark.parametrize("msg,name,value", [
    (PLAN, "status", "great"), (PLAN, "direction", "NE"), (PLAN, "vtype", "truck"),
    (PLAN, "vid", "a/b"), (PLAN, "vid", ""), (PLAN, "pred_E", [1.0]),
    (ASSIGN, "order", 0), (ANNOUNCE, "vid", "v*"),
])
def test_invalid_values_are_message_errors(msg, name: str, value) -> None:
    data = raw(msg)
    data[name] = value
    with pytest.raises(MessageError):
        decode_message(pack(data))


def test_invalid_values_raise_when_constructing() -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(PLAN, status="great")
    with pytest.raises(ValueError):
        dataclasses.replace(ASSIGN, order=0)


def test_extra_fields_are_ignored() -> None:
    data = raw(ANNOUNCE)
    data["future_field"] = 1
    assert decode_message(pack(data)) == ANNOUNCE


def test_messages_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        PLAN.k = 8  # type: ignore[misc]


def test_a_newer_schema_is_also_a_message_error() -> None:
    data = raw(PLAN)
    data["schema"] = SCHEMA_VERSION + 1
    with pytest.raises(MessageError):  # receivers that catch MessageError drop it too
        decode_message(pack(data))


@pytest.mark.parametrize("kind", [["plan"], {"a": 1}, 3, None])
def test_a_kind_that_is_no_string_is_a_message_error(kind) -> None:
    data = raw(PLAN)
    data["kind"] = kind
    with pytest.raises(MessageError, match="unknown message kind"):
        decode_message(pack(data))


def test_numpy_floats_encode_as_floats() -> None:
    np = pytest.importorskip("numpy")
    msg = dataclasses.replace(PLAN, t=np.float64(3.0), soc=np.float64(0.5))
    assert raw(msg)["t"] == 3.0 and decode_message(msg.encode()) == msg


def test_vocabulary_members_encode_as_their_strings() -> None:
    from signalfree.common.vocabulary import Direction, EventName, PlanStatus

    msg = dataclasses.replace(PLAN, status=PlanStatus.SLACK, direction=Direction.W)
    assert msg.encode() == dataclasses.replace(PLAN, status="slack", direction="W").encode()
    event = dataclasses.replace(EVENT, event=EventName.LEFT, detail={"reason": EventName.LEFT})
    assert raw(event)["event"] == "left" and raw(event)["detail"] == {"reason": "left"}


def test_a_mistyped_detail_key_is_a_message_error() -> None:
    data = raw(EVENT)
    data["detail"] = {1: "x"}
    with pytest.raises(MessageError, match="detail"):
        decode_message(pack(data))
