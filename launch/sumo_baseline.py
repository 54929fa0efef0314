"""The signalised baseline: SUMO on exactly the arrivals of a signalfree scenario.

Needs the optional extra ``pip install 'signalfree[sumo]'`` (the ``eclipse-sumo`` wheel, which
brings the ``sumo`` and ``netconvert`` binaries). SUMO runs as a local binary on files in a
temporary directory: no TraCI, no network.

What is built, from the run's own geometry (``params.road``):

- a four-arm intersection, one lane per direction of travel (N, S, E, W), every incoming
  edge L long (s = 0 .. L), lanes S/2 wide so that the junction (the merging zone) is S x S;
  speed limit v_max; netconvert's signal of type ``actuated`` or ``static`` (its default
  programme: 31 s green, yellow from the speed limit);
- one vehicle per CAV of the scenario, straight through: inserted at the start of its
  incoming edge at its ``arrival_s`` with its entry speed ``v0_mps``; Krauss cars with
  τ = t_δ (1 s headway), accel a_max, decel |a_min|, σ = 0 (deterministic), max speed v_max.

**Travel time** is counted as the assessment counts it: the time the vehicle's front leaves
the junction (first reaches its outgoing edge, interpolated within the 0.1 s step) minus its
``arrival_s``; a blocked insertion is waiting, so it is included. Vehicles that never leave
are counted apart. **Stops** are counted on the car's speed before it leaves the junction
(``analysis/trips.count_stops``: falling below 0.5 m/s), from the FCD output at every step.

Use::

    res = run_sumo(scenario, params, "actuated")      # SumoResult
    res.travel_s["v03"], res.exit_s["v03"], res.stops["v03"], res.mean_s
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.params import Params
from signalfree.common.scenario import Scenario
from signalfree.launch.analysis.trips import count_stops

SIGNAL_TYPES = ("actuated", "static")
STEP_S = 0.1  # [s] SUMO's step
INSTALL_HINT = "SUMO is not installed: pip install 'signalfree[sumo]'"
# direction of travel -> (incoming edge, outgoing edge)
ROUTES = {"N": ("s2c", "c2n"), "S": ("n2c", "c2s"), "E": ("w2c", "c2e"), "W": ("e2c", "c2w")}


@dataclass(frozen=True)
class SumoResult:
    signal: str
    travel_s: dict = field(default_factory=dict)  # vid -> exit − arrival [s]
    incomplete: tuple = ()  # vids that did not leave the junction
    exit_s: dict = field(default_factory=dict)  # vid -> its front reached the outgoing edge [s]
    stops: dict = field(default_factory=dict)  # vid -> stops before it left the junction

    @property
    def mean_s(self) -> float | None:
        return float(np.mean(list(self.travel_s.values()))) if self.travel_s else None


def find_binary(name: str) -> str:
    """The path of SUMO's ``name`` binary (ConfigError with the install hint if absent)."""
    path = shutil.which(name)
    if path is None:
        try:
            import sumo  # the eclipse-sumo wheel

            candidate = Path(sumo.SUMO_HOME) / "bin" / name
            path = str(candidate) if candidate.exists() else None
        except ImportError:
            path = None
    if path is None:
        raise ConfigError(INSTALL_HINT)
    return path


def available() -> bool:
    try:
        find_binary("sumo")
        find_binary("netconvert")
    except ConfigError:
        return False
    return True


def _write_network(work: Path, params: Params, signal: str) -> Path:
    road = params.road
    half = road.merging_zone_m / 2
    arm = road.control_zone_m + half  # node to centre: L of edge + half the junction
    nodes = ET.Element("nodes")
    ET.SubElement(nodes, "node", id="c", x="0", y="0", type="traffic_light")
    for nid, (x, y) in {"n": (0, arm), "s": (0, -arm), "e": (arm, 0), "w": (-arm, 0)}.items():
        ET.SubElement(nodes, "node", id=nid, x=str(x), y=str(y), type="priority")
    edges = ET.Element("edges")
    for a in "nsew":
        for eid, frm, to in ((f"{a}2c", a, "c"), (f"c2{a}", "c", a)):
            ET.SubElement(edges, "edge", id=eid, **{"from": frm, "to": to}, numLanes="1",
                          speed=str(road.v_max_mps), width=str(half))
    ET.ElementTree(nodes).write(work / "net.nod.xml")
    ET.ElementTree(edges).write(work / "net.edg.xml")
    net = work / "net.net.xml"
    _call([find_binary("netconvert"), "--node-files", str(work / "net.nod.xml"),
           "--edge-files", str(work / "net.edg.xml"), "--output-file", str(net),
           "--tls.default-type", signal, "--no-turnarounds", "true",
           "--junctions.corner-detail", "0", "--default.lanewidth", str(half),
           "--default.junctions.radius", "0", "--junctions.limit-turn-speed", "-1",
           "--no-warnings", "true"], work)
    return net


def _write_routes(work: Path, scenario: Scenario, params: Params) -> Path:
    road = params.road
    root = ET.Element("routes")
    ET.SubElement(root, "vType", id="cav", carFollowModel="Krauss",
                  tau=str(road.t_delta_s), accel=str(road.a_max_mps2),
                  decel=str(abs(road.a_min_mps2)), emergencyDecel=str(abs(road.a_min_mps2)),
                  sigma="0", maxSpeed=str(road.v_max_mps), speedFactor="1", speedDev="0")
    for d, (a, b) in ROUTES.items():
        ET.SubElement(root, "route", id=f"r{d}", edges=f"{a} {b}")
    for v in sorted(scenario.vehicles, key=lambda v: (v.arrival_s, v.vid)):
        ET.SubElement(root, "vehicle", id=v.vid, type="cav", route=f"r{v.direction}",
                      depart=f"{v.arrival_s:.3f}", departPos="0", departLane="0",
                      departSpeed=f"{min(v.v0_mps, road.v_max_mps):.3f}")
    path = work / "routes.rou.xml"
    ET.ElementTree(root).write(path)
    return path


def _call(cmd: list[str], work: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SUMO_")}
    proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True, env=env, timeout=600,
                          check=False)
    if proc.returncode != 0:
        raise SignalfreeError(f"{Path(cmd[0]).name} failed ({proc.returncode}): "
                              f"{(proc.stderr or proc.stdout).strip()[-400:]}")


def run_sumo(scenario: Scenario, params: Params, signal: str = "actuated",
             workdir: str | Path | None = None) -> SumoResult:
    """Run SUMO with ``signal`` ("actuated" | "static") on the scenario's arrivals."""
    if signal not in SIGNAL_TYPES:
        raise ConfigError(f"signal must be one of {', '.join(SIGNAL_TYPES)}, got {signal!r}")
    sumo = find_binary("sumo")
    with tempfile.TemporaryDirectory(prefix="signalfree-sumo-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        net = _write_network(work, params, signal)
        routes = _write_routes(work, scenario, params)
        fcd = work / "fcd.xml"
        _call([sumo, "--net-file", str(net), "--route-files", str(routes),
               "--step-length", str(STEP_S), "--fcd-output", str(fcd), "--seed", "0",
               "--no-step-log", "true", "--no-warnings", "true", "--time-to-teleport", "-1",
               "--max-depart-delay", "-1"], work)
        exits, speeds = _exit_times(fcd, {v.vid: ROUTES[v.direction][1]
                                          for v in scenario.vehicles})
    travel = {v.vid: exits[v.vid] - v.arrival_s for v in scenario.vehicles if v.vid in exits}
    incomplete = tuple(v.vid for v in scenario.vehicles if v.vid not in exits)
    stops = {vid: count_stops(speeds.get(vid, ())) for vid in exits}
    return SumoResult(signal, travel, incomplete, {vid: exits[vid] for vid in travel}, stops)


def _exit_times(fcd: Path, out_edge: dict[str, str]) -> tuple[dict[str, float],
                                                              dict[str, list[float]]]:
    """(vid -> time its front first reaches its outgoing edge (interpolated) [s],
    vid -> its speed at every step before that [m/s])."""
    exits: dict[str, float] = {}
    speeds: dict[str, list[float]] = {}
    for _, elem in ET.iterparse(fcd, events=("end",)):
        if elem.tag != "timestep":
            continue
        t = float(elem.get("time"))
        for veh in elem.iter("vehicle"):
            vid = veh.get("id")
            if vid in exits or vid not in out_edge:
                continue
            speed = float(veh.get("speed"))
            if veh.get("lane", "").rsplit("_", 1)[0] == out_edge[vid]:
                pos = float(veh.get("pos"))
                back = pos / speed if speed > 0 else 0.0
                exits[vid] = t - min(back, STEP_S)
            else:
                speeds.setdefault(vid, []).append(speed)
        elem.clear()
    return exits, speeds
