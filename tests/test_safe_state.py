"""The safe-state rule on hand-made predecessor plans (vehicle_agent/safe_state.py)."""

import math

import numpy as np
import pytest

from signalfree.common.errors import ConfigError
from signalfree.common.messages import PlanMessage
from signalfree.common.params import Params
from signalfree.common.plant import VehicleState
from signalfree.vehicle_agent.neighbours import PredecessorTrack, build_bounds
from signalfree.vehicle_agent.safe_state import STANDING_S, braking_envelope, can_still_stop

P = Params()
ROAD = P.road
MASS = P.body.mass_kg
V = 10.0  # [m/s] every hand-made CAV drives at this speed
DT = ROAD.ds_m / V  # [s] one grid step


def plan(vid, k, t0=0.0):
    """The plan of step k of a CAV at constant speed V from position 0 at t0."""
    n = ROAD.horizon_steps + 1
    return PlanMessage(vid=vid, order=1, direction="N", vtype="cv", k=k, t=t0 + k * DT, v=V,
                       fuel_g=0.0, elec_J=0.0, soc=None,
                       pred_t=tuple(t0 + (k + j) * DT for j in range(n)),
                       pred_E=(0.5 * MASS * V**2,) * n, solve_ms=0.0, status="optimal", pid=1)


def state(k, t):
    return VehicleState(k=k, t_s=t, energy_j=0.5 * MASS * V**2, fuel_g=0.0, elec_j=0.0,
                        soc=None)


def leader_track(ks, arrival=None, params=P):
    tr = PredecessorTrack("v01", params)
    for k in ks:
        assert tr.add(plan("v01", k), None if arrival is None else arrival(k))
    return tr


def test_the_braking_envelope_brakes_at_a_min_then_crawls_at_v_min():
    x = np.array([0.0, 5.0, 100.0])
    t, v = braking_envelope(3.0, V, x, ROAD)
    a = abs(ROAD.a_min_mps2)
    assert t[0] == 3.0 and v[0] == V
    assert v[1] == pytest.approx(math.sqrt(V**2 - 2 * a * 5.0))
    d_brake = (V**2 - ROAD.v_min_mps**2) / (2 * a)
    assert v[2] == ROAD.v_min_mps
    assert t[2] == pytest.approx(3.0 + (V - ROAD.v_min_mps) / a + (100 - d_brake) / ROAD.v_min_mps)


def test_a_fresh_leader_gives_the_bounds_of_its_plan():
    tr = leader_track(range(30))
    me = state(20, 20 * DT + 1.5)  # 1.5 s behind; the leader's plan k=27 is current
    b = build_bounds(me, P, leader=tr, lateral=None, opposite=None)
    assert b.stale == ()
    n = me.k + 1 + np.arange(ROAD.horizon_steps)
    np.testing.assert_allclose(b.bounds.rear_t_s[n <= ROAD.exit_step],
                               (n * DT)[n <= ROAD.exit_step])


def test_a_stale_leader_gives_its_braking_envelope_beyond_its_last_known_position():
    # the leader's plans after k = 10 were lost: at t = 12.6 s the follower knows k <= 10 only
    tr = leader_track(range(30), arrival=lambda k: k * DT if k <= 10 else math.inf)
    me = state(0, 10 * DT + 0.8)  # k=11 was due at 2.2 s: overdue 0.6 s > 0.5 s
    at_once = P.replace(safety={"stale_rule": "envelope"})  # not deferred while it can stop
    b = build_bounds(me, at_once, leader=tr, lateral=None, opposite=None)
    assert b.stale == ("v01",)
    n = me.k + 1 + np.arange(ROAD.horizon_steps)
    t_env, v_env = braking_envelope(10 * DT, V, (n - 10) * ROAD.ds_m, ROAD)
    ahead = n > 10
    # up to its rest point the envelope brakes at a_min; past it the leader may stand (a CAV
    # in the safe state holds at rest): never before it is seen again
    rest = ahead & ((n - 10) * ROAD.ds_m <= (V**2 - ROAD.v_min_mps**2) / (2 * abs(ROAD.a_min_mps2)))
    standing = ahead & ~rest
    assert rest.any() and standing.any()
    np.testing.assert_allclose(b.bounds.rear_t_s[rest], t_env[rest])
    np.testing.assert_allclose(b.bounds.rear_t_s[standing], 10 * DT + STANDING_S)
    np.testing.assert_allclose(b.bounds.rear_v_mps[ahead], v_env[ahead])
    np.testing.assert_allclose(b.bounds.rear_t_s[~ahead], (n * DT)[~ahead])  # its past stays


def test_before_the_threshold_the_late_plan_is_trusted_and_the_rule_can_be_turned_off():
    tr = leader_track(range(30), arrival=lambda k: k * DT if k <= 10 else math.inf)
    fresh = build_bounds(state(0, 10 * DT + 0.6), P, leader=tr, lateral=None, opposite=None)
    assert fresh.stale == ()  # overdue 0.4 s: within safety.max_overdue_s
    off = P.replace(safety={"stale_rule": "off"})
    late = build_bounds(state(0, 10 * DT + 0.8), off, leader=tr, lateral=None, opposite=None)
    assert late.stale == ()


def test_stop_ready_defers_the_envelope_while_the_follower_can_still_stop():
    tr = leader_track(range(60), arrival=lambda k: k * DT if k <= 50 else math.inf)
    t = 50 * DT + 0.8
    far = build_bounds(state(5, t), P, leader=tr, lateral=None, opposite=None)
    assert far.stale == ()  # 90 m behind the leader's rest point: no need to brake yet
    near = build_bounds(state(48, t), P, leader=tr, lateral=None, opposite=None)
    assert near.stale == ("v01",)
    assert can_still_stop(0.0, V, 100.0, P) and not can_still_stop(0.0, V, 10.0, P)


def test_a_stale_lateral_predecessor_keeps_the_merging_zone_until_its_exit_is_seen():
    lateral = PredecessorTrack("v05", P)
    for k in range(60):
        lateral.add(plan("v05", k), k * DT if k <= 40 else math.inf)
    me = state(70, 40 * DT + 0.8)  # 10 m before the merging zone: it must stop before it
    b = build_bounds(me, P, leader=None, lateral=lateral, opposite=None)
    assert b.stale == ("v05",)
    # its exit is past the rest point of its envelope: it may stand, so stop before the zone
    assert b.bounds.lateral_exit_t_s == pytest.approx(40 * DT + STANDING_S)


def test_a_delayed_plan_is_unknown_before_it_arrives():
    tr = leader_track(range(30), arrival=lambda k: k * DT + 0.3)
    view = tr.known_at(10 * DT + 0.1)
    assert view.plans[-1].k == 9  # k = 10, published at 2.0 s, arrives at 2.3 s
    assert tr.known_at(10 * DT + 0.3).plans[-1].k == 10


def test_a_hole_before_the_last_known_plan_is_filled_conservatively():
    tr = leader_track(range(6), arrival=lambda k: math.inf if k == 3 else k * DT)
    view = tr.known_at(10.0)
    assert [p.k for p in view.plans] == [0, 1, 2, 3, 4, 5]
    assert view.plans[3].t == 4 * DT  # the time of the next known plan: it had passed


def test_on_a_perfect_channel_the_track_is_its_own_view():
    tr = leader_track(range(5))
    assert tr.known_at(0.0) is tr


def test_safety_settings_are_checked():
    with pytest.raises(ConfigError, match="stale_rule"):
        P.replace(safety={"stale_rule": "hope"})
    with pytest.raises(ConfigError, match="max_overdue_s"):
        P.replace(safety={"max_overdue_s": 0.0})


def lateral_track(ks, arrival):
    tr = PredecessorTrack("v05", P)
    for k in ks:
        assert tr.add(plan("v05", k), arrival(k))
    return tr


def test_a_lateral_predecessor_never_seen_keeps_the_merging_zone():
    # named by the assignment, its first plans still on their way (or its entry held)
    unseen = lateral_track(range(3), arrival=lambda k: 50.0 + k)
    t = 10.0
    far = build_bounds(state(10, t), P, leader=None, lateral=unseen, opposite=None)
    assert far.stale == () and far.bounds.lateral_exit_t_s is None  # it can still stop
    near = build_bounds(state(70, t), P, leader=None, lateral=unseen, opposite=None)
    assert near.stale == ("v05",) and near.assumed == ("v05",)
    assert near.bounds.lateral_exit_t_s == pytest.approx(t + STANDING_S)


def test_on_late_information_a_plan_is_no_promise_until_the_fact_is_seen():
    # every plan 0.3 s late (fresh: nothing overdue by 0.5 s), its exit not yet seen
    late = lateral_track(range(60), arrival=lambda k: k * DT + 0.3)
    me = state(70, 40 * DT + 0.3)
    b = build_bounds(me, P, leader=None, lateral=late, opposite=None)
    assert b.late and b.stale == ("v05",)  # at its last point to stop: the envelope binds
    assert b.bounds.lateral_exit_t_s > 100.0
    far = build_bounds(state(40, 40 * DT + 0.3), P, leader=None, lateral=late, opposite=None)
    assert far.stale == () and far.bounds.lateral_exit_t_s == pytest.approx(ROAD.exit_step * DT)
    # on a perfect channel the same plan is a promise (the paper's Assumption 1)
    perfect = lateral_track(range(60), arrival=lambda k: None)
    b = build_bounds(me, P, leader=None, lateral=perfect, opposite=None)
    assert not b.late and b.stale == ()
    assert b.bounds.lateral_exit_t_s == pytest.approx(ROAD.exit_step * DT)


def test_once_its_exit_is_seen_the_lateral_predecessor_binds_by_its_record():
    seen = lateral_track(range(ROAD.exit_step + 1), arrival=lambda k: k * DT + 0.3)
    me = state(70, ROAD.exit_step * DT + 0.3)
    b = build_bounds(me, P, leader=None, lateral=seen, opposite=None)
    assert b.stale == () and b.bounds.lateral_exit_t_s == pytest.approx(ROAD.exit_step * DT)


def test_an_opposite_predecessor_must_be_seen_to_enter():
    late = lateral_track(range(60), arrival=lambda k: k * DT + 0.3)
    b = build_bounds(state(70, 40 * DT + 0.3), P, leader=None, lateral=None, opposite=late)
    assert b.stale == ("v05",) and b.bounds.opposite_entry_t_s > 100.0
    entered = lateral_track(range(ROAD.entry_step + 1), arrival=lambda k: k * DT + 0.3)
    b = build_bounds(state(70, ROAD.entry_step * DT + 0.3), P, leader=None, lateral=None,
                     opposite=entered)
    assert b.stale == () and b.bounds.opposite_entry_t_s == pytest.approx(ROAD.entry_step * DT)
