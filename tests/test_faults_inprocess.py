"""Faults in a deterministic in-process run: a CAV that stops publishing, a lossy, late channel.

Every run is the real coordinator and agents over the in-memory bus; the checks are the one
assessment. Event-triggered throughout (the scheduler advances an agent once its information
is complete); nothing waits on the wall clock.
"""

import pytest

from signalfree.common.channel import ChannelParams
from signalfree.common.params import Params
from signalfree.common.scenario import generate
from signalfree.launch.analysis.assessment import assess
from signalfree.launch.inprocess import run_inprocess

P = Params()
SC = generate(8, 700, 3, "mixed", P.road, P.body)


def applied(result):
    return {vid: [(m.k, m.t, m.v, m.pred_t, m.pred_E, m.status, m.used) for m in ms]
            for vid, ms in result.plans.items()}


@pytest.fixture(scope="module")
def fault_free():
    return run_inprocess(SC, P)


def lane_leader():
    """A CAV with a follower in its lane (the follower depends on it)."""
    by_order = sorted(SC.vehicles, key=lambda v: v.admit_s)
    for i, v in enumerate(by_order):
        if any(w.direction == v.direction for w in by_order[i + 1:]):
            return v.vid
    raise AssertionError("no lane pair in the scenario")


def test_a_perfect_channel_changes_nothing(fault_free):
    again = run_inprocess(SC, P, network=ChannelParams(seed=11))
    assert applied(again) == applied(fault_free)


@pytest.mark.parametrize("k", [pytest.param(20, marks=pytest.mark.slow), 60,
                               pytest.param(77, marks=pytest.mark.slow)])
# before, near and inside the merging zone
def test_a_predecessor_that_stops_publishing_leaves_the_survivors_safe(fault_free, k):
    victim = lane_leader()
    result = run_inprocess(SC, P, kills={victim: k})
    assert result.killed == {victim: k}
    a = assess(result.plans, P, scenario=SC)
    assert a.verdict.violations == []
    assert a.incomplete == (victim,)
    assert set(a.travel) == {v.vid for v in SC.vehicles} - {victim}  # every survivor exits


@pytest.mark.slow
def test_loss_in_bursts_and_delay_cost_time_but_not_safety(fault_free):
    net = ChannelParams(loss=0.3, burst_len_msgs=3.0, delay_ms=300.0, jitter_ms=50.0, seed=5)
    result = run_inprocess(SC, P, network=net)
    a = assess(result.plans, P, scenario=SC)
    assert a.verdict.violations == []
    assert a.incomplete == () and len(a.travel) == len(SC.vehicles)
    base = assess(fault_free.plans, P, scenario=SC)
    assert a.mean_travel_time_s >= base.mean_travel_time_s - 1e-9
    assert applied(result) != applied(fault_free)  # the channel did act
    again = run_inprocess(SC, P, network=net)
    assert applied(again) == applied(result)  # and a seed reproduces it


def test_the_order_audit_uses_the_coordinators_assignments(fault_free):
    plans = fault_free.plans
    order = {vid: ms[0].order for vid, ms in plans.items()}
    assert assess(plans, P, scenario=SC, assigned_orders=order).ok
    first, second = sorted(order, key=order.get)[:2]
    swapped = {**order, first: order[second], second: order[first]}
    a = assess(plans, P, scenario=SC, assigned_orders=swapped)
    assert {f.vid for f in a.verdict.violations if f.kind == "order_mismatch"} == \
        {first, second}


SMALL = generate(6, 700, 3, "mixed", P.road, P.body)


def test_30_percent_bursty_loss_with_300_ms_delay_is_safe_and_every_cav_completes():
    net = ChannelParams(loss=0.3, burst_len_msgs=3.0, delay_ms=300.0, jitter_ms=60.0, seed=1)
    result = run_inprocess(SMALL, P, network=net)
    a = assess(result.plans, P, scenario=SMALL)
    assert a.verdict.violations == []
    assert a.incomplete == () and len(a.travel) == len(SMALL.vehicles)
    assert sum(c["lost"] for c in result.channel_counts.values()) > 0  # the channel did act
    assert sum(result.safe_state_steps.values()) > 0  # and the safe state was needed


@pytest.mark.slow
@pytest.mark.parametrize("loss", [0.5, 0.7])
def test_beyond_30_percent_cavs_stop_rather_than_collide(loss):
    net = ChannelParams(loss=loss, burst_len_msgs=3.0, delay_ms=300.0, jitter_ms=60.0, seed=2)
    result = run_inprocess(SC, P, network=net)
    a = assess(result.plans, P, scenario=SC)
    assert a.verdict.violations == []
    assert sum(result.held_s.values()) > 0  # some stood still to wait for what they missed


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_seeded_campaign_of_random_kills_leaves_the_survivors_safe(seed):
    import random

    rng = random.Random(seed)
    vids = [v.vid for v in SMALL.vehicles]
    kills = {v: rng.randint(0, P.road.exit_step - 1)
             for v in rng.sample(vids, rng.randint(1, 3))}
    result = run_inprocess(SMALL, P, kills=kills)
    a = assess(result.plans, P, scenario=SMALL)
    assert a.verdict.violations == []
    assert set(a.incomplete) == set(result.killed) == set(kills)
    assert set(a.travel) == set(vids) - set(kills)  # every survivor completes


def test_a_vanished_cav_hands_on_a_predecessor_the_scheduler_has_already_finished():
    # v06 dies at k=3; its leader v05 has run its whole trip in the scheduler by then, but is
    # still on the road at v06's sim time: v07 (opposite to v05) must inherit it, so the book
    # keeps v05 while a dependent of it may still vanish (a 50-run campaign found this case)
    kills = {"v06": 3, "v01": 45, "v08": 71}
    result = run_inprocess(SC, P, kills=kills)
    a = assess(result.plans, P, scenario=SC)
    assert a.verdict.violations == []
    assert any(vid == "v05" for vid, _ in result.plans["v07"][70].used)
