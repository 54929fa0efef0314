"""Messages on the bus: frozen dataclasses, encoded as msgpack maps with a schema version.

Every message has ``encode() -> bytes`` and ``decode(bytes)``; ``decode`` raises
:class:`~signalfree.common.errors.MessageError` for anything that is not a well-formed message
of this schema (not msgpack, wrong schema version, missing or mistyped field). Receivers drop
such a message with a logged warning and count it; nothing crashes.

msgspec does the encoding and the type checks from the dataclasses' own annotations (an int is
accepted where a float is expected, a list where a tuple is); ``__post_init__`` checks values
against :mod:`~signalfree.common.vocabulary`, on construction and on decoding alike. Every field
must be present on the wire, also those with a default.

All quantities are SI: time [s], speed [m/s], kinetic energy [J], fuel [g], electric energy [J].
``docs/messages.md`` documents every topic, field and status value.

Use::

    msg = PlanMessage(vid="v03", order=3, ...)
    data = msg.encode()
    assert PlanMessage.decode(data) == msg
    any_msg = decode_message(data)          # dispatch on the "kind" field
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgspec

from signalfree.common.errors import MessageError, SchemaVersionError
from signalfree.common.vocabulary import DIRECTIONS, PLAN_STATUSES, VEHICLE_TYPES, PlanStatus

SCHEMA_VERSION = 1

STATUS_OPTIMAL = PlanStatus.OPTIMAL  # the plan statuses, by their old names
STATUS_INACCURATE = PlanStatus.INACCURATE
STATUS_SLACK = PlanStatus.SLACK
STATUS_FALLBACK_TAIL = PlanStatus.FALLBACK_TAIL
STATUS_FALLBACK_BRAKE = PlanStatus.FALLBACK_BRAKE
STATUS_EXIT = PlanStatus.EXIT


def _enc_hook(obj: Any) -> Any:
    # msgspec encodes exact builtins only; msgpack also took subclasses such as numpy.float64
    for base in (float, int, str):
        if isinstance(obj, base):
            return base(obj)
    raise TypeError(f"cannot encode a {type(obj).__name__} in a message")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_DECODER = msgspec.msgpack.Decoder()


class _Message:
    """Shared encode/decode for the message dataclasses; each declares ``KIND``."""

    KIND: ClassVar[str]
    FIELDS: ClassVar[tuple[str, ...]]  # every dataclass field: all required on the wire

    def to_dict(self) -> dict[str, Any]:
        """The map that :meth:`encode` packs (tuples as lists)."""
        return {"kind": self.KIND, "schema": SCHEMA_VERSION, **msgspec.to_builtins(self)}

    def encode(self) -> bytes:
        return _ENCODER.encode({"kind": self.KIND, "schema": SCHEMA_VERSION, **self.__dict__})

    @classmethod
    def from_dict(cls, data: Any):
        if not isinstance(data, dict):
            raise MessageError(f"{cls.__name__}: expected a map, got {type(data).__name__}")
        schema = data.get("schema")
        if schema != SCHEMA_VERSION:
            if isinstance(schema, int) and schema > SCHEMA_VERSION:
                raise SchemaVersionError(
                    f"{cls.__name__}: schema {schema} is newer than {SCHEMA_VERSION}")
            raise MessageError(f"{cls.__name__}: schema {schema!r}, expected {SCHEMA_VERSION}")
        if data.get("kind") != cls.KIND:
            raise MessageError(f"expected a {cls.KIND!r} message, got kind {data.get('kind')!r}")
        missing = [n for n in cls.FIELDS if n not in data]
        if missing:
            raise MessageError(f"{cls.__name__}: missing field(s) {', '.join(missing)}")
        try:
            return msgspec.convert(data, cls)
        except msgspec.ValidationError as exc:  # a mistyped field, or __post_init__'s ValueError
            raise MessageError(f"{cls.__name__}: {exc}") from exc

    @classmethod
    def decode(cls, data: bytes):
        return cls.from_dict(_unpack(data))


def _unpack(data: bytes) -> Any:
    try:
        return _DECODER.decode(data)
    except (msgspec.DecodeError, TypeError) as exc:
        raise MessageError(f"not a msgpack message: {exc}") from exc
    except RecursionError:  # msgspec's answer to arrays nested thousands deep
        raise MessageError("not a message: nested too deeply") from None


def _validate_common(vid: str, direction: str | None = None, vtype: str | None = None) -> None:
    if not vid or "/" in vid or "*" in vid or "$" in vid:
        raise ValueError(f"bad vehicle id {vid!r}")
    if direction is not None and direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if vtype is not None and vtype not in VEHICLE_TYPES:
        raise ValueError(f"vtype must be one of {VEHICLE_TYPES}, got {vtype!r}")


@dataclass(frozen=True)
class AnnounceMessage(_Message):
    """Agent → coordinator: a CAV reaches the control zone (is admitted) at sim time ``t``."""

    KIND: ClassVar[str] = "announce"
    vid: str
    vtype: str
    direction: str
    t: float  # admission time t_i(0) [s]
    v: float  # speed at admission [m/s]
    pid: int

    def __post_init__(self) -> None:
        _validate_common(self.vid, self.direction, self.vtype)


@dataclass(frozen=True)
class AssignMessage(_Message):
    """Coordinator → agent: the identity (i, d_i) and whose plans it will be sent."""

    KIND: ClassVar[str] = "assign"
    vid: str
    order: int  # 1 = first to cross
    direction: str
    t: float  # sim time of the admission this answers [s]
    leader: str | None  # h: the CAV directly ahead in the lane
    lateral: str | None  # q: the last perpendicular CAV before this one
    opposite: str | None  # p: the last opposite CAV before this one

    def __post_init__(self) -> None:
        _validate_common(self.vid, self.direction)
        if self.order < 1:
            raise ValueError("order starts at 1")


@dataclass(frozen=True)
class ReassignMessage(_Message):
    """Coordinator → agent: from sim time ``t`` on, the CAV's predecessors are these.

    Sent when a crossing-order policy (``coordinator/ordering.py``) puts a later CAV ahead of
    this one. The lane leader never changes (a lane keeps its order); ``order`` is the final
    crossing order, the same as in the CAV's AssignMessage. In roster mode every reassignment
    of a CAV is published before its AssignMessage, on the same key, so the agent knows its
    whole schedule before its first step (docs/coordinator.md, "Crossing-order policies").
    """

    KIND: ClassVar[str] = "reassign"
    vid: str
    order: int  # final crossing order (1 = first to cross)
    direction: str
    t: float  # sim time from which these predecessors hold [s]
    leader: str | None
    lateral: str | None
    opposite: str | None
    policy: str  # the crossing-order policy that made the change

    def __post_init__(self) -> None:
        _validate_common(self.vid, self.direction)
        if self.order < 1:
            raise ValueError("order starts at 1")


@dataclass(frozen=True)
class PlanMessage(_Message):
    """Agent → everyone: the state at step ``k`` and the optimal state sequence from there."""

    KIND: ClassVar[str] = "plan"
    vid: str
    order: int
    direction: str
    vtype: str
    k: int  # grid index: position s = k·ds
    t: float  # actual time at s [s]
    v: float  # actual speed at s [m/s]
    fuel_g: float  # cumulative fuel since admission [g]
    elec_J: float  # cumulative net battery-terminal energy since admission [J] (+ = discharge)
    soc: float | None  # battery SOC (None for CV)
    pred_t: tuple[float, ...]  # planned times at k..k+N_p [s] (empty at exit)
    pred_E: tuple[float, ...]  # planned kinetic energies at k..k+N_p [J] (empty at exit)
    solve_ms: float  # wall time of this step's optimisation [ms] (not reproducible)
    status: str  # a PlanStatus
    pid: int  # OS process that made the plan (not reproducible)
    used: tuple[tuple[str, int], ...] = field(default=())  # [vid, k] of each predecessor plan
    relax_gap: float = 0.0  # largest ζ·v̄_step − 1 over this plan (relaxation tightness)
    slack_s: float = 0.0  # largest violation of a time lower bound in this plan [s]

    def __post_init__(self) -> None:
        _validate_common(self.vid, self.direction, self.vtype)
        if self.status not in PLAN_STATUSES:
            raise ValueError(f"status must be one of {PLAN_STATUSES}, got {self.status!r}")
        if len(self.pred_t) != len(self.pred_E):
            raise ValueError("pred_t and pred_E must have the same length")


@dataclass(frozen=True)
class EventMessage(_Message):
    """Coordinator or agent → log: something happened (see docs/messages.md for ``event``)."""

    KIND: ClassVar[str] = "event"
    event: str  # an EventName
    vid: str
    t: float  # sim time [s] (of the last message known from vid where it vanished)
    source: str  # who reports: "coordinator" or a vid
    detail: dict[str, Any] = field(default_factory=dict)

    def __hash__(self) -> int:  # detail is a dict
        return hash((self.event, self.vid, self.t, self.source))


@dataclass(frozen=True)
class RejoinMessage(_Message):
    """Agent → a restarted coordinator: who this CAV is and one information set it holds.

    Sent when the coordinator's liveliness token comes back after it went (a restart), in
    ``parts`` messages numbered ``part`` = 0, 1, ...: part 0 carries the CAV's own plans
    (``source`` = ``vid``), each later part the plans of one predecessor it was relayed
    (``source``: h, q, p or one inherited from a vanished CAV), byte for byte as received, so
    the coordinator can rebuild its books and recover recently exited CAVs the exchange rule
    still names. The identity fields repeat in every part (each part stands alone).
    ``order`` is None for a CAV not yet assigned (then ``leader`` .. ``opposite`` are None).
    """

    KIND: ClassVar[str] = "rejoin"
    vid: str
    vtype: str
    direction: str
    t: float  # admission time t_i(0) [s], as announced
    v: float  # speed at admission [m/s], as announced
    pid: int
    order: int | None  # the crossing order it was assigned; None: not assigned yet
    leader: str | None
    lateral: str | None
    opposite: str | None
    inherited: tuple[tuple[str, str], ...]  # (role, vid) taken over from vanished predecessors
    part: int  # 0 .. parts-1
    parts: int
    source: str  # whose plans ``plans`` are (``vid`` itself in part 0)
    plans: tuple[bytes, ...]  # that CAV's plans in k order, as published
    vanished: bool = False  # ``source`` is known to have vanished

    def __post_init__(self) -> None:
        _validate_common(self.vid, self.direction, self.vtype)
        _validate_common(self.source)
        if self.order is not None and self.order < 1:
            raise ValueError("order starts at 1")
        if not 0 <= self.part < self.parts:
            raise ValueError(f"part {self.part} of {self.parts}")
        if (self.part == 0) != (self.source == self.vid):
            raise ValueError("part 0, and only part 0, carries the CAV's own plans")


MESSAGE_TYPES: dict[str, type[_Message]] = {
    cls.KIND: cls for cls in (AnnounceMessage, AssignMessage, ReassignMessage, PlanMessage,
                             EventMessage, RejoinMessage)}
for _cls in MESSAGE_TYPES.values():
    _cls.FIELDS = tuple(f.name for f in dataclasses.fields(_cls))


def decode_message(data: bytes) -> _Message:
    """Decode any message, dispatching on its ``kind`` field."""
    obj = _unpack(data)
    if not isinstance(obj, dict):
        raise MessageError("not a message map")
    kind = obj.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"unknown message kind {obj.get('kind')!r}")
    return cls.from_dict(obj)


class PlanStamp(msgspec.Struct, frozen=True):
    """The few fields of a plan that progress and scheduling need: who, which step, when.

    Decoded by :func:`plan_stamp` without building (or checking) the whole plan, for a
    reader that only counts and schedules (the launcher) and never uses the plan itself."""

    vid: str
    k: int
    t: float
    status: str


class MessageStamp(msgspec.Struct, frozen=True):
    """A message's kind, schema and sim time ``t`` [s], decoded by :func:`message_stamp`."""

    kind: str
    schema: int
    t: float


_PLAN_STAMP = msgspec.msgpack.Decoder(PlanStamp)
_MESSAGE_STAMP = msgspec.msgpack.Decoder(MessageStamp)


def plan_stamp(data: bytes) -> PlanStamp:
    """The :class:`PlanStamp` of an encoded plan (other fields skipped, not checked);
    MessageError if the payload has no such fields. Use :meth:`PlanMessage.decode` for a plan
    that is to be used."""
    try:
        return _PLAN_STAMP.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError) as exc:
        raise MessageError(f"not a plan: {exc}") from exc


def message_stamp(data: bytes) -> MessageStamp:
    """The kind and ``t`` of an encoded message (other fields skipped, not checked);
    MessageError if it has none. For copies of messages already checked elsewhere (the
    coordinator's relays are byte-identical to plans it accepted)."""
    try:
        return _MESSAGE_STAMP.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError) as exc:
        raise MessageError(f"not a message: {exc}") from exc


def message_fields(cls: type[_Message]) -> list[str]:
    return list(cls.FIELDS)
