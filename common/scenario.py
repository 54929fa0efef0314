"""Traffic scenarios of the paper's §4: who arrives when, where, how fast, in which vehicle.

A :class:`Scenario` is a tuple of :class:`VehicleSpec` sorted by admission time, plus how it
was made. Make one by sampling (:func:`generate`, :func:`paper_default`), from a list of
vehicles (:func:`from_vehicles`), or from a TOML file (:func:`read_toml` reads it into a
:class:`ScenarioFile`, whose ``build(road, body)`` samples or admits its traffic once the caller
has decided the parameters; :func:`load_toml` does both with the file's own); write one back with
:func:`dump_toml`; store it as JSON-able metadata with ``to_dict`` / ``from_dict``.
``docs/scenarios.md`` describes the sampling, the entry rule and the file format.

Use::

    from signalfree.common.scenario import generate, load_toml, paper_default
    sc = paper_default()                          # 20 CAVs, 700 veh/h/lane, seed 1, mixed
    sc = generate(40, 900, seed=3, fleet="shev", road=p.road, body=p.body)
    for v in sc.vehicles:                         # admission order: v01, v02, ...
        v.vid, v.vtype, v.direction, v.admit_s, v.v0_mps
    sc.delayed()                                  # [(vid, delay_s), ...] for delayed entries
    f = read_toml("examples/scenario.toml")       # checked, not sampled: f.traffic, f.params
    sc = f.build(p.road, p.body)                  # with the final parameters
    sc = load_toml("examples/scenario.toml")      # road/body from the file's [params] alone

The entry rule ("delay", the default) admits each CAV, in arrival order, at the earliest time
≥ its arrival at which Assumption 2 (distinct entry times, ≥ 1 ms apart) and Assumption 3 (the
rear-end constraint, eq. 5/8 with the MPC's conservative f*, inactive at s = 0 with a margin)
hold; "strict" admits every CAV at its arrival and rejects traffic that breaks them.
"""

from __future__ import annotations

import bisect
import copy
import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import tomli_w

from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.fits import VelocityFit, velocity_upper_fit
from signalfree.common.keys import check_id
from signalfree.common.params import BodyParams, Params, RoadParams
from signalfree.common.vocabulary import DIRECTIONS, VEHICLE_TYPES

SCHEMA_VERSION = 1  # of Scenario.to_dict
FLEETS = ("mixed", "cv", "shev", "bev")
ENTRY_RULE_PLAN = "plan"  # admit at arrival; the agent holds by its leader's plan (entry_hold_plan)
ENTRY_RULES = ("delay", "strict", ENTRY_RULE_PLAN)
DEFAULT_ENTRY_MARGIN_S = 0.5  # [s] margin added to β(0) between a CAV and its lane leader
# the most CAVs one scenario may hold: ~35 h of arrivals at 700 veh/h on each of 4 lanes
MAX_VEHICLES = 100_000
ENTRY_SEPARATION_S = 1e-3  # [s] Assumption 2: least difference between two admission times
_TIME_EPS_S = 1e-9  # [s] float slack in the entry checks (the rule itself lands exactly)

_TOP_KEYS = ("seed", "rate_veh_h_lane", "fleet", "n_vehicles", "entry_rule", "entry_margin_s",
             "vehicle", "params", "network", "fault")
_VEHICLE_KEYS = ("arrival_s", "v0_mps", "direction", "vtype", "vid")
_DICT_KEYS = ("schema", "seed", "rate_veh_h_lane", "fleet", "entry_rule", "entry_margin_s",
              "source", "param_overrides", "vehicles")
_SPEC_KEYS = ("vid", "vtype", "direction", "arrival_s", "v0_mps", "admit_s")


# ----------------------------------------------------------------------------- value checks

def _number(where: str, value: Any, *, minimum: float | None = None,
            strict_min: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    if minimum is not None and (value <= minimum if strict_min else value < minimum):
        raise ConfigError(f"{where} must be {'>' if strict_min else '>='} {minimum}, got {value!r}")
    return float(value)


def _integer(where: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{where} must be an integer >= {minimum}, got {value!r}")
    return value


def _choice(where: str, value: Any, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ConfigError(f"{where} must be one of {', '.join(choices)}; got {value!r}")
    return value


# ----------------------------------------------------------------------------- data types

@dataclass(frozen=True)
class VehicleSpec:
    """One CAV of a scenario: its identity and its state when it enters the control zone."""

    vid: str  # "v01", ... numbered in admission order (or as given in an explicit list)
    vtype: str  # "shev" | "cv" | "bev"
    direction: str  # "N" | "S" | "E" | "W": direction of travel
    arrival_s: float  # time it reaches s = 0 [s]
    v0_mps: float  # speed at s = 0 [m/s] (kept through any delay)
    admit_s: float  # admission time t_i(0) after any insertion delay [s], >= arrival_s

    def __post_init__(self) -> None:
        check_id("vehicle id", self.vid)
        _choice(f"vehicle {self.vid}: vtype", self.vtype, VEHICLE_TYPES)
        _choice(f"vehicle {self.vid}: direction", self.direction, DIRECTIONS)
        for name in ("arrival_s", "v0_mps", "admit_s"):
            object.__setattr__(self, name, _number(f"vehicle {self.vid}: {name}",
                                                   getattr(self, name)))
        if self.arrival_s < 0:
            raise ConfigError(f"vehicle {self.vid}: arrival_s must be >= 0, got {self.arrival_s}")
        if self.v0_mps <= 0:
            raise ConfigError(f"vehicle {self.vid}: v0_mps must be positive, got {self.v0_mps}")
        if self.admit_s < self.arrival_s:
            raise ConfigError(
                f"vehicle {self.vid}: admit_s ({self.admit_s}) before arrival_s ({self.arrival_s})")

    @property
    def delay_s(self) -> float:
        """Insertion delay admit_s − arrival_s [s]."""
        return self.admit_s - self.arrival_s

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in _SPEC_KEYS}


@dataclass(frozen=True)
class Scenario:
    """A whole run's traffic. ``vehicles`` is sorted by admission time (= crossing order)."""

    seed: int | None  # sampling seed (None: an explicit list given without one)
    rate_veh_h_lane: float | None  # Poisson rate per lane [veh/h] (None: explicit, not given)
    fleet: str  # "mixed" | "cv" | "shev" | "bev"
    vehicles: tuple[VehicleSpec, ...]
    entry_rule: str = "delay"  # "delay" | "strict" | "plan" (see module docstring)
    entry_margin_s: float = DEFAULT_ENTRY_MARGIN_S  # margin over β(0) used by the rule [s]
    source: str = "generated"  # "generated" (sampled) | "explicit" (a given vehicle list)
    # [params] table of a scenario file, untouched: the caller builds Params.from_dict(...)
    param_overrides: dict[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "vehicles", tuple(self.vehicles))
        if self.seed is not None:
            _integer("scenario seed", self.seed, 0)
        if self.rate_veh_h_lane is not None:
            object.__setattr__(self, "rate_veh_h_lane", _number(
                "scenario rate_veh_h_lane", self.rate_veh_h_lane, minimum=0, strict_min=True))
        _choice("scenario fleet", self.fleet, FLEETS)
        _choice("scenario entry_rule", self.entry_rule, ENTRY_RULES)
        _choice("scenario source", self.source, ("generated", "explicit"))
        object.__setattr__(self, "entry_margin_s", _number(
            "scenario entry_margin_s", self.entry_margin_s, minimum=0))
        if not isinstance(self.param_overrides, dict):
            raise ConfigError("scenario param_overrides must be a mapping")
        if not self.vehicles:
            raise ConfigError("a scenario needs at least one vehicle")
        seen: set[str] = set()
        for i, v in enumerate(self.vehicles):
            if not isinstance(v, VehicleSpec):
                raise ConfigError(f"scenario vehicle #{i + 1} is not a VehicleSpec")
            if v.vid in seen:
                raise ConfigError(f"duplicate vehicle id {v.vid!r}")
            seen.add(v.vid)
            if self.fleet != "mixed" and v.vtype != self.fleet:
                raise ConfigError(f"vehicle {v.vid} is a {v.vtype} in a {self.fleet!r} fleet")
            if i and v.admit_s < self.vehicles[i - 1].admit_s:
                raise ConfigError("scenario vehicles must be sorted by admit_s")

    def __len__(self) -> int:
        return len(self.vehicles)

    def vehicle(self, vid: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.vid == vid:
                return v
        raise KeyError(vid)

    def roster(self) -> list[tuple[str, float]]:
        """(vid, admit_s) of every CAV in admission order (the coordinator's expected roster)."""
        return [(v.vid, v.admit_s) for v in self.vehicles]

    def delayed(self, min_delay_s: float = 0.0) -> list[tuple[str, float]]:
        """(vid, delay_s) of every vehicle admitted later than it arrived, in admission order."""
        return [(v.vid, v.delay_s) for v in self.vehicles if v.delay_s > min_delay_s]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (recorded as run metadata); :meth:`from_dict` inverts it."""
        return {
            "schema": SCHEMA_VERSION, "seed": self.seed, "rate_veh_h_lane": self.rate_veh_h_lane,
            "fleet": self.fleet, "entry_rule": self.entry_rule,
            "entry_margin_s": self.entry_margin_s, "source": self.source,
            "param_overrides": copy.deepcopy(self.param_overrides),
            "vehicles": [v.to_dict() for v in self.vehicles],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Scenario":
        if not isinstance(data, Mapping):
            raise ConfigError(f"scenario must be a mapping, got {type(data).__name__}")
        _reject_unknown("scenario", data, _DICT_KEYS)
        if data.get("schema") != SCHEMA_VERSION:
            raise ConfigError(f"scenario schema {data.get('schema')!r}, expected {SCHEMA_VERSION}")
        missing = [k for k in _DICT_KEYS if k not in data]
        if missing:
            raise ConfigError(f"scenario: missing key(s) {', '.join(missing)}")
        vehicles = []
        for i, item in enumerate(data["vehicles"]):
            if not isinstance(item, Mapping):
                raise ConfigError(f"scenario vehicle #{i + 1} must be a mapping")
            _reject_unknown(f"scenario vehicle #{i + 1}", item, _SPEC_KEYS)
            absent = [k for k in _SPEC_KEYS if k not in item]
            if absent:
                raise ConfigError(f"scenario vehicle #{i + 1}: missing key(s) {', '.join(absent)}")
            vehicles.append(VehicleSpec(**{k: item[k] for k in _SPEC_KEYS}))
        return cls(seed=data["seed"], rate_veh_h_lane=data["rate_veh_h_lane"],
                   fleet=data["fleet"], vehicles=tuple(vehicles), entry_rule=data["entry_rule"],
                   entry_margin_s=data["entry_margin_s"], source=data["source"],
                   param_overrides=copy.deepcopy(dict(data["param_overrides"])))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _reject_unknown(where: str, data: Mapping[str, Any], known: Sequence[str]) -> None:
    unknown = [str(k) for k in data if k not in known]
    if unknown:
        raise UnknownKeyError(where, unknown, list(known))


# ----------------------------------------------------------------------------- the entry rule

@dataclass(frozen=True)
class EntryConflict:
    """A pair of CAVs whose admission breaks Assumption 2 or 3 (see :func:`entry_conflicts`)."""

    kind: str  # "assumption2" (too close in time) | "assumption3" (rear-end active at s = 0)
    vid: str  # the later CAV
    other_vid: str  # the earlier CAV (for assumption3: its lane leader)
    required_s: float  # least admission time difference the rule asks for [s]
    actual_s: float  # admission time difference it has [s]

    @property
    def message(self) -> str:
        what = ("Assumption 2: admitted too close in time to" if self.kind == "assumption2"
                else "Assumption 3: admitted too close behind its lane leader")
        return (f"{self.vid}: {what} {self.other_vid} "
                f"({self.actual_s:.3f} s apart, needs >= {self.required_s:.3f} s)")


def entry_gap_s(v_follower_mps: float, v_leader_mps: float, road: RoadParams, mass_kg: float,
                margin_s: float = DEFAULT_ENTRY_MARGIN_S, fit: VelocityFit | None = None) -> float:
    """Least t_i(0) − t_h(0): β(0) of eq. 8, with the MPC's f*(E_i(0)), plus ``margin_s``.

    The one Assumption 3 formula: :func:`_admit` schedules with it on the leader's scheduled
    entry, and the agent's entry rule (``vehicle_agent/neighbours.entry_hold``) re-applies it
    on the leader's actual entry, which is what guarantees it (``docs/scenarios.md``).
    """
    if fit is None:
        fit = velocity_upper_fit(mass_kg, road.v_min_mps, road.v_max_mps)
    e_i = 0.5 * mass_kg * v_follower_mps**2
    beta = max((float(fit(e_i)) - v_leader_mps) / abs(road.a_min_mps2), road.t_delta_s)
    return beta + margin_s


def entry_lane_margin_s(scenario: Scenario, params: Params) -> float:
    """The margin over t_δ that the scenario's entry rule keeps between lane neighbours at
    s = 0 [s]: the crossing-order policies' zone model schedules a lane with it
    (``coordinator/ordering.py``). The paper's rule ("delay", "strict") keeps
    ``entry_margin_s`` over β(0); the plan rule keeps the MPC's estimate margin μ over β
    (``vehicle_agent/neighbours.entry_hold_plan``)."""
    if scenario.entry_rule == ENTRY_RULE_PLAN:
        return float(params.solver.estimate_margin_s)
    return float(scenario.entry_margin_s)


def entry_conflicts(vehicles: Sequence[VehicleSpec], road: RoadParams, body: BodyParams,
                    margin_s: float = DEFAULT_ENTRY_MARGIN_S) -> list[EntryConflict]:
    """Every breach of Assumptions 2 and 3 by the admission times of ``vehicles``.

    Assumption 2: admission times at least ``ENTRY_SEPARATION_S`` apart (checked for every
    pair). Assumption 3: t_i(0) − t_h(0) ≥ β(0) + margin for each CAV i and its lane leader h,
    the previous CAV admitted in its lane, with β(0) from both admission speeds.
    """
    fit = velocity_upper_fit(body.mass_kg, road.v_min_mps, road.v_max_mps)
    order = sorted(vehicles, key=lambda v: v.admit_s)
    out: list[EntryConflict] = []
    for i, v in enumerate(order):
        j = i - 1  # sorted: only the nearest earlier admissions can be too close
        while j >= 0 and v.admit_s - order[j].admit_s < ENTRY_SEPARATION_S - _TIME_EPS_S:
            out.append(EntryConflict("assumption2", v.vid, order[j].vid, ENTRY_SEPARATION_S,
                                     v.admit_s - order[j].admit_s))
            j -= 1
    last: dict[str, VehicleSpec] = {}
    for v in order:
        h = last.get(v.direction)
        if h is not None:
            need = entry_gap_s(v.v0_mps, h.v0_mps, road, body.mass_kg, margin_s, fit)
            if v.admit_s - h.admit_s < need - _TIME_EPS_S:
                out.append(EntryConflict("assumption3", v.vid, h.vid, need, v.admit_s - h.admit_s))
        last[v.direction] = v
    return out


@dataclass(frozen=True)
class _Arrival:
    arrival_s: float
    v0_mps: float
    direction: str
    vtype: str
    vid: str | None  # given name, or None to number by admission order


def _vid_format(n: int) -> str:
    return f"v{{:0{max(2, len(str(n)))}d}}"


def _admit(arrivals: Sequence[_Arrival], road: RoadParams, body: BodyParams, rule: str,
           margin_s: float) -> tuple[VehicleSpec, ...]:
    """Apply the entry rule; return the specs in admission order with vids assigned."""
    fit = velocity_upper_fit(body.mass_kg, road.v_min_mps, road.v_max_mps)
    # Stable: equal arrival times keep the given order (and are then split by Assumption 2).
    order = sorted(range(len(arrivals)), key=lambda j: arrivals[j].arrival_s)
    admitted: list[tuple[float, int]] = []  # (admit_s, index into arrivals)
    if rule == "strict":
        admitted = [(arrivals[j].arrival_s, j) for j in order]
    else:
        times: list[float] = []  # admission times so far, sorted (Assumption 2)
        lane_last: dict[str, tuple[float, float]] = {}  # direction -> (admit_s, v0) of leader
        for j in order:
            a = arrivals[j]
            t = a.arrival_s
            leader = lane_last.get(a.direction)
            if leader is not None and rule == "delay":
                t = max(t, leader[0] + entry_gap_s(a.v0_mps, leader[1], road, body.mass_kg,
                                                   margin_s, fit))
            # Assumption 2: push past every earlier admission closer than the separation.
            # Pushing later only meets later admissions, so the loop ends.
            while True:
                lo = bisect.bisect_right(times, t - ENTRY_SEPARATION_S + _TIME_EPS_S)
                hi = bisect.bisect_left(times, t + ENTRY_SEPARATION_S - _TIME_EPS_S)
                if lo >= hi:
                    break
                t = times[hi - 1] + ENTRY_SEPARATION_S
            bisect.insort(times, t)
            lane_last[a.direction] = (t, a.v0_mps)
            admitted.append((t, j))
    admitted.sort()
    named = [arrivals[j].vid is not None for _, j in admitted]
    if any(named) and not all(named):
        raise ConfigError("give a vid to every vehicle of an explicit list, or to none")
    fmt = _vid_format(len(admitted))
    specs = tuple(
        VehicleSpec(vid=arrivals[j].vid or fmt.format(n), vtype=arrivals[j].vtype,
                    direction=arrivals[j].direction, arrival_s=arrivals[j].arrival_s,
                    v0_mps=arrivals[j].v0_mps, admit_s=t)
        for n, (t, j) in enumerate(admitted, start=1))
    if rule == "strict":
        conflicts = entry_conflicts(specs, road, body, margin_s)
        if conflicts:
            raise ConfigError(
                "entry_rule 'strict': the traffic breaks the entry assumptions "
                "(use entry_rule = 'delay' to delay these entries): "
                + "; ".join(c.message for c in conflicts))
    return specs


def with_entry_rule(scenario: Scenario, entry_rule: str, road: RoadParams | None = None,
                    body: BodyParams | None = None) -> Scenario:
    """The same arrivals (vids, types, directions, arrival times, speeds) admitted again under
    ``entry_rule``, with the scenario's margin: to compare entry rules on the same traffic."""
    _choice("entry_rule", entry_rule, ENTRY_RULES)
    if entry_rule == scenario.entry_rule:
        return scenario
    arrivals = [_Arrival(v.arrival_s, v.v0_mps, v.direction, v.vtype, v.vid)
                for v in scenario.vehicles]
    specs = _admit(arrivals, road or RoadParams(), body or BodyParams(), entry_rule,
                   scenario.entry_margin_s)
    return dataclasses.replace(scenario, vehicles=specs, entry_rule=entry_rule)


# ----------------------------------------------------------------------------- construction

def arrivals_within(duration_s: float, rate_veh_h_lane: float, seed: int = 1) -> int:
    """How many arrivals :func:`generate` samples before sim time ``duration_s`` [s].

    The arrival gaps are the same stream :func:`generate` draws (the first n gaps of a longer
    draw are those of a shorter one), so ``generate(arrivals_within(D, R, s), R, seed=s)`` is
    every arrival in [0, D): always at least the first, which is at t = 0.
    """
    duration = _number("duration_s", duration_s, minimum=0, strict_min=True)
    rate = _number("rate_veh_h_lane", rate_veh_h_lane, minimum=0, strict_min=True)
    seed = _integer("seed", seed, 0)
    mean_gap_s = 3600.0 / (4.0 * rate)
    size = max(16, int(1.5 * duration / mean_gap_s) + 16)
    while True:
        if size > 2 * MAX_VEHICLES:  # more than generate takes: say so without drawing them
            return size
        s_gap = np.random.SeedSequence(seed).spawn(4)[0]
        gaps = np.random.default_rng(s_gap).exponential(mean_gap_s, size=size)
        arrival = np.concatenate(([0.0], np.cumsum(gaps[1:])))
        if arrival[-1] >= duration:  # the draw reaches past the duration: count inside it
            return int(np.searchsorted(arrival, duration, side="left"))
        size *= 2


def generate(n_vehicles: int = 20, rate_veh_h_lane: float = 700.0, seed: int = 1,
             fleet: str = "mixed", road: RoadParams | None = None,
             body: BodyParams | None = None, entry_rule: str = "delay",
             entry_margin_s: float = DEFAULT_ENTRY_MARGIN_S, *,
             duration_s: float | None = None) -> Scenario:
    """Sample a scenario as the paper's §4 describes.

    ``duration_s`` (instead of ``n_vehicles``, which is then ignored): every arrival in
    [0, duration_s) of sim time, :func:`arrivals_within`: hours of traffic for a continuous
    run. Its first n arrivals are those of ``generate(n, ...)``.

    Arrivals are Poisson at ``rate_veh_h_lane`` on each of the four lanes — one process of
    rate 4R with a uniformly random direction per arrival — observed from the first arrival,
    which is at t = 0. v0 is uniform in [v_min, v_max]; the type is uniform among the three
    for "mixed", else the fleet's type. Arrival gaps, directions, speeds and types come from
    four independent streams spawned from ``seed``, and a type is drawn for every vehicle in
    every fleet mode, so one seed gives the same traffic for every fleet, and the first n
    arrivals of a longer scenario are those of the shorter one. Then the entry rule applies.
    """
    road = road or RoadParams()
    body = body or BodyParams()
    rate = _number("rate_veh_h_lane", rate_veh_h_lane, minimum=0, strict_min=True)
    seed = _integer("seed", seed, 0)
    n = (_integer("n_vehicles", n_vehicles, 1) if duration_s is None
         else arrivals_within(duration_s, rate, seed))
    if n > MAX_VEHICLES and duration_s is None:
        raise ConfigError(f"n_vehicles must be at most {MAX_VEHICLES}, got {n}")
    if n > MAX_VEHICLES:
        raise ConfigError(f"duration_s = {duration_s:g} s gives {n} arrivals or more, over the "
                          f"{MAX_VEHICLES} vehicles a run takes")
    _choice("fleet", fleet, FLEETS)
    _choice("entry_rule", entry_rule, ENTRY_RULES)
    margin = _number("entry_margin_s", entry_margin_s, minimum=0)

    s_gap, s_dir, s_v0, s_type = np.random.SeedSequence(seed).spawn(4)
    gaps = np.random.default_rng(s_gap).exponential(3600.0 / (4.0 * rate), size=n)
    arrival = np.concatenate(([0.0], np.cumsum(gaps[1:])))
    dirs = np.random.default_rng(s_dir).integers(0, len(DIRECTIONS), size=n)
    v0 = np.random.default_rng(s_v0).uniform(road.v_min_mps, road.v_max_mps, size=n)
    types = np.random.default_rng(s_type).integers(0, len(VEHICLE_TYPES), size=n)
    arrivals = [
        _Arrival(arrival_s=float(arrival[i]), v0_mps=float(v0[i]),
                 direction=DIRECTIONS[int(dirs[i])],
                 vtype=VEHICLE_TYPES[int(types[i])] if fleet == "mixed" else fleet,
                 vid=None)
        for i in range(n)]
    specs = _admit(arrivals, road, body, entry_rule, margin)
    return Scenario(seed=seed, rate_veh_h_lane=rate, fleet=fleet, vehicles=specs,
                    entry_rule=entry_rule, entry_margin_s=margin, source="generated")


def paper_default(road: RoadParams | None = None, body: BodyParams | None = None) -> Scenario:
    """The paper's §4 scenario: 20 CAVs, 700 veh/h per lane, seed 1, mixed fleet, delay rule."""
    return generate(20, 700.0, seed=1, fleet="mixed", road=road, body=body)


def from_vehicles(vehicles: Sequence[Mapping[str, Any]], road: RoadParams | None = None,
                  body: BodyParams | None = None, *, fleet: str | None = None,
                  entry_rule: str = "delay", entry_margin_s: float = DEFAULT_ENTRY_MARGIN_S,
                  seed: int | None = None, rate_veh_h_lane: float | None = None,
                  param_overrides: Mapping[str, Any] | None = None,
                  where: str = "vehicle list") -> Scenario:
    """A scenario from given traffic: mappings with ``arrival_s``, ``v0_mps``, ``direction``,
    ``vtype`` (optional when ``fleet`` is a single type) and optional ``vid``.

    v0 must lie in [v_min, v_max]; the entry rule applies as for sampled traffic. ``fleet``
    defaults to the one type of the list, or "mixed".
    """
    road = road or RoadParams()
    body = body or BodyParams()
    _choice(f"{where}: entry_rule", entry_rule, ENTRY_RULES)
    if fleet is not None:
        _choice(f"{where}: fleet", fleet, FLEETS)
    margin = _number(f"{where}: entry_margin_s", entry_margin_s, minimum=0)
    if not isinstance(vehicles, Sequence) or isinstance(vehicles, (str, bytes)) or not vehicles:
        raise ConfigError(f"{where}: need a non-empty list of vehicles")
    arrivals: list[_Arrival] = []
    vids: set[str] = set()
    for i, item in enumerate(vehicles):
        label = f"{where}, vehicle #{i + 1}"
        if not isinstance(item, Mapping):
            raise ConfigError(f"{label}: must be a table/mapping")
        _reject_unknown(label, item, _VEHICLE_KEYS)
        for key in ("arrival_s", "v0_mps", "direction"):
            if key not in item:
                raise ConfigError(f"{label}: missing key {key!r}")
        vid = item.get("vid")
        if vid is not None:
            check_id(f"vehicle id ({label})", vid)
            if vid in vids:
                raise ConfigError(f"{where}: duplicate vid {vid!r}")
            vids.add(vid)
            label = f"{where}, vehicle {vid}"
        arrival = _number(f"{label}: arrival_s", item["arrival_s"], minimum=0)
        v0 = _number(f"{label}: v0_mps", item["v0_mps"])
        if not road.v_min_mps <= v0 <= road.v_max_mps:
            raise ConfigError(f"{label}: v0_mps {v0} outside [v_min, v_max] = "
                              f"[{road.v_min_mps}, {road.v_max_mps}]")
        direction = _choice(f"{label}: direction", item["direction"], DIRECTIONS)
        if "vtype" in item:
            vtype = _choice(f"{label}: vtype", item["vtype"], VEHICLE_TYPES)
            if fleet not in (None, "mixed") and vtype != fleet:
                raise ConfigError(f"{label}: vtype {vtype!r} in a {fleet!r} fleet")
        elif fleet not in (None, "mixed"):
            vtype = fleet
        else:
            raise ConfigError(f"{label}: missing key 'vtype' (needed unless fleet is one type)")
        arrivals.append(_Arrival(arrival, v0, direction, vtype, vid))
    if fleet is None:
        kinds = {a.vtype for a in arrivals}
        fleet = kinds.pop() if len(kinds) == 1 else "mixed"
    try:
        specs = _admit(arrivals, road, body, entry_rule, margin)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    return Scenario(seed=seed, rate_veh_h_lane=rate_veh_h_lane, fleet=fleet, vehicles=specs,
                    entry_rule=entry_rule, entry_margin_s=margin, source="explicit",
                    param_overrides=dict(param_overrides or {}))


# ----------------------------------------------------------------------------- TOML

# The traffic keys of a scenario file and what they are without one (the paper's scenario).
TRAFFIC_DEFAULTS: Mapping[str, Any] = {
    "n_vehicles": 20, "rate_veh_h_lane": 700.0, "seed": 1, "fleet": "mixed",
    "entry_rule": "delay", "entry_margin_s": DEFAULT_ENTRY_MARGIN_S}


@dataclass(frozen=True)
class ScenarioFile:
    """A scenario file as read by :func:`read_toml`: its traffic, not yet sampled or admitted.

    ``traffic`` holds the traffic keys the file gives (checked; a subset of
    :data:`TRAFFIC_DEFAULTS`), ``vehicles`` its ``[[vehicle]]`` tables (None: sampled) and
    ``params`` its ``[params]`` table, untouched: the caller decides the final parameters
    (``launch/configuration.py`` merges them with ``--params`` and the CLI) and only then calls
    :meth:`build` with them, so the file's own road and body shape its traffic.
    """

    path: Path
    traffic: Mapping[str, Any]
    vehicles: tuple[Mapping[str, Any], ...] | None
    params: Mapping[str, Any]
    # [network] and [[fault]], untouched: checked by launch/configuration.py (the channel,
    # common/channel.py; the faults, launch/faults.py)
    network: Mapping[str, Any] = field(default_factory=dict)
    faults: tuple[Mapping[str, Any], ...] = ()

    @property
    def where(self) -> str:
        return f"scenario file {self.path}"

    def build(self, road: RoadParams, body: BodyParams) -> Scenario:
        """Sample the traffic (or admit the explicit list) with the final road and body."""
        t = self.traffic
        overrides = copy.deepcopy(dict(self.params))
        if self.vehicles is not None:
            return from_vehicles(
                self.vehicles, road, body, fleet=t.get("fleet"),
                entry_rule=t.get("entry_rule", TRAFFIC_DEFAULTS["entry_rule"]),
                entry_margin_s=t.get("entry_margin_s", TRAFFIC_DEFAULTS["entry_margin_s"]),
                seed=t.get("seed"), rate_veh_h_lane=t.get("rate_veh_h_lane"),
                param_overrides=overrides, where=self.where)
        s = {**TRAFFIC_DEFAULTS, **t}
        try:
            sc = generate(s["n_vehicles"], s["rate_veh_h_lane"], seed=s["seed"],
                          fleet=s["fleet"], road=road, body=body, entry_rule=s["entry_rule"],
                          entry_margin_s=s["entry_margin_s"])
        except ConfigError as exc:
            raise ConfigError(f"{self.where}: {exc}") from exc
        return Scenario(seed=sc.seed, rate_veh_h_lane=sc.rate_veh_h_lane, fleet=sc.fleet,
                        vehicles=sc.vehicles, entry_rule=sc.entry_rule,
                        entry_margin_s=sc.entry_margin_s, source="generated",
                        param_overrides=overrides)


def read_toml(path: str | Path) -> ScenarioFile:
    """Read and check a scenario file (format: ``docs/scenarios.md``, example
    ``examples/scenario.toml``) without sampling it: see :class:`ScenarioFile`.

    Unknown top-level or ``[[vehicle]]`` keys raise :class:`UnknownKeyError`, other bad content
    :class:`ConfigError`, both naming the file; the vehicles' values are checked by
    :meth:`ScenarioFile.build` (their speed range is the road's) and the ``[params]`` keys by
    whoever builds the parameters.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"scenario file not found: {path}") from exc
    except OSError as exc:
        raise ConfigError(f"cannot read scenario file {path}: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    where = f"scenario file {path}"
    _reject_unknown(where, data, _TOP_KEYS)

    params = data.get("params", {})
    if not isinstance(params, dict):
        raise ConfigError(f"{where}: [params] must be a table")
    traffic: dict[str, Any] = {}
    if "entry_rule" in data:
        traffic["entry_rule"] = _choice(f"{where}: entry_rule", data["entry_rule"], ENTRY_RULES)
    if "entry_margin_s" in data:
        traffic["entry_margin_s"] = _number(f"{where}: entry_margin_s", data["entry_margin_s"],
                                            minimum=0)
    if "fleet" in data:
        traffic["fleet"] = _choice(f"{where}: fleet", data["fleet"], FLEETS)
    if "seed" in data:
        traffic["seed"] = _integer(f"{where}: seed", data["seed"], 0)
    if "rate_veh_h_lane" in data:
        traffic["rate_veh_h_lane"] = _number(f"{where}: rate_veh_h_lane",
                                             data["rate_veh_h_lane"], minimum=0, strict_min=True)
    if "n_vehicles" in data:
        traffic["n_vehicles"] = _integer(f"{where}: n_vehicles", data["n_vehicles"], 1)

    vehicles = None
    if "vehicle" in data:
        listed = data["vehicle"]
        if not isinstance(listed, list) or not all(isinstance(v, dict) for v in listed):
            raise ConfigError(f"{where}: 'vehicle' must be an array of tables ([[vehicle]])")
        n = traffic.get("n_vehicles")
        if n is not None and n != len(listed):
            raise ConfigError(
                f"{where}: n_vehicles = {n} but the file lists {len(listed)} vehicles")
        vehicles = tuple(listed)
    network = data.get("network", {})
    if not isinstance(network, dict):
        raise ConfigError(f"{where}: [network] must be a table")
    faults = data.get("fault", [])
    if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
        raise ConfigError(f"{where}: 'fault' must be an array of tables ([[fault]])")
    return ScenarioFile(path=path, traffic=traffic, vehicles=vehicles, params=params,
                        network=network, faults=tuple(faults))


def load_toml(path: str | Path, road: RoadParams | None = None,
              body: BodyParams | None = None) -> Scenario:
    """:func:`read_toml` then :meth:`ScenarioFile.build`: the file's traffic on its own.

    ``road`` and ``body`` default to the file's ``[params]`` over the defaults — what
    ``signalfree run --scenario FILE`` gives without ``--params`` or ``--set``. The commands
    go through ``launch/configuration.py``, which merges those too before sampling.
    """
    scenario_file = read_toml(path)
    if road is None or body is None:
        where = scenario_file.where
        try:
            p = Params.from_dict(scenario_file.params)
        except UnknownKeyError as exc:
            raise UnknownKeyError(f"{exc.where} of {where}", exc.unknown, exc.known) from exc
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
        road = road or p.road
        body = body or p.body
    return scenario_file.build(road, body)


def dump_toml(scenario: Scenario) -> str:
    """The scenario as a scenario file with an explicit ``vehicle`` list (tomli-w writes each
    vehicle as an inline table where it fits on a line, else as a ``[[vehicle]]`` table).

    :func:`load_toml` of the text gives back the same vehicles (arrival, speed, direction,
    type, vid, and — by re-applying the same entry rule — the same admission times).
    """
    doc: dict[str, Any] = {}
    if scenario.seed is not None:
        doc["seed"] = scenario.seed
    if scenario.rate_veh_h_lane is not None:
        doc["rate_veh_h_lane"] = scenario.rate_veh_h_lane
    doc |= {"fleet": scenario.fleet, "n_vehicles": len(scenario.vehicles),
            "entry_rule": scenario.entry_rule, "entry_margin_s": scenario.entry_margin_s}
    # Arrival order, so that a reader sees the traffic as it came (the loader sorts anyway).
    doc["vehicle"] = [{"vid": v.vid, "arrival_s": v.arrival_s, "v0_mps": v.v0_mps,
                       "direction": v.direction, "vtype": v.vtype}
                      for v in sorted(scenario.vehicles, key=lambda v: v.arrival_s)]
    if scenario.param_overrides:
        doc["params"] = scenario.param_overrides
    try:
        text = tomli_w.dumps(doc)
    except TypeError as exc:  # a value TOML cannot hold, e.g. None in param_overrides
        raise ConfigError(f"scenario: cannot write to TOML: {exc}") from exc
    return "# signalfree scenario (explicit vehicle list; see docs/scenarios.md)\n" + text
