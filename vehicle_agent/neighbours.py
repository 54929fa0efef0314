"""Predecessor information sets and the time bounds a CAV builds from them (eqs. 22–25).

A CAV i keeps, for each predecessor it is sent (h ahead in its lane, q the last perpendicular,
p the last opposite), a :class:`PredecessorTrack`: every plan that predecessor published, in k
order (its information set I(k)). At its own step k, i uses the plan that was *current* at its
own sim time t_i(k): the plan made at the predecessor's step k̄ with
t(k̄Δs) ≤ t_i(k) < t((k̄+1)Δs) (docs/model-notes.md). The predecessor's time at a grid position n is

- its applied time, for n ≤ k̄ (the first entry of its plan n, i.e. its past),
- its plan k̄'s prediction, for k̄ < n ≤ k̄ + N_p,
- beyond its horizon, eq. 24: t(k̄+N_p) + 2 (s_n − s_{k̄+N_p}) / (v(k̄+N_p) + v̄).

In deterministic mode i waits (``ready_for``) until the plan for k̄+1 is known, so the result
does not depend on process scheduling; in real-time mode the latest plan is used.

A predecessor that vanished (liveliness lost before its exit) is treated as stopped where it
was last seen for ``hold_s`` of sim time, then as gone: its time at every later position is
t_last + hold_s. The hold is a documented choice that keeps the follower safe and the run
finite (``docs/models.md``).

:func:`entry_hold` is the entry rule: when a CAV enters behind its lane leader, from the
leader's track (``docs/run.md``, "Entry").

Use::

    track = PredecessorTrack("v01", params)
    track.add(plan_message)
    if track.ready_for(state.t_s):
        bounds = build_bounds(state, params, leader=track, lateral=None, opposite=None)
    t_entry = entry_hold(track, admit_s, v0_mps, params, margin_s=0.5)  # None: wait
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from signalfree.common.fits import VelocityFit, velocity_upper_fit
from signalfree.common.messages import STATUS_EXIT, STATUS_SLACK, PlanMessage
from signalfree.common.params import Params
from signalfree.common.plant import VehicleState
from signalfree.common.scenario import DEFAULT_ENTRY_MARGIN_S, entry_gap_s
from signalfree.vehicle_agent.mpc import TimeBounds
from signalfree.vehicle_agent.safe_state import (
    STANDING_S,
    apply_envelope,
    can_still_stop,
    is_stale,
    stop_point_m,
)


class PredecessorTrack:
    def __init__(self, vid: str, params: Params, *, hold_s: float = 10.0) -> None:
        self.vid = vid
        self.p = params
        self.hold_s = hold_s
        self.mass = params.body.mass_kg
        # index = k: every plan the predecessor published that reached this CAV in any form
        # (plans arrive in k order); a lost one is kept for the sender's clock only
        self.plans: list[PlanMessage] = []
        self._times: list[float] = []  # applied time at each k
        self._arrival: list[float] = []  # sim time it reached this CAV [s]; inf: lost
        self._perfect = True  # every plan known at its own time: bounds from the plans as is
        self.vanished_at_s: float | None = None

    # -- information set --------------------------------------------------------------------
    def add(self, plan: PlanMessage, arrival_s: float | None = None) -> bool:
        """Add the next plan; returns False (and ignores it) if it is not the next k.

        ``arrival_s``: the sim time it reaches this CAV (``math.inf``: lost; None: at its own
        time, a perfect channel). A plan beyond the next k (the ones between were lost on a
        wall-clock channel) is accepted; the plans between count as lost.
        """
        if plan.vid != self.vid or plan.k < len(self.plans):
            return False
        if plan.k > len(self.plans):
            if arrival_s is None:  # a gap only a channel makes
                return False
            while len(self.plans) < plan.k:  # placeholders, never read as plans
                self.plans.append(plan)
                self._times.append(plan.t)
                self._arrival.append(math.inf)
        arrival = plan.t if arrival_s is None else float(arrival_s)
        if arrival != plan.t:
            self._perfect = False
        self.plans.append(plan)
        self._times.append(plan.t)
        self._arrival.append(arrival)
        return True

    def known_at(self, t_s: float) -> PredecessorTrack:
        """The track as this CAV knows it at sim time ``t_s``: the plans that have reached it.

        Itself on a perfect channel. Otherwise a copy with the plans known at ``t_s``; an
        unknown plan before the last known one is filled conservatively for the rear-end
        bound: the time of the next known plan (the predecessor had passed by then) and the
        lower of the two neighbours' speeds.
        """
        if self._perfect:
            return self
        view = PredecessorTrack(self.vid, self.p, hold_s=self.hold_s)
        view.vanished_at_s = self.vanished_at_s
        known = [i for i, a in enumerate(self._arrival) if a <= t_s]
        if not known:
            return view
        nxt = None
        filled: list[PlanMessage] = [None] * (known[-1] + 1)  # type: ignore[list-item]
        for i in range(known[-1], -1, -1):
            if self._arrival[i] <= t_s:
                nxt = filled[i] = self.plans[i]
            else:  # a hole: the next known plan bounds it
                prev_v = next((self.plans[j].v for j in range(i - 1, -1, -1)
                               if self._arrival[j] <= t_s), nxt.v)
                filled[i] = dataclasses.replace(nxt, k=i, v=min(prev_v, nxt.v), pred_t=(),
                                                pred_E=(), status=STATUS_SLACK)
        view.plans = filled
        view._times = [p.t for p in filled]
        view._arrival = [-math.inf] * len(filled)
        return view

    @property
    def perfect(self) -> bool:
        """Every plan so far reached this CAV at its own time (a perfect channel)."""
        return self._perfect

    def mark_vanished(self) -> None:
        if self.vanished_at_s is None:
            self.vanished_at_s = self._times[-1] if self._times else float("-inf")

    @property
    def exited(self) -> bool:
        return bool(self.plans) and self.plans[-1].status == STATUS_EXIT

    @property
    def finished(self) -> bool:
        """No more plans will come: exited or vanished."""
        return self.exited or self.vanished_at_s is not None

    def ready_for(self, t_s: float) -> bool:
        """True once the plan current at sim time ``t_s`` is known for certain."""
        return self.finished or (bool(self._times) and self._times[-1] > t_s)

    def current_index(self, t_s: float, *, latest: bool = False) -> int | None:
        """k̄ with t(k̄) ≤ t_s < t(k̄+1) (or the latest plan); None before its first plan."""
        if not self.plans:
            return None
        if latest:
            return len(self.plans) - 1
        i = bisect.bisect_right(self._times, t_s) - 1
        return i if i >= 0 else None

    # -- estimates --------------------------------------------------------------------------
    def times_at(self, positions: np.ndarray, t_s: float, *, latest: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, tuple[str, int] | None]:
        """(time [s], speed [m/s]) of this predecessor at grid positions, as known at ``t_s``.

        NaN where nothing is known (no plan yet). A predecessor whose entry is later than
        ``t_s`` is estimated from its first plan. Also returns the [vid, k̄] used.
        """
        road = self.p.road
        n = np.asarray(positions, dtype=int)
        t_out = np.full(n.shape, np.nan)
        v_out = np.full(n.shape, np.nan)
        kbar = self.current_index(t_s, latest=latest)
        if kbar is None:
            if not self.plans:
                return t_out, v_out, None
            # not on the road yet at t_s (its entry was held): its first plan is the earliest
            # thing known of its future, and it still crosses first
            kbar = 0
        plan = self.plans[kbar]
        # past: applied times and speeds
        past = n <= kbar
        if past.any():
            t_out[past] = [self._times[i] for i in n[past]]
            v_out[past] = [self.plans[i].v for i in n[past]]
        if plan.status == STATUS_EXIT or not plan.pred_t:
            horizon_end = kbar
            t_end, v_end = plan.t, plan.v
        else:
            pred_t = np.asarray(plan.pred_t)
            pred_v = np.sqrt(2.0 * np.maximum(np.asarray(plan.pred_E), 0.0) / self.mass)
            horizon_end = kbar + pred_t.size - 1
            inside = (n > kbar) & (n <= horizon_end)
            t_out[inside] = pred_t[n[inside] - kbar]
            v_out[inside] = pred_v[n[inside] - kbar]
            t_end, v_end = float(pred_t[-1]), float(pred_v[-1])
        beyond = n > horizon_end
        if beyond.any():  # eq. 24
            dist = (n[beyond] - horizon_end) * road.ds_m
            t_out[beyond] = t_end + 2.0 * dist / (v_end + road.v_exit_mps)
            v_out[beyond] = road.v_exit_mps
        if self.vanished_at_s is not None:
            last_k = len(self.plans) - 1
            gone = n > last_k
            t_out[gone] = self.vanished_at_s + self.hold_s
            v_out[gone] = road.v_min_mps
        return t_out, v_out, (self.vid, kbar)


def passed(track: PredecessorTrack, step: int) -> bool:
    """Whether ``track`` (as known) shows its CAV at or past grid position ``step``."""
    return track.exited or len(track.plans) - 1 >= step


@dataclass(frozen=True)
class BoundsWithProvenance:
    bounds: TimeBounds
    used: tuple[tuple[str, int], ...]  # [vid, k̄] of each predecessor plan used
    stale: tuple[str, ...] = ()  # predecessors whose braking envelope was assumed
    # predecessors whose bound is an assumption, not a plan: stale, unseen, or vanished
    assumed: tuple[str, ...] = ()
    late: bool = False  # some predecessor's information may be late (not a perfect channel)


def build_bounds(state: VehicleState, params: Params, *, leader: PredecessorTrack | None,
                 lateral: PredecessorTrack | None, opposite: PredecessorTrack | None,
                 latest: bool = False,
                 inherited: Sequence[tuple[str, PredecessorTrack]] = ()
                 ) -> BoundsWithProvenance:
    """The MPC's time bounds at step k from the predecessors' plans current at t_i(k).

    Each track is taken as known at t_i(k) (:meth:`PredecessorTrack.known_at`); a stale one
    (``safe_state``) contributes its braking envelope beyond its last known position.
    ``inherited``: (role, track) of the predecessors of a vanished predecessor (role
    ``"leader"``, ``"lateral"`` or ``"opposite"``); each bound is the latest over its role.
    """
    road = params.road
    N = road.horizon_steps
    positions = state.k + 1 + np.arange(N)
    rear_t = np.full(N, np.nan)
    rear_v = np.full(N, np.nan)
    used: list[tuple[str, int]] = []
    stale: list[str] = []
    assumed: list[str] = []
    late = [False]

    here_m = state.k * road.ds_m
    speed = state.speed_mps(params.body.mass_kg)

    def times(track: PredecessorTrack, at: np.ndarray, obstacle_m: float | None,
              seen_step: int | None = None, must_see: bool = False):
        """``obstacle_m``: where this CAV must stop short of if the plan is stale (None: the
        predecessor's rest point on its envelope); ``seen_step``: for a lateral or opposite
        predecessor, the grid position it must be seen to have passed (``safe_state``, the
        commitment rule) before this CAV may pass its last point to stop: on late
        information, or always (``must_see``) for a predecessor inherited from a vanished one,
        whose plans this CAV was not built to follow and which will not wait for it."""
        view = track.known_at(state.t_s)
        t, v, u = view.times_at(at, state.t_s, latest=latest)
        late[0] = late[0] or not track.perfect
        rule = params.safety.stale_rule
        if track.vanished_at_s is not None:
            assumed.append(track.vid)
            return t, v, u
        if rule == "off" or (obstacle_m is not None and here_m >= obstacle_m):
            return t, v, u
        if seen_step is not None and (must_see or not track.perfect) \
                and not passed(view, seen_step):
            # information that may be late: the plan is no promise until the fact is seen
            if rule == "envelope" or not can_still_stop(here_m, speed, obstacle_m, params):
                if view.plans:
                    t, v = apply_envelope(view, at, t, v, params)
                else:  # named but never seen (first plans lost or late, entry held)
                    t = np.full(at.shape, state.t_s + STANDING_S)
                stale.append(track.vid)
                assumed.append(track.vid)
            return t, v, u
        if view.plans and is_stale(view, state.t_s, params):
            where = stop_point_m(view, params) if obstacle_m is None else obstacle_m
            if rule == "envelope" or not can_still_stop(here_m, speed, where, params):
                t, v = apply_envelope(view, at, t, v, params)
                stale.append(track.vid)
                assumed.append(track.vid)
        return t, v, u

    if leader is not None:
        t, v, u = times(leader, positions, None)
        in_road = positions <= road.exit_step  # past L+S the lanes no longer constrain
        rear_t = np.where(in_road, t, np.nan)
        rear_v = np.where(in_road, v, np.nan)
        if u:
            used.append(u)
    lat_exit = opp_entry = opp_exit = None
    if lateral is not None:
        t, _, u = times(lateral, np.array([road.exit_step]), road.control_zone_m,
                        road.exit_step)
        lat_exit = float(t[0]) if np.isfinite(t[0]) else None
        if u:
            used.append(u)
    if opposite is not None:
        t, _, u = times(opposite, np.array([road.entry_step, road.exit_step]),
                        road.control_zone_m, road.entry_step)
        opp_entry = float(t[0]) if np.isfinite(t[0]) else None
        opp_exit = float(t[1]) if np.isfinite(t[1]) else None
        if u:
            used.append(u)

    def later(a: float | None, b: float) -> float | None:
        return a if not np.isfinite(b) else (float(b) if a is None else max(a, float(b)))

    for role, track in inherited:
        if role == "leader":
            t, v, u = times(track, positions, None)
            in_road = positions <= road.exit_step
            rear_t = np.where(in_road, np.fmax(rear_t, t), np.nan)
            rear_v = np.where(in_road, np.fmin(rear_v, v), np.nan)
        elif role == "lateral":
            t, _, u = times(track, np.array([road.exit_step]), road.control_zone_m,
                            road.exit_step, must_see=True)
            lat_exit = later(lat_exit, t[0])
        else:
            t, _, u = times(track, np.array([road.entry_step, road.exit_step]),
                            road.control_zone_m, road.entry_step, must_see=True)
            opp_entry = later(opp_entry, t[0])
            opp_exit = later(opp_exit, t[1])
        if u:
            used.append(u)
    return BoundsWithProvenance(
        TimeBounds(rear_t, rear_v, lat_exit, opp_entry, opp_exit), tuple(used), tuple(stale),
        tuple(dict.fromkeys(assumed)), late[0])


_ENTRY_EPS_S = 1e-9  # [s] float slack of the Assumption 3 re-check (as scenario's _TIME_EPS_S)


def safe_entry_gap_m(v_follower: float, v_leader: float, params: Params) -> float:
    """Distance the lane leader must be ahead of s = 0 for a CAV entering at ``v_follower``.

    The follower keeps t_δ of headway at its own speed and can brake at a_min down to the
    leader's speed before reaching the leader's position, plus a margin of one grid step.
    """
    road = params.road
    braking = max(0.0, v_follower**2 - v_leader**2) / (2.0 * abs(road.a_min_mps2))
    return v_follower * road.t_delta_s + braking + road.ds_m


def entry_hold(track: PredecessorTrack | None, t_sched_s: float, v0_mps: float,
               params: Params, *, margin_s: float = DEFAULT_ENTRY_MARGIN_S,
               fit: VelocityFit | None = None) -> float | None:
    """The entry rule: when a CAV scheduled for ``t_sched_s`` enters, behind lane leader ``track``.

    Returns the earliest t ≥ ``t_sched_s`` at which both hold on the leader's *applied*
    trajectory, or None while the plans that decide it have not arrived (call again on the
    next plan; in deterministic mode the answer then does not depend on scheduling):

    1. Assumption 3: t − t_h(0) ≥ β(0) + ``margin_s``, with the leader's actual entry time and
       speed and the same :func:`~signalfree.common.scenario.entry_gap_s` the scenario used
       to schedule (so a leader that entered on schedule never binds it; one that was held
       pushes its follower by what the schedule can no longer promise);
    2. the physical gap: the leader's position, linear in time between its grid times, is at
       least :func:`safe_entry_gap_m` (with its speed at its last grid point) ahead of s = 0.

    No leader, a leader that exited, or one that vanished ``hold_s`` ago: no condition 2.
    The answer is exact (no time grid); the search walks the leader's grid intervals once
    each, so it is bounded by the leader's own plans and never capped.
    """
    if track is None:
        return t_sched_s
    if not track.plans:
        return t_sched_s if track.finished else None
    road = params.road
    first = track.plans[0]
    t_a3 = first.t + entry_gap_s(v0_mps, first.v, road, params.body.mass_kg, margin_s, fit)
    # the float slack keeps an on-schedule leader from binding by a rounding error
    t = t_sched_s if t_a3 <= t_sched_s + _ENTRY_EPS_S else t_a3
    k = track.current_index(t)  # not None: t > t_h(0)
    while True:
        plan = track.plans[k]
        gap_m = safe_entry_gap_m(v0_mps, plan.v, params)
        if k + 1 < len(track.plans):
            t0, t1 = plan.t, track.plans[k + 1].t
            need = gap_m / road.ds_m - k  # fraction of the interval the leader must cover
            if need <= 0.0:
                return t
            if need < 1.0 and t1 > t0:
                return max(t, t0 + need * (t1 - t0))
            t, k = max(t, t1), k + 1
            continue
        # k is the last plan known
        if track.exited:
            return max(t, plan.t)
        if track.vanished_at_s is not None:  # stopped where last seen, then gone
            return t if k * road.ds_m >= gap_m else max(t, track.vanished_at_s + track.hold_s)
        return None


# -- the plan entry rule (entry_rule = "plan") ------------------------------------------------
# Kept apart from entry_hold above: the paper's rule stays the default, this one is chosen by
# the scenario's entry_rule (docs/models.md §5.8, "The plan entry rule").

ENTRY_WITNESS_BRAKE_FRACTION = 0.5  # the witness brakes at this fraction of |a_min|


def braking_witness(v0_mps: float, params: Params, *, brake_mps2: float | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(time after entry [s], speed [m/s]) at grid positions 0..N_p of a CAV that enters at
    ``v0_mps`` and brakes at ``brake_mps2`` (default ``ENTRY_WITNESS_BRAKE_FRACTION``·|a_min|)
    down to v_min: the plan that shows the rear-end constraint can be met from the entry."""
    road = params.road
    b = (ENTRY_WITNESS_BRAKE_FRACTION * abs(road.a_min_mps2) if brake_mps2 is None
         else float(brake_mps2))
    n = np.arange(road.horizon_steps + 1)
    v = np.sqrt(np.maximum(v0_mps**2 - 2.0 * b * n * road.ds_m, road.v_min_mps**2))
    v[0] = v0_mps
    tau = np.concatenate(([0.0], np.cumsum(2.0 * road.ds_m / (v[:-1] + v[1:]))))
    return tau, v


def entry_hold_plan(track: PredecessorTrack | None, t_sched_s: float, v0_mps: float,
                    params: Params, *, margin_s: float = 0.0, fit: VelocityFit | None = None,
                    brake_mps2: float | None = None) -> float | None:
    """The plan entry rule: the earliest t ≥ ``t_sched_s`` at which the MPC's rear-end
    constraint (eqs. 5, 8, 22 with its f* and β) holds, with ``margin_s`` over the estimate
    margin μ, at every grid position 0..N_p of a CAV entering at t with ``v0_mps`` and then
    braking (:func:`braking_witness`), against its lane leader's trajectory as the plan
    current at t gives it (applied times behind the leader, its prediction, eq. 24 beyond).

    So the local problem of the first step has a feasible point, and the entry needs no fixed
    headway: a leader that drives away lets its follower in as soon as the gap its own plan
    promises is enough. None while the plan current at the candidate t is not known yet (call
    again on the next plan: in deterministic mode the answer does not depend on scheduling).
    No leader, or a leader that exited before its follower's horizon: no hold. The search
    moves t forward to the least t the current plan allows and re-reads the plan current
    there; t only grows and each round either ends or reads a newer plan, so it is bounded by
    the leader's own plans.
    """
    if track is None:
        return t_sched_s
    if not track.plans:
        return t_sched_s if track.finished else None
    road = params.road
    if fit is None:
        fit = velocity_upper_fit(params.body.mass_kg, road.v_min_mps, road.v_max_mps)
    tau, v_w = braking_witness(v0_mps, params, brake_mps2=brake_mps2)
    f_star = np.asarray(fit(0.5 * params.body.mass_kg * v_w**2), dtype=float)
    positions = np.arange(tau.size)
    extra = params.solver.estimate_margin_s + margin_s
    t = t_sched_s
    while True:
        if not track.ready_for(t):
            return None
        t_h, v_h, _ = track.times_at(positions, t)
        ok = np.isfinite(t_h) & (positions <= road.exit_step)
        if not ok.any():
            return t
        beta = np.maximum((f_star[ok] - v_h[ok]) / abs(road.a_min_mps2), road.t_delta_s)
        need = float(np.max(t_h[ok] + beta + extra - tau[ok]))
        if need <= t + _ENTRY_EPS_S:
            return t
        t = need
