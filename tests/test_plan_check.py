"""The coordinator's plan checks (coordinator/plan_check.py): what no genuine sender makes."""

from __future__ import annotations

import math

import pytest

from signalfree.common.params import Params
from signalfree.common.vocabulary import DropReason
from signalfree.coordinator.exchange import ExchangeBook
from signalfree.coordinator.plan_check import PlanLimits, check_plan
from signalfree.common.messages import AnnounceMessage, PlanMessage

P = Params()
LIMITS = PlanLimits.of(P)


def plan(k: int = 3, t: float = 1.0, **over) -> PlanMessage:
    fields = dict(vid="v1", order=1, direction="N", vtype="cv", k=k, t=t, v=10.0, fuel_g=1.0,
                  elec_J=0.0, soc=None, pred_t=(t, t + 0.2, t + 0.4),
                  pred_E=(6e4, 6e4, 6e4), solve_ms=1.0, status="optimal", pid=1)
    fields.update(over)
    return PlanMessage(**fields)


def test_a_genuine_plan_passes():
    assert check_plan(plan(), plan(k=2, t=0.8, fuel_g=0.9), vtype="cv", limits=LIMITS) == (
        None, "")


@pytest.mark.parametrize("over, reason", [
    ({"v": math.nan}, DropReason.PLAN_NOT_FINITE),
    ({"pred_E": (6e4, math.inf, 6e4)}, DropReason.PLAN_NOT_FINITE),
    ({"fuel_g": -math.inf}, DropReason.PLAN_NOT_FINITE),
    ({"pred_t": (1.0, 1.0, 1.4)}, DropReason.PLAN_TIME_ORDER),
    ({"pred_t": (5.0, 5.2, 5.4)}, DropReason.PLAN_TIME_ORDER),
    ({"v": -1.0}, DropReason.PLAN_SPEED),
    ({"v": 40.0}, DropReason.PLAN_SPEED),
    ({"pred_E": (6e4, 1e7, 6e4)}, DropReason.PLAN_SPEED),
    ({"vtype": "bev", "soc": 0.5}, DropReason.PLAN_INCONSISTENT),
    ({"k": 10_000}, DropReason.PLAN_INCONSISTENT),
    ({"pred_t": (), "pred_E": ()}, DropReason.PLAN_INCONSISTENT),
])
def test_a_plan_no_genuine_sender_makes_is_refused(over, reason):
    assert check_plan(plan(**over), None, vtype="cv", limits=LIMITS)[0] == reason


@pytest.mark.parametrize("previous, reason", [
    (plan(k=2, t=1.0), DropReason.PLAN_TIME_ORDER),  # time stood still
    (plan(k=2, t=1.5), DropReason.PLAN_TIME_ORDER),  # went back
    (plan(k=2, t=0.8, fuel_g=2.0), DropReason.PLAN_INCONSISTENT),  # fuel came back
    (plan(k=0, t=0.99), DropReason.PLAN_INCONSISTENT),  # 3 steps (6 m) in 10 ms
])
def test_a_plan_must_follow_its_senders_last_one(previous, reason):
    assert check_plan(plan(), previous, vtype="cv", limits=LIMITS)[0] == reason


def test_gaps_in_k_are_allowed():
    assert check_plan(plan(k=9, t=3.0, pred_t=(3.0, 3.2, 3.4)), plan(k=2, t=0.8),
                      limits=LIMITS)[0] is None


def test_the_book_drops_a_refused_plan_and_keeps_relaying_genuine_ones():
    book = ExchangeBook(None, limits=LIMITS)
    book.announce(AnnounceMessage("v1", "cv", "N", 0.0, 10.0, 1))
    first = plan(k=0, t=0.0, fuel_g=0.0, pred_t=(0.0, 0.2, 0.4))
    assert book.record_plan(first, first.encode()).dropped is None
    forged = plan(k=1, t=0.2, v=math.nan)
    assert book.record_plan(forged, forged.encode()).dropped == DropReason.PLAN_NOT_FINITE
    genuine = plan(k=1, t=0.2, pred_t=(0.2, 0.4, 0.6))
    assert book.record_plan(genuine, genuine.encode()).dropped is None
    assert len(book.history("v1")) == 2


def test_a_whole_in_process_run_has_no_refused_plan():
    from signalfree.common.scenario import generate
    from signalfree.launch.inprocess import run_inprocess

    sc = generate(6, 700, 3, "mixed", P.road, P.body)
    result = run_inprocess(sc, P)
    assert result.coordinator["dropped"] == {}
    assert result.denied == {}
    assert all(len(ms) == P.road.exit_step + 1 for ms in result.plans.values())
