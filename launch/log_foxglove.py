"""``signalfree foxglove LOG -o VIEW.mcap``: a copy of a run the Foxglove app can decode.

A run log's messages are msgpack, which Foxglove does not decode. The view file holds the same
run in encodings it does: JSON with JSON-schema channels for plotting, and protobuf
``foxglove.SceneUpdate`` channels drawing the intersection and the moving CAVs. Message log
times are sim times (t = 0 is the scenario's start). Topics:

=====================  ============================  ========================================
topic                  encoding / schema             content
=====================  ============================  ========================================
/cav/<vid>/state       json / signalfree.CavState    each recorded step: vid, vtype,
                                                     direction, order, k, s_m, t_s, v_mps, soc,
                                                     fuel_g, elec_J, status
/summary               json / signalfree.Summary     the run at t = 0: per CAV times, energy
                                                     and cost, plus the run summary
/scene/intersection    protobuf / foxglove.SceneUpdate  roads, zones (at t = 0, kept forever)
/scene/vehicles        protobuf / foxglove.SceneUpdate  every CAV in the control zone, at
                                                     ``--rate`` Hz of sim time
/tf                    protobuf / foxglove.FrameTransforms  world → intersection
=====================  ============================  ========================================

The static scene has its own topic: on a seek, Foxglove's 3D panel reloads the latest message
of each topic, and that of ``/scene/vehicles`` replaces the whole vehicle set (it deletes all
entities, then adds the CAVs present). Poses between grid points are interpolated linearly in
time from the recorded (t, s); geometry is ``launch/foxglove_live.py``'s.

Open the view in the Foxglove app (File → Open local file) and import the layout
``docs/foxglove/signalfree-layout.json`` (Layouts → Import from file): a 3D panel on the scene
topics, a Plot of every CAV's ``v_mps`` and a Raw Messages panel on ``/summary``. ``--layout
PATH`` writes a layout for this run's own vids instead.

Use::

    signalfree foxglove run.mcap -o run.view.mcap [--rate 20] [--layout run.layout.json]
    stats = write_view(read_run("run.mcap"), "run.view.mcap")
    layout_json(["v01", "v02"])          # the layout, as a dict

Exit codes: 0 written, 2 unusable input (not MCAP, no plans, output exists without
``--overwrite``), 3 anything else. ``foxglove`` is imported inside the functions that need it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from signalfree.common.errors import ConfigError
from signalfree.common.version import __version__
from signalfree.launch.analysis.prices import OCT_2022, PricePoint, price
from signalfree.launch.jsonsafe import json_safe
from signalfree.launch.log_plot import DIRECTION_COLOURS, RunData, read_run, trip_costs_pence

DEFAULT_RATE_HZ = 20.0
MAX_RATE_HZ = 200.0  # [Hz of sim time] beyond this the file only grows
PAPER_VIDS = tuple(f"v{i:02d}" for i in range(1, 21))  # the 20 CAVs of the paper's scenario
# The topics of the view file and of the live view (launch/foxglove_live.py imports them from
# here, so that building a layout needs no foxglove).
TOPIC_INTERSECTION = "/scene/intersection"
TOPIC_VEHICLES = "/scene/vehicles"
TOPIC_TF = "/tf"
TOPIC_SUMMARY = "/summary"
FRAME = "intersection"  # origin: the centre of the merging zone
WORLD_FRAME = "world"


def state_topic(vid: str) -> str:
    return f"/cav/{vid}/state"


_VEHICLE_ROW = {
    "type": "object",
    "properties": {
        "vid": {"type": "string"}, "vtype": {"type": "string"},
        "direction": {"type": "string"}, "order": {"type": "integer"},
        "complete": {"type": "boolean"}, "t_entry_s": {"type": "number"},
        "t_exit_s": {"type": "number"},
        "travel_time_s": {"type": ["number", "null"]},
        "entry_delay_s": {"type": ["number", "null"]},
        "fuel_g": {"type": "number"}, "elec_kJ": {"type": "number"},
        "soc_start": {"type": ["number", "null"]}, "soc_end": {"type": ["number", "null"]},
        "cost_pence": {"type": "number"}, "cost_soc_corrected_pence": {"type": "number"},
    },
}
SUMMARY_SCHEMA: dict[str, Any] = {
    "title": "signalfree.Summary",
    "description": "A recorded run: where it came from, each CAV's trip, the run summary.",
    "type": "object",
    "properties": {
        "source": {"type": "string"}, "run_id": {"type": ["string", "null"]},
        "software_version": {"type": "string"}, "truncated": {"type": "boolean"},
        "note": {"type": "string"}, "L_m": {"type": "number"}, "S_m": {"type": "number"},
        "ds_m": {"type": "number"}, "price_period": {"type": "string"},
        "vehicles": {"type": "array", "items": _VEHICLE_ROW},
        "run": {"type": "object", "description": "launch/analysis/summary.summarise of the run"},
    },
}


@dataclass(frozen=True)
class ViewStats:
    path: Path
    vehicles: int
    frames: int  # /scene/vehicles messages
    states: int  # /cav/<vid>/state messages
    topics: tuple[str, ...]


def _ns(t_s: float) -> int:
    return max(0, int(round(t_s * 1e9)))


def summary_record(run: RunData, point: PricePoint) -> dict[str, Any]:
    """The ``/summary`` message: per CAV its times, energy and cost, and the run summary,
    all from the run's assessment (the verdict ``audit`` gives)."""
    from signalfree.launch.analysis.summary import summarise

    assessment = run.assessment(point)
    costs = trip_costs_pence(run, point)
    rows = []
    for trip in run.by_order():
        tt = assessment.travel.get(trip.vid)
        rows.append({
            "vid": trip.vid, "vtype": trip.vtype, "direction": trip.direction,
            "order": trip.order, "complete": trip.complete,
            "t_entry_s": float(trip.t_s[0]), "t_exit_s": float(trip.t_s[-1]),
            "travel_time_s": None if tt is None else tt.total_s,
            "entry_delay_s": None if tt is None else tt.entry_delay_s,
            "fuel_g": trip.fuel_g, "elec_kJ": trip.elec_J / 1e3,
            "soc_start": None if trip.soc is None else float(trip.soc[0]),
            "soc_end": None if trip.soc is None else float(trip.soc[-1]),
            "cost_pence": costs[trip.vid]["pence"],
            "cost_soc_corrected_pence": costs[trip.vid]["pence_soc_corrected"]})
    road = run.params.road
    return json_safe({
        "source": run.path.name, "run_id": run.run_id, "software_version": __version__,
        "truncated": run.truncated, "note": run.note(), "L_m": road.control_zone_m,
        "S_m": road.merging_zone_m, "ds_m": road.ds_m, "price_period": point.period,
        "vehicles": rows,
        "run": summarise(assessment, log_truncated=run.truncated)})


def _finite_samples(trip):
    """Which samples of a trip have a finite time and speed (a numpy bool array)."""
    import numpy as np

    return np.isfinite(trip.t_s) & np.isfinite(trip.v_mps)


def _frame_times_ns(run: RunData, rate_hz: float) -> list[int]:
    times_s = [t.t_s[_finite_samples(t)] for t in run.trips.values()]
    times_s = [t for t in times_s if t.size]
    if not times_s:
        return [0]
    start = min(float(t[0]) for t in times_s)
    end = max(float(t[-1]) for t in times_s)
    step = 1.0 / rate_hz
    n = int(math.floor((end - start) / step + 1e-9)) + 1
    times = [start + i * step for i in range(n)]
    if end - times[-1] > 1e-9:
        times.append(end)  # the last CAV's exit is drawn too
    times.append(end + step)  # and then the empty scene
    return [_ns(t) for t in times]


def write_view(run: RunData, out: str | os.PathLike[str], *, rate_hz: float = DEFAULT_RATE_HZ,
               point: PricePoint | None = None, overwrite: bool = True) -> ViewStats:
    """Write the Foxglove view file of ``run`` to ``out``."""
    import foxglove
    import numpy as np
    from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
    from foxglove.messages import SceneUpdate
    from signalfree.launch import foxglove_live as scene

    if not (isinstance(rate_hz, (int, float)) and 0 < rate_hz <= MAX_RATE_HZ):
        raise ConfigError(f"rate must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}")
    point = point or price(OCT_2022)
    out = Path(out)
    if out.exists() and not overwrite:
        raise ConfigError(f"{out} exists; pass --overwrite to replace it")
    if out.resolve() == run.path.resolve():
        raise ConfigError(f"{out} is the input log; write the view to another file")
    road = run.params.road
    context = foxglove.Context()  # a context of its own: no other channel leaks in
    events: list[tuple[int, int, Any, Any]] = []  # (log_time_ns, seq, channel, message)

    def add(t_ns: int, channel: Any, message: Any) -> None:
        events.append((t_ns, len(events), channel, message))

    try:
        writer = foxglove.open_mcap(out, allow_overwrite=True, context=context)
    except (OSError, RuntimeError) as exc:
        raise ConfigError(f"cannot write {out}: {exc}") from exc
    with writer:
        writer.write_metadata("signalfree", {
            "version": __version__, "source": run.path.name, "run_id": run.run_id or "",
            "truncated": json.dumps(run.truncated), "rate_hz": f"{rate_hz:g}",
            "log_time": "sim time [ns] from the scenario's t = 0"})
        tf = FrameTransformsChannel(TOPIC_TF, context=context)
        intersection = SceneUpdateChannel(TOPIC_INTERSECTION, context=context)
        vehicles = SceneUpdateChannel(TOPIC_VEHICLES, context=context)
        summary = foxglove.Channel(TOPIC_SUMMARY, schema=SUMMARY_SCHEMA, context=context)
        add(0, tf, scene.transforms(0))
        add(0, intersection, scene.intersection_update(road, 0))
        add(0, summary, summary_record(run, point))
        states = 0
        for vid, plans in run.plans.items():
            channel = foxglove.Channel(state_topic(vid), schema=scene.STATE_SCHEMA,
                                       context=context)
            for msg in plans:
                if not (math.isfinite(msg.t) and math.isfinite(msg.v)):
                    continue  # a non-finite sample has no place in time (the audit reports it)
                add(_ns(msg.t), channel, json_safe(scene.state_record(msg, road)))
                states += 1
        trips = [t for t in run.by_order() if _finite_samples(t).any()]
        tracks = {}
        for t in trips:
            ok = _finite_samples(t)
            tracks[t.vid] = (t.t_s[ok], t.k[ok] * road.ds_m, t.v_mps[ok])
        frames = _frame_times_ns(run, rate_hz)
        for t_ns in frames:
            tau = t_ns / 1e9
            entities = []
            for trip in trips:
                t_s, s_m, v = tracks[trip.vid]
                if not t_s[0] <= tau <= t_s[-1]:
                    continue
                entities.append(scene.vehicle_entity(
                    trip.vid, trip.vtype, trip.direction, trip.order,
                    float(np.interp(tau, t_s, s_m)), float(np.interp(tau, t_s, v)), road,
                    t_ns))
            add(t_ns, vehicles, SceneUpdate(deletions=[scene.delete_all(t_ns)],
                                            entities=entities))
        events.sort(key=lambda e: (e[0], e[1]))
        for t_ns, _, channel, message in events:
            channel.log(message, log_time=t_ns)
    topics = (TOPIC_TF, TOPIC_INTERSECTION, TOPIC_VEHICLES, TOPIC_SUMMARY,
              *(state_topic(v) for v in run.plans))
    return ViewStats(path=out, vehicles=len(run.plans), frames=len(frames), states=states,
                     topics=topics)


# -- layout --------------------------------------------------------------------------------
def layout_json(vids: Sequence[str] = PAPER_VIDS,
                directions: Mapping[str, str] | None = None) -> dict[str, Any]:
    """A Foxglove layout (the app's "Import from file" format) for these vids.

    3D panel (top-down) on the scene topics, a Plot of ``/cav/<vid>/state.v_mps`` of every
    vid (coloured by direction when ``directions`` gives it), a Raw Messages panel on
    ``/summary``.
    """
    directions = directions or {}
    three_d = "3D!signalfree"
    plot = "Plot!signalfree"
    raw = "RawMessages!signalfree"
    paths = []
    for vid in vids:
        series: dict[str, Any] = {"value": f"{state_topic(vid)}.v_mps", "enabled": True,
                                  "timestampMethod": "receiveTime", "label": vid}
        if vid in directions:
            series["color"] = DIRECTION_COLOURS[directions[vid]]
        paths.append(series)
    return {
        "configById": {
            three_d: {
                "cameraState": {"distance": 380, "perspective": False, "phi": 0.0,
                                "thetaOffset": 0.0, "target": [0, 0, 0],
                                "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                                "fovy": 45, "near": 0.5, "far": 5000},
                "followMode": "follow-none",
                "followTf": FRAME,
                "scene": {"backgroundColor": "#2b6b2b", "labelScaleFactor": 1},
                "transforms": {},
                "topics": {TOPIC_INTERSECTION: {"visible": True},
                           TOPIC_VEHICLES: {"visible": True}},
                "layers": {},
                "publish": {"type": "point", "poseTopic": "/move_base_simple/goal",
                            "pointTopic": "/clicked_point",
                            "poseEstimateTopic": "/initialpose",
                            "poseEstimateXDeviation": 0.5, "poseEstimateYDeviation": 0.5,
                            "poseEstimateThetaDeviation": 0.26179939},
                "imageMode": {},
            },
            plot: {
                "title": "speed v [m/s] of every CAV",
                "paths": paths,
                "minYValue": 0,
                "maxYValue": 16,
                "showXAxisLabels": True,
                "showYAxisLabels": True,
                "showLegend": True,
                "legendDisplay": "left",
                "showPlotValuesInLegend": True,
                "isSynced": True,
                "xAxisVal": "timestamp",
                "sidebarDimension": 150,
            },
            raw: {"topicPath": TOPIC_SUMMARY, "diffEnabled": False, "diffMethod": "custom",
                  "diffTopicPath": "", "showFullMessageForDiff": False, "expansion": "all"},
        },
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "first": three_d,
                   "second": {"direction": "column", "first": plot, "second": raw,
                              "splitPercentage": 55},
                   "splitPercentage": 60},
    }


def layout_topics(layout: Mapping[str, Any]) -> set[str]:
    """Every topic a layout of :func:`layout_json`'s shape refers to."""
    out: set[str] = set()
    for panel_id, config in layout.get("configById", {}).items():
        if panel_id.startswith("3D!"):
            out |= set(config.get("topics", {}))
        elif panel_id.startswith("Plot!"):
            out |= {p["value"].split(".", 1)[0] for p in config.get("paths", [])}
        elif panel_id.startswith("RawMessages!"):
            out.add(config.get("topicPath", "").split(".", 1)[0])
    out.discard("")
    return out


def write_layout(path: str | os.PathLike[str], vids: Iterable[str] = PAPER_VIDS,
                 directions: Mapping[str, str] | None = None) -> Path:
    path = Path(path)
    text = json.dumps(layout_json(list(vids), directions), indent=2) + "\n"
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc}") from exc
    return path


# -- command -------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP run log (a truncated one too)")
    parser.add_argument("-o", "--out", metavar="VIEW.mcap", required=True,
                        help="the view file to write")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"scene frames per second of sim time (default: "
                             f"{DEFAULT_RATE_HZ:g})")
    parser.add_argument("--price", default=OCT_2022, metavar="PERIOD",
                        help=f"price period of the costs in /summary (default: {OCT_2022})")
    parser.add_argument("--layout", metavar="PATH",
                        help="also write a Foxglove layout for this run's vids to PATH")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the view file if it exists")


def command(args: argparse.Namespace) -> int:
    point = price(args.price)
    run = read_run(args.log)
    note = run.note()
    if note:
        print(f"signalfree foxglove: {note}", file=sys.stderr)
    stats = write_view(run, args.out, rate_hz=args.rate, point=point,
                       overwrite=args.overwrite)
    print(f"{stats.path}: {stats.vehicles} CAVs, {stats.states} states, "
          f"{stats.frames} scene frames at {args.rate:g} Hz")
    if args.layout:
        path = write_layout(args.layout, list(run.plans),
                            {v: t.direction for v, t in run.trips.items()})
        print(f"{path}: layout")
    return 0
