"""Messages on the bus: frozen dataclasses, encoded as msgpack maps with a schema version.

Every message has ``encode() -> bytes`` and ``decode(bytes)``; ``decode`` raises
:class:`~signalfree.common.errors.MessageError` for anything that is not a well-formed message
of this schema (not msgpack, wrong schema version, missing or mistyped field). Receivers drop
such a message with a logged warning and count it; nothing crashes.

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

import msgpack

from signalfree.common.errors import MessageError, SchemaVersionError

SCHEMA_VERSION = 1
DIRECTIONS = ("N", "S", "E", "W")  # direction of travel
VEHICLE_TYPES = ("shev", "cv", "bev")

# Plan statuses (docs/messages.md):
STATUS_OPTIMAL = "optimal"  # solved; every constraint holds on the conservative time model
STATUS_INACCURATE = "inaccurate"  # Clarabel stopped at reduced accuracy; plan used as is
STATUS_SLACK = "slack"  # best plan violates a time lower bound by more than slack_tol_s
STATUS_FALLBACK_TAIL = "fallback_tail"  # solve failed: the tail of the previous plan applied
STATUS_FALLBACK_BRAKE = "fallback_brake"  # no usable plan: hard braking toward v_min
STATUS_EXIT = "exit"  # the last message of a CAV, its state at L+S
PLAN_STATUSES = (STATUS_OPTIMAL, STATUS_INACCURATE, STATUS_SLACK, STATUS_FALLBACK_TAIL,
                 STATUS_FALLBACK_BRAKE, STATUS_EXIT)


def _check_type(cls_name: str, name: str, value: Any, kind: Any) -> Any:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MessageError(f"{cls_name}.{name}: expected a number, got {type(value).__name__}")
        return float(value)
    if kind == "float|None":
        return None if value is None else _check_type(cls_name, name, value, float)
    if kind == "str|None":
        if value is not None and not isinstance(value, str):
            raise MessageError(f"{cls_name}.{name}: expected a string or nil")
        return value
    if kind == "floats":
        if not isinstance(value, (list, tuple)):
            raise MessageError(f"{cls_name}.{name}: expected a list of numbers")
        return tuple(_check_type(cls_name, name, v, float) for v in value)
    if kind == "used":
        if not isinstance(value, (list, tuple)):
            raise MessageError(f"{cls_name}.{name}: expected a list of [vid, k]")
        out = []
        for item in value:
            if (not isinstance(item, (list, tuple)) or len(item) != 2
                    or not isinstance(item[0], str) or not isinstance(item[1], int)
                    or isinstance(item[1], bool)):
                raise MessageError(f"{cls_name}.{name}: expected a list of [vid, k]")
            out.append((item[0], item[1]))
        return tuple(out)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError(f"{cls_name}.{name}: expected an integer, got {type(value).__name__}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise MessageError(f"{cls_name}.{name}: expected a string, got {type(value).__name__}")
        return value
    if kind is dict:
        if not isinstance(value, dict):
            raise MessageError(f"{cls_name}.{name}: expected a map")
        return value
    raise AssertionError(kind)  # pragma: no cover - a programming error in a field table


class _Message:
    """Shared encode/decode for the message dataclasses; each declares ``KIND`` and ``FIELDS``."""

    KIND: ClassVar[str]
    FIELDS: ClassVar[dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.KIND, "schema": SCHEMA_VERSION}
        for name in self.FIELDS:
            value = getattr(self, name)
            if isinstance(value, tuple):
                value = [list(v) if isinstance(v, tuple) else v for v in value]
            out[name] = value
        return out

    def encode(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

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
        kwargs = {n: _check_type(cls.__name__, n, data[n], k) for n, k in cls.FIELDS.items()}
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise MessageError(f"{cls.__name__}: {exc}") from exc

    @classmethod
    def decode(cls, data: bytes):
        return cls.from_dict(_unpack(data))


def _unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"not a msgpack message: {exc}") from exc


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
    FIELDS: ClassVar[dict[str, Any]] = {
        "vid": str, "vtype": str, "direction": str, "t": float, "v": float, "pid": int}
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
    FIELDS: ClassVar[dict[str, Any]] = {
        "vid": str, "order": int, "direction": str, "t": float,
        "leader": "str|None", "lateral": "str|None", "opposite": "str|None"}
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
class PlanMessage(_Message):
    """Agent → everyone: the state at step ``k`` and the optimal state sequence from there."""

    KIND: ClassVar[str] = "plan"
    FIELDS: ClassVar[dict[str, Any]] = {
        "vid": str, "order": int, "direction": str, "vtype": str, "k": int, "t": float,
        "v": float, "fuel_g": float, "elec_J": float, "soc": "float|None", "pred_t": "floats",
        "pred_E": "floats", "solve_ms": float, "status": str, "pid": int, "used": "used",
        "relax_gap": float, "slack_s": float}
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
    status: str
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
    FIELDS: ClassVar[dict[str, Any]] = {
        "event": str, "vid": str, "t": float, "source": str, "detail": dict}
    event: str  # admitted | left | vanished | predecessor_vanished | dropped | entry_delayed
    #           | entry_unchecked
    vid: str
    t: float  # sim time [s] (of the last message known from vid where it vanished)
    source: str  # who reports: "coordinator" or a vid
    detail: dict = field(default_factory=dict)

    def __hash__(self) -> int:  # detail is a dict
        return hash((self.event, self.vid, self.t, self.source))


MESSAGE_TYPES: dict[str, type[_Message]] = {
    cls.KIND: cls for cls in (AnnounceMessage, AssignMessage, PlanMessage, EventMessage)}


def decode_message(data: bytes) -> _Message:
    """Decode any message, dispatching on its ``kind`` field."""
    obj = _unpack(data)
    if not isinstance(obj, dict):
        raise MessageError("not a message map")
    cls = MESSAGE_TYPES.get(obj.get("kind"))  # type: ignore[arg-type]
    if cls is None:
        raise MessageError(f"unknown message kind {obj.get('kind')!r}")
    return cls.from_dict(obj)


def message_fields(cls: type[_Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]
