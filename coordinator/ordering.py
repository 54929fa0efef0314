"""Crossing-order policies: in which order the CAVs of a run cross the merging zone.

The coordinator only *assigns* orders; every CAV still plans its own trajectory. A policy
sees what the coordinator sees when a CAV is admitted (its :class:`Arrival`: vid, direction,
admission time, entry speed) and decides where in the crossing order the new CAV goes.

Policies (``ORDER_POLICIES``, the choices of ``signalfree run --order``):

- ``fifo`` (the default, the paper's rule): by admission time. Nothing is ever reordered.
- ``mindelay``: the new CAV is *inserted* at the place, among the CAVs not frozen yet, that
  minimises the total modelled delay of all CAVs announced so far (:func:`zone_schedule`);
  ties and gains under ``min_gain_s`` keep FIFO's place. Existing CAVs keep their relative
  order (an insertion never swaps two CAVs already ordered, so no two CAVs ever wait for each
  other), and a CAV never passes its lane leader.

Freezing: when CAV j is admitted at t_j, every CAV whose earliest merging-zone entry is less
than ``freeze_lead_s`` after t_j is frozen, and so is every CAV ahead of a frozen one (the
frozen CAVs are a prefix of the order). Nothing is ever inserted ahead of a frozen CAV, so a
frozen CAV's order and its predecessors are final. A CAV that is not frozen is at least
``freeze_lead_s`` of free driving away from the merging zone when it is told to yield, so it
can still slow down: recursive feasibility is kept as with FIFO (the new predecessor's plans
reach it before its next step, see ``docs/coordinator.md``).

The model behind ``mindelay`` uses only the announced data (no plans):

- earliest merging-zone entry e_i: from v0, accelerate at a_max to v_max, then cruise, over L;
- the merging zone is occupied for S / v̄ (the required exit speed);
- same lane: entry ≥ leader's entry + t_δ + ``lane_margin_s``; perpendicular: entry ≥ the last
  perpendicular CAV's exit; opposite: entry ≥ the last opposite CAV's entry;
- delay of i = (its modelled entry) − e_i.

Use::

    book = CrossingOrder(make_policy("mindelay", road))
    book.admit(Arrival("v01", "N", 0.0, 8.0))      # in admission order
    book.finish()                                   # no more arrivals: freeze everyone
    for vid in book.take_frozen():                  # newly final, in crossing order
        book.order_of(vid), book.schedule(vid)      # [(t [s], (h, q, p)), ...]
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

from signalfree.common.errors import ConfigError
from signalfree.common.params import RoadParams

OPPOSITE: dict[str, str] = {"N": "S", "S": "N", "E": "W", "W": "E"}
PERPENDICULAR: dict[str, tuple[str, str]] = {
    "N": ("E", "W"), "S": ("E", "W"), "E": ("N", "S"), "W": ("N", "S")}

ORDER_FIFO = "fifo"
ORDER_MINDELAY = "mindelay"
ORDER_POLICIES = (ORDER_FIFO, ORDER_MINDELAY)
DEFAULT_ORDER = ORDER_FIFO

Preds = tuple  # (h, q, p), each a vid or None


@dataclass(frozen=True)
class Arrival:
    """What the coordinator knows of a CAV when it is admitted."""

    vid: str
    direction: str
    t_s: float  # admission time into the control zone [s]
    v0_mps: float  # speed at admission [m/s]


@dataclass(frozen=True)
class ZoneModel:
    """The kinematic model of the merging zone that ``mindelay`` schedules with (SI)."""

    control_zone_m: float = 150.0
    merging_zone_m: float = 10.0
    v_max_mps: float = 15.0
    v_exit_mps: float = 10.0
    a_max_mps2: float = 3.0
    t_delta_s: float = 1.0
    lane_margin_s: float = 0.5  # [s] over t_δ between a CAV and its lane leader

    @classmethod
    def of(cls, road: RoadParams, lane_margin_s: float | None = None) -> ZoneModel:
        """The model of ``road``; ``lane_margin_s``: the entry rule's margin over t_δ
        (``common.scenario.entry_lane_margin_s``; None: the paper's rule's 0.5 s)."""
        extra = {} if lane_margin_s is None else {"lane_margin_s": float(lane_margin_s)}
        return cls(road.control_zone_m, road.merging_zone_m, road.v_max_mps, road.v_exit_mps,
                   road.a_max_mps2, road.t_delta_s, **extra)

    def earliest_entry_s(self, a: Arrival) -> float:
        """Earliest merging-zone entry: accelerate at a_max to v_max, then cruise [s]."""
        v0, vm, acc, L = min(a.v0_mps, self.v_max_mps), self.v_max_mps, self.a_max_mps2, \
            self.control_zone_m
        d_acc = (vm * vm - v0 * v0) / (2 * acc)
        if d_acc >= L:
            return a.t_s + (math.sqrt(v0 * v0 + 2 * acc * L) - v0) / acc
        return a.t_s + (vm - v0) / acc + (L - d_acc) / vm

    @property
    def occupancy_s(self) -> float:
        return self.merging_zone_m / self.v_exit_mps


def zone_schedule(order: Sequence[Arrival], earliest: dict[str, float], model: ZoneModel,
                  start: dict | None = None) -> tuple[float, dict]:
    """(total modelled delay [s], end state) of ``order`` from ``start`` (an end state)."""
    st = dict(start) if start else {}
    entry = dict(st.get("entry", {}))  # direction -> last entry
    last_perp_exit = dict(st.get("axis_exit", {}))  # axis -> last exit of that axis
    total = 0.0
    occ = model.occupancy_s
    for a in order:
        d = a.direction
        x = earliest[a.vid]
        if d in entry:
            x = max(x, entry[d] + model.t_delta_s + model.lane_margin_s)
        opp = OPPOSITE[d]
        if opp in entry:
            x = max(x, entry[opp])
        other_axis = "EW" if d in "NS" else "NS"
        if other_axis in last_perp_exit:
            x = max(x, last_perp_exit[other_axis])
        entry[d] = x
        axis = "NS" if d in "NS" else "EW"
        last_perp_exit[axis] = max(last_perp_exit.get(axis, -math.inf), x + occ)
        total += x - earliest[a.vid]
    return total, {"entry": entry, "axis_exit": last_perp_exit}


class OrderPolicy:
    """Where a new CAV goes. ``insert`` returns an index in ``lo .. len(order)``."""

    name = ORDER_FIFO
    reorders = False
    freeze_lead_s = math.inf  # FIFO: every CAV is final once admitted

    def insert(self, order: Sequence[Arrival], new: Arrival, lo: int,
               earliest: dict[str, float], frozen: int = 0) -> int:
        """``frozen``: order[:frozen] is final (it never changes again: a policy may keep
        what it computed over it)."""
        return len(order)


class MinDelayPolicy(OrderPolicy):
    name = ORDER_MINDELAY
    reorders = True

    def __init__(self, model: ZoneModel, *, freeze_lead_s: float = 4.0,
                 min_gain_s: float = 0.05) -> None:
        if not (freeze_lead_s > 0 and math.isfinite(freeze_lead_s)):
            raise ConfigError(f"freeze_lead_s must be a finite number > 0, got {freeze_lead_s!r}")
        self.model = model
        self.freeze_lead_s = float(freeze_lead_s)
        self.min_gain_s = float(min_gain_s)
        # the zone state after the final prefix, extended as it grows: each decision then
        # costs what the CAVs not yet final cost, not what the whole run does
        self._final: tuple[object, int, dict | None] = (None, 0, None)  # (of order, n, state)

    def _state_after(self, order: Sequence[Arrival], lo: int, earliest: dict[str, float],
                     frozen: int) -> dict:
        of, n, state = self._final
        if of is not order or frozen < n:  # another book's order (held, so never mistaken)
            n, state = 0, None
        if frozen > n:
            _, state = zone_schedule(order[n:frozen], earliest, self.model, state)
            n = frozen
        self._final = (order, n, state)
        _, state = zone_schedule(order[n:lo], earliest, self.model, state)
        return state

    def insert(self, order: Sequence[Arrival], new: Arrival, lo: int,
               earliest: dict[str, float], frozen: int = 0) -> int:
        state = self._state_after(order, lo, earliest, min(frozen, lo))
        tail = list(order[lo:])
        fifo_cost, _ = zone_schedule(tail + [new], earliest, self.model, state)
        best, best_cost = len(order), fifo_cost - self.min_gain_s
        for i in range(len(tail) - 1, -1, -1):
            cost, _ = zone_schedule(tail[:i] + [new] + tail[i:], earliest, self.model, state)
            if cost < best_cost - 1e-12:
                best, best_cost = lo + i, cost
        return best


def make_policy(name: str, road: RoadParams | None = None, *,
                lane_margin_s: float | None = None, **options) -> OrderPolicy:
    """The policy called ``name`` (one of ORDER_POLICIES); ConfigError otherwise.
    ``lane_margin_s``: the entry rule's lane margin, for the zone model (:meth:`ZoneModel.of`)."""
    if name == ORDER_FIFO:
        return OrderPolicy()
    if name == ORDER_MINDELAY:
        return MinDelayPolicy(ZoneModel.of(road or RoadParams(), lane_margin_s), **options)
    raise ConfigError(f"unknown crossing-order policy {name!r}; choose one of "
                      f"{', '.join(ORDER_POLICIES)}")


def predecessors_in(order: Sequence[Arrival], index: int) -> Preds:
    """(h, q, p) of ``order[index]``: the last earlier CAV of its direction, of the
    perpendicular directions, of the opposite direction (docs/coordinator.md)."""
    d = order[index].direction
    h = q = p = None
    for a in reversed(order[:index]):
        if h is None and a.direction == d:
            h = a.vid
        elif q is None and a.direction in PERPENDICULAR[d]:
            q = a.vid
        elif p is None and a.direction == OPPOSITE[d]:
            p = a.vid
        if h is not None and q is not None and p is not None:
            break
    return (h, q, p)


class CrossingOrder:
    """The crossing order of a run under a policy, and each CAV's predecessors over time.

    Feed arrivals in admission order (:meth:`admit`), then :meth:`finish`. No I/O; not
    thread-safe (the coordinator holds its lock).
    """

    def __init__(self, policy: OrderPolicy, model: ZoneModel | None = None) -> None:
        self.policy = policy
        self.model = model or getattr(policy, "model", None) or ZoneModel()
        self._order: list[Arrival] = []
        self._earliest: dict[str, float] = {}
        self._frozen = 0  # the first _frozen CAVs of _order are final
        self._emitted = 0
        self._schedule: dict[str, list[tuple[float, Preds]]] = {}
        self.reordered = 0  # arrivals placed ahead of FIFO's place
        self.decision_cpu_s: list[float] = []  # CPU time of each admit (measurement only)

    def admit(self, a: Arrival) -> None:
        """CAV ``a`` is admitted (at ``a.t_s``): freeze, place it, note predecessor changes."""
        if a.vid in self._schedule:
            raise ConfigError(f"{a.vid} admitted twice")
        cpu0 = time.process_time()
        self._earliest[a.vid] = self.model.earliest_entry_s(a)
        lead = self.policy.freeze_lead_s
        for i in range(len(self._order) - 1, self._frozen - 1, -1):
            if self._earliest[self._order[i].vid] - a.t_s < lead:
                self._frozen = i + 1
                break
        lo = self._frozen
        for i in range(len(self._order) - 1, lo - 1, -1):
            if self._order[i].direction == a.direction:  # never ahead of its lane leader
                lo = i + 1
                break
        pos = len(self._order)
        if self.policy.reorders and lo < len(self._order):
            pos = self.policy.insert(self._order, a, lo, self._earliest, self._frozen)
            if not lo <= pos <= len(self._order):
                raise ValueError(f"policy {self.policy.name} placed {a.vid} at {pos}, "
                                 f"outside {lo}..{len(self._order)}")
        if pos < len(self._order):
            self.reordered += 1
        self._order.insert(pos, a)
        self._schedule[a.vid] = []
        for i in range(pos, len(self._order)):
            preds = predecessors_in(self._order, i)
            sched = self._schedule[self._order[i].vid]
            if not sched or sched[-1][1] != preds:
                sched.append((a.t_s, preds))
        if not self.policy.reorders:
            self._frozen = len(self._order)
        self.decision_cpu_s.append(time.process_time() - cpu0)

    def finish(self) -> None:
        """No more arrivals: every CAV is final."""
        self._frozen = len(self._order)

    def take_frozen(self) -> list[str]:
        """The CAVs that became final since the last call, in crossing order."""
        out = [a.vid for a in self._order[self._emitted:self._frozen]]
        self._emitted = self._frozen
        return out

    def order_of(self, vid: str) -> int:
        """Crossing order (1 = first) of a final CAV."""
        for i, a in enumerate(self._order[:self._frozen]):
            if a.vid == vid:
                return i + 1
        raise KeyError(vid)

    def schedule(self, vid: str) -> list[tuple[float, Preds]]:
        """[(from sim time [s], (h, q, p)), ...] of ``vid``: its first entry is its admission."""
        return list(self._schedule[vid])

    def crossing_order(self) -> tuple[str, ...]:
        return tuple(a.vid for a in self._order)
