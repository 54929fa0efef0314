"""The safe-state rule: what a CAV assumes of a predecessor whose information is stale.

A CAV's bounds come from its predecessors' plans (``neighbours.build_bounds``). A plan is a
promise only while it is fresh: a predecessor publishes a new plan at every grid position, so
the plan made at position k̄ is due to be replaced at the plan's own predicted time of k̄+1.
Its *overdue time* at the follower's sim time t is t − t̂(k̄+1); past
``safety.max_overdue_s`` (default 0.5 s) the plan is **stale** (lost messages, a late link, a
dead process, a lost coordinator), and the bounds assume the worst the predecessor could have
done since its last known state (position k̄, time t(k̄), speed v(k̄)): brake at a_min down to
v_min, then crawl at v_min — its **braking envelope**, the latest it can be at every position
ahead (:func:`braking_envelope`). Behind a stale leader this is a rear-end bound the follower
can keep only by stopping behind the envelope's rest point; a stale lateral or opposite
predecessor that has not been seen to leave the merging zone keeps occupying it (its exit
time on the envelope is ~L/v_min away), so the follower must stop before the merging zone.

The CAV's fallback is to brake at a_min: with ``safety.stale_rule = "stop_ready"`` (the
default) the envelope binds only once the CAV could no longer stop short of the obstacle
(the leader's rest point, or the merging zone's entry, less one grid step) after its next
step taken at any speed (:func:`can_still_stop`); until then it keeps planning on the last
plan, always able to fall back. ``"envelope"`` makes it bind at once. It holds the fallback
until a fresh plan arrives (the normal bounds return at its next step) or the predecessor is
seen to exit or to vanish (``neighbours``: stopped where last seen, cleared after the
vanished hold). The ``safe_state`` and ``recovered`` events mark where the envelope starts
and stops binding.

Positions the predecessor has already passed keep their applied times, and a predecessor
seen to exit is never stale. A perfect channel never makes a plan stale: a plan is current in
deterministic mode until the next one is known (the first planned step is exact to < 1 ms).
``safety.stale_rule = "off"`` trusts every plan (the paper's Assumption 1).

Known limits: v_min > 0 in this model, so "stopped" is a crawl at v_min (2 m take 20 s) and
a CAV re-plans only at grid positions: a fallback taken costs tens of seconds.

Use::

    over = overdue_s(track_view, t_s)                # None: nothing known yet / exited
    if is_stale(track_view, t_s, params):
        t, v = braking_envelope(t0_s, v0_mps, distance_m, params.road)
"""

from __future__ import annotations

import math

import numpy as np

from signalfree.common.messages import STATUS_EXIT
from signalfree.common.params import Params, RoadParams


# [s] how far beyond any plan's reach a predecessor is assumed to stand (past the rest point
# of its braking envelope, or never seen): the CAV stops before it until it is seen again
STANDING_S = 1.0e4


def braking_envelope(t0_s: float, v0_mps: float, distance_m: np.ndarray, road: RoadParams
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(time [s], speed [m/s]) at ``distance_m`` ahead of a car at (t0, v0) that brakes at
    a_min to v_min and then crawls at v_min: the latest it can be there."""
    x = np.maximum(np.asarray(distance_m, dtype=float), 0.0)
    a = abs(road.a_min_mps2)
    v_min = road.v_min_mps
    v0 = max(float(v0_mps), v_min)
    d_brake = (v0**2 - v_min**2) / (2.0 * a)
    braking = x <= d_brake
    v = np.where(braking, np.sqrt(np.maximum(v0**2 - 2.0 * a * np.minimum(x, d_brake), 0.0)),
                 v_min)
    v = np.maximum(v, v_min)
    t = np.where(braking, t0_s + (v0 - v) / a,
                 t0_s + (v0 - v_min) / a + (x - d_brake) / v_min)
    return t, v


def overdue_s(track, t_s: float) -> float | None:
    """How long the predecessor's next plan is overdue at ``t_s`` (negative: not due yet).

    None when nothing of it is known or it is known to have exited or vanished (its last plan
    is then final, and the vanished rule of ``neighbours`` applies).
    """
    if not track.plans or track.exited or track.vanished_at_s is not None:
        return None
    plan = track.plans[-1]
    if plan.status == STATUS_EXIT:
        return None
    due = plan.pred_t[1] if len(plan.pred_t) > 1 else plan.t
    return t_s - float(due)


def is_stale(track, t_s: float, params: Params) -> bool:
    """Whether ``track``'s plan is stale at ``t_s`` (its braking envelope may have to bind)."""
    if params.safety.stale_rule == "off":
        return False
    over = overdue_s(track, t_s)
    return over is not None and over > params.safety.max_overdue_s


def stop_point_m(track, params: Params) -> float:
    """Where a stale predecessor comes to rest at the latest on its braking envelope [m]
    (from its last known state; v_min counts as rest)."""
    road = params.road
    plan = track.plans[-1]
    v0 = max(float(plan.v), road.v_min_mps)
    return (len(track.plans) - 1) * road.ds_m + (v0**2 - road.v_min_mps**2) / (
        2.0 * abs(road.a_min_mps2))


def can_still_stop(position_m: float, speed_mps: float, obstacle_m: float,
                   params: Params) -> bool:
    """Whether a CAV at ``position_m`` and ``speed_mps`` can take its next grid step at any
    speed its plan may choose (up to a_max) and still stop (v_min) one grid step short of
    ``obstacle_m`` by braking at a_min: then the envelope need not bind yet."""
    road = params.road
    v1 = min(math.sqrt(speed_mps**2 + 2.0 * road.a_max_mps2 * road.ds_m), road.v_max_mps)
    brake_m = max(0.0, v1**2 - road.v_min_mps**2) / (2.0 * abs(road.a_min_mps2))
    return position_m + road.ds_m + brake_m + road.ds_m <= obstacle_m


def apply_envelope(track, positions: np.ndarray, t: np.ndarray, v: np.ndarray,
                   params: Params) -> tuple[np.ndarray, np.ndarray]:
    """``t``, ``v`` at ``positions`` with every position ahead of the last known one replaced
    by the braking envelope of the last known state (never earlier than the plan said)."""
    road = params.road
    plan = track.plans[-1]
    kbar = len(track.plans) - 1
    n = np.asarray(positions, dtype=int)
    ahead = n > kbar
    if not ahead.any():
        return t, v
    dist_m = (n[ahead] - kbar) * road.ds_m
    t_env, v_env = braking_envelope(plan.t, plan.v, dist_m, road)
    # past its rest point it may stand (a CAV in the safe state holds at rest): never before
    # it is seen again
    rest_m = stop_point_m(track, params) - kbar * road.ds_m
    t_env = np.where(dist_m > rest_m + 1e-9, plan.t + STANDING_S, t_env)
    t = np.array(t, dtype=float)
    v = np.array(v, dtype=float)
    known = np.isfinite(t[ahead])
    t[ahead] = np.where(known, np.maximum(t[ahead], t_env), t_env)
    v[ahead] = np.where(known, np.minimum(v[ahead], v_env), v_env)
    return t, v
