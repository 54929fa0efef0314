"""The Foxglove scene of a run, and a live view of a running one on a loopback WebSocket.

The scene (shared with the view files of ``signalfree foxglove``, ``launch/log_foxglove.py``)
lives in frame ``intersection``, whose origin is the centre of the merging zone, x east and
y north, z up. A CAV travels along its lane: ``N`` +y, ``S`` −y, ``E`` +x, ``W`` −x, each lane
offset a quarter of the road width (S/4) to the right of the road's centre line; at position
s it is ``L + S/2 − s`` before the centre (:func:`lane_pose`). ``/tf`` holds the identity
transform ``world`` → ``intersection``.

Topics (the layout ``docs/foxglove/signalfree-layout.json`` uses them):

=====================  =====================  ================================================
topic                  schema                 content
=====================  =====================  ================================================
/scene/intersection    foxglove.SceneUpdate   roads, lanes, control-zone circle and entry lines
                                              at s = 0, merging-zone square [L, L+S]
/scene/vehicles        foxglove.SceneUpdate   one box and label per CAV in the control zone
/tf                    foxglove.FrameTransforms  world → intersection
/cav/<vid>/state       signalfree.CavState    (JSON) the state of each recorded step
=====================  =====================  ================================================

Live use (``signalfree run --foxglove``): :func:`serve_live` blocks until ``stop_event`` is
set, so run it in a thread::

    stop = threading.Event()
    threading.Thread(target=serve_live, args=(bus, keys),
                     kwargs={"port": 8765, "params": params, "stop_event": stop}).start()
    ...                                                   # open ws://127.0.0.1:8765
    stop.set()

The server binds 127.0.0.1 only (no host argument on purpose). Each plan message moves its CAV
to s = k·Δs; the CAVs of a distributed run advance at their own pace, so the live scene shows
each CAV's latest step, not one common instant. Live message times are wall-clock times; the
sim time is in each state's ``t_s``. The static scene is re-sent every ``refresh_s`` so a
client that connects late still sees it.

This module imports ``foxglove`` at its top: import it lazily from command modules.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import foxglove
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    Duration,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from signalfree.common.bus import Bus
from signalfree.common.errors import ConfigError, MessageError, SignalfreeError
from signalfree.common.keys import RunKeys, vid_of
from signalfree.common.messages import STATUS_EXIT, PlanMessage, decode_message
from signalfree.common.params import Params, RoadParams
from signalfree.common.vocabulary import DIRECTIONS, VEHICLE_TYPES
from signalfree.launch.log_foxglove import (
    FRAME,
    TOPIC_INTERSECTION,
    TOPIC_TF,
    TOPIC_VEHICLES,
    WORLD_FRAME,
    state_topic,
)
from signalfree.launch.log_plot import DIRECTION_COLOURS

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
CAR_LENGTH_M = 4.5
CAR_WIDTH_M = 1.8
CAR_HEIGHT_M = 1.5
_YAW = {"N": math.pi / 2, "S": -math.pi / 2, "E": 0.0, "W": math.pi}  # heading, from +x

STATE_SCHEMA: dict[str, Any] = {
    "title": "signalfree.CavState",
    "description": "One recorded step of a CAV (a PlanMessage without its plan).",
    "type": "object",
    "properties": {
        "vid": {"type": "string"},
        "vtype": {"type": "string", "enum": list(VEHICLE_TYPES)},
        "direction": {"type": "string", "enum": list(DIRECTIONS)},
        "order": {"type": "integer", "description": "crossing order, 1 = first"},
        "k": {"type": "integer", "description": "grid index"},
        "s_m": {"type": "number", "description": "travelled distance k·Δs [m]"},
        "t_s": {"type": "number", "description": "sim time [s]"},
        "v_mps": {"type": "number", "description": "speed [m/s]"},
        "soc": {"type": ["number", "null"], "description": "state of charge (null: CV)"},
        "fuel_g": {"type": "number", "description": "fuel since admission [g]"},
        "elec_J": {"type": "number", "description": "battery energy since admission [J]"},
        "status": {"type": "string"},
    },
    "required": ["vid", "vtype", "direction", "order", "k", "s_m", "t_s", "v_mps", "soc",
                 "fuel_g", "elec_J", "status"],
}


def state_record(msg: PlanMessage, road: RoadParams) -> dict[str, Any]:
    """The ``/cav/<vid>/state`` JSON message of one plan message."""
    return {"vid": msg.vid, "vtype": msg.vtype, "direction": msg.direction,
            "order": msg.order, "k": msg.k, "s_m": msg.k * road.ds_m, "t_s": msg.t,
            "v_mps": msg.v, "soc": msg.soc, "fuel_g": msg.fuel_g, "elec_J": msg.elec_J,
            "status": msg.status}


# -- geometry ------------------------------------------------------------------------------
def lane_pose(direction: str, s_m: float, road: RoadParams) -> tuple[float, float, float]:
    """(x, y, yaw) of a CAV of ``direction`` at travelled distance ``s_m`` [m, m, rad]."""
    d = road.control_zone_m + road.merging_zone_m / 2 - s_m  # before the centre
    off = road.merging_zone_m / 4  # the lane's centre, right of the road's centre line
    if direction == "N":
        return off, -d, _YAW["N"]
    if direction == "S":
        return -off, d, _YAW["S"]
    if direction == "E":
        return -d, -off, _YAW["E"]
    if direction == "W":
        return d, off, _YAW["W"]
    raise ConfigError(f"unknown direction {direction!r}")


def _rgba(hex_colour: str, alpha: float = 1.0) -> Color:
    h = hex_colour.lstrip("#")
    return Color(r=int(h[0:2], 16) / 255, g=int(h[2:4], 16) / 255, b=int(h[4:6], 16) / 255,
                 a=alpha)


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def _line(points: Iterable[tuple[float, float]], colour: Color, thickness: float,
          kind: LinePrimitiveLineType = LinePrimitiveLineType.LineStrip,
          z: float = 0.02) -> LinePrimitive:
    return LinePrimitive(type=kind, pose=_pose(0, 0), thickness=thickness,
                         scale_invariant=False, color=colour,
                         points=[Point3(x=x, y=y, z=z) for x, y in points])


def _text(x: float, y: float, text: str, colour: Color, size_px: float = 14.0,
          z: float = 0.5) -> TextPrimitive:
    return TextPrimitive(pose=_pose(x, y, z), billboard=True, font_size=size_px,
                         scale_invariant=True, color=colour, text=text)


def intersection_update(road: RoadParams, t_ns: int = 0) -> SceneUpdate:
    """The static scene: two crossing roads, lane lines, control and merging zones."""
    L, S = road.control_zone_m, road.merging_zone_m
    half = S / 2
    r_cz = L + half  # the control zone's entry (s = 0), from the centre
    reach = r_cz + 20.0  # road drawn a little past the control zone
    stamp = _stamp(t_ns)
    asphalt, white = _rgba("#4d4d4d"), _rgba("#ffffff", 0.9)
    blue, amber = _rgba("#1f5fbf"), _rgba("#ffb000")
    roads = SceneEntity(
        timestamp=stamp, frame_id=FRAME, id="roads", lifetime=Duration(sec=0, nsec=0),
        cubes=[CubePrimitive(pose=_pose(0, 0, -0.05), size=Vector3(x=S, y=2 * reach, z=0.05),
                             color=asphalt),
               CubePrimitive(pose=_pose(0, 0, -0.05), size=Vector3(x=2 * reach, y=S, z=0.05),
                             color=asphalt)],
        lines=[
            # Centre lines between opposite lanes, broken by the merging zone.
            _line([(0, -reach), (0, -half), (0, half), (0, reach),
                   (-reach, 0), (-half, 0), (half, 0), (reach, 0)], white, 0.15,
                  LinePrimitiveLineType.LineList),
            # Road edges.
            _line([(half, -reach), (half, -half), (half, half), (half, reach),
                   (-half, -reach), (-half, -half), (-half, half), (-half, reach),
                   (-reach, half), (-half, half), (half, half), (reach, half),
                   (-reach, -half), (-half, -half), (half, -half), (reach, -half)],
                  white, 0.2, LinePrimitiveLineType.LineList),
        ],
        texts=[_text(half + 3, reach - 5, "N", white, 18), _text(-reach + 5, half + 3, "W",
                                                                  white, 18),
               _text(half + 3, -reach + 5, "S", white, 18),
               _text(reach - 5, half + 3, "E", white, 18)],
        metadata=[KeyValuePair(key="L_m", value=f"{L:g}"), KeyValuePair(key="S_m",
                                                                         value=f"{S:g}")])
    n = 120
    circle = [(r_cz * math.cos(2 * math.pi * i / n), r_cz * math.sin(2 * math.pi * i / n))
              for i in range(n)]
    # Entry lines across each approach lane at s = 0 (distance L + S/2 from the centre).
    entries = []
    for direction in DIRECTIONS:
        x, y, yaw = lane_pose(direction, 0.0, road)
        dx, dy = -math.sin(yaw) * S / 4, math.cos(yaw) * S / 4  # across the lane
        entries += [(x - dx, y - dy), (x + dx, y + dy)]
    control = SceneEntity(
        timestamp=stamp, frame_id=FRAME, id="control_zone", lifetime=Duration(sec=0, nsec=0),
        lines=[_line(circle, blue, 0.5, LinePrimitiveLineType.LineLoop),
               _line(entries, blue, 0.8, LinePrimitiveLineType.LineList, z=0.03)],
        texts=[_text(r_cz * 0.7071, r_cz * 0.7071,
                     f"control zone: entry s = 0, {L:g} m before the merging zone", blue)])
    merging = SceneEntity(
        timestamp=stamp, frame_id=FRAME, id="merging_zone", lifetime=Duration(sec=0, nsec=0),
        cubes=[CubePrimitive(pose=_pose(0, 0, -0.01), size=Vector3(x=S, y=S, z=0.02),
                             color=_rgba("#ffb000", 0.35))],
        lines=[_line([(-half, -half), (half, -half), (half, half), (-half, half)], amber, 0.3,
                     LinePrimitiveLineType.LineLoop, z=0.04)],
        texts=[_text(half + 2, -half - 4, f"merging zone s in [{L:g}, {L + S:g}] m", amber)])
    return SceneUpdate(entities=[roads, control, merging])


def transforms(t_ns: int = 0) -> FrameTransforms:
    """``world`` → ``intersection``: the identity (a fixed frame for the 3D panel)."""
    return FrameTransforms(transforms=[FrameTransform(
        timestamp=_stamp(t_ns), parent_frame_id=WORLD_FRAME, child_frame_id=FRAME,
        translation=Vector3(x=0.0, y=0.0, z=0.0),
        rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))])


def vehicle_entity(vid: str, vtype: str, direction: str, order: int, s_m: float,
                   v_mps: float, road: RoadParams, t_ns: int) -> SceneEntity:
    """A CAV as a box on its lane, coloured by direction, labelled ``vid type speed``."""
    x, y, yaw = lane_pose(direction, s_m, road)
    colour = _rgba(DIRECTION_COLOURS[direction])
    return SceneEntity(
        timestamp=_stamp(t_ns), frame_id=FRAME, id=vid, lifetime=Duration(sec=0, nsec=0),
        cubes=[CubePrimitive(pose=_pose(x, y, CAR_HEIGHT_M / 2, yaw),
                             size=Vector3(x=CAR_LENGTH_M, y=CAR_WIDTH_M, z=CAR_HEIGHT_M),
                             color=colour)],
        texts=[_text(x, y, f"{vid} {vtype} {v_mps:.1f} m/s", colour, 13,
                     z=CAR_HEIGHT_M + 1.5)],
        metadata=[KeyValuePair(key="vid", value=vid), KeyValuePair(key="vtype", value=vtype),
                  KeyValuePair(key="direction", value=direction),
                  KeyValuePair(key="order", value=str(order)),
                  KeyValuePair(key="s_m", value=f"{s_m:.2f}")])


def delete_all(t_ns: int) -> SceneEntityDeletion:
    return SceneEntityDeletion(timestamp=_stamp(t_ns), type=SceneEntityDeletionType.All, id="")


def delete_one(vid: str, t_ns: int) -> SceneEntityDeletion:
    return SceneEntityDeletion(timestamp=_stamp(t_ns), type=SceneEntityDeletionType.MatchingId,
                               id=vid)


# -- live ----------------------------------------------------------------------------------
@dataclass
class LiveStats:
    """What :func:`serve_live` did (returned when it stops)."""

    port: int = 0  # the port it listened on (useful with port=0)
    plans: int = 0  # plan messages shown
    undecodable: int = 0  # payloads on a plan key that did not decode, or were not plans
    vehicles: int = 0  # distinct CAVs seen


class _LiveScene:
    """Turns plan messages into Foxglove messages on a context's channels (thread-safe)."""

    def __init__(self, context: foxglove.Context, road: RoadParams) -> None:
        self._ctx = context
        self._road = road
        self._lock = threading.Lock()
        self._states: dict[str, foxglove.Channel] = {}
        self.stats = LiveStats()
        self._intersection = SceneUpdateChannel(TOPIC_INTERSECTION, context=context)
        self._vehicles = SceneUpdateChannel(TOPIC_VEHICLES, context=context)
        self._tf = FrameTransformsChannel(TOPIC_TF, context=context)

    def static(self) -> None:
        now = time.time_ns()
        self._tf.log(transforms(now), log_time=now)
        self._intersection.log(intersection_update(self._road, now), log_time=now)

    def on_plan(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_message(payload)
        except MessageError as exc:
            with self._lock:
                self.stats.undecodable += 1
            log.warning("foxglove live: dropped a payload on %s: %s", key, exc)
            return
        if not isinstance(msg, PlanMessage):
            with self._lock:
                self.stats.undecodable += 1
            return
        if vid_of(key) != msg.vid:
            return  # a relayed copy; all_plans() should not deliver one, but be sure
        now = time.time_ns()
        with self._lock:
            channel = self._states.get(msg.vid)
            if channel is None:
                channel = foxglove.Channel(state_topic(msg.vid), schema=STATE_SCHEMA,
                                           context=self._ctx)
                self._states[msg.vid] = channel
                self.stats.vehicles += 1
            self.stats.plans += 1
            channel.log(state_record(msg, self._road), log_time=now)
            if msg.status == STATUS_EXIT:
                update = SceneUpdate(deletions=[delete_one(msg.vid, now)])
            else:
                update = SceneUpdate(entities=[vehicle_entity(
                    msg.vid, msg.vtype, msg.direction, msg.order, msg.k * self._road.ds_m,
                    msg.v, self._road, now)])
            self._vehicles.log(update, log_time=now)


def serve_live(bus: Bus, keys: RunKeys, *, port: int, params: Params,
               stop_event: threading.Event, ready: threading.Event | None = None,
               refresh_s: float = 1.0) -> LiveStats:
    """Serve the run's scene on ``ws://127.0.0.1:<port>`` until ``stop_event`` is set.

    Subscribes to ``keys.all_plans()`` on ``bus``; each plan message updates its CAV's box on
    ``/scene/vehicles`` and is logged on ``/cav/<vid>/state``. ``port=0`` picks a free port
    (``LiveStats.port`` says which). ``ready`` is set once the server listens and the
    subscription is declared. Blocks; returns the counts when stopped. Raises SignalfreeError
    if the server cannot start (port taken), ConfigError for a bad port.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"port must be an integer in 0..65535, got {port!r}")
    if not refresh_s > 0:
        raise ConfigError(f"refresh_s must be > 0, got {refresh_s!r}")
    context = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"signalfree {keys.run_id}", host=LOOPBACK,
                                       port=port, context=context)
    except RuntimeError as exc:
        raise SignalfreeError(f"cannot serve Foxglove on {LOOPBACK}:{port}: {exc}") from exc
    scene = _LiveScene(context, params.road)
    scene.stats.port = server.port
    sub = None
    try:
        sub = bus.subscribe(keys.all_plans(), scene.on_plan)
        scene.static()
        log.info("foxglove live view on ws://%s:%d", LOOPBACK, server.port)
        if ready is not None:
            ready.set()
        while not stop_event.wait(refresh_s):
            scene.static()  # for clients that connected since
    finally:
        if sub is not None:
            try:
                sub.undeclare()
            except Exception as exc:  # noqa: BLE001 - the bus may be closing under us
                log.debug("foxglove live: undeclaring the subscriber: %s", exc)
        server.stop()
    return scene.stats
