"""The exchange rule and the coordinator's bookkeeping, on crafted arrival orders."""

from __future__ import annotations

import logging

import pytest

from signalfree.common.errors import ConfigError
from signalfree.common.messages import (
    DIRECTIONS,
    AnnounceMessage,
    EventMessage,
    PlanMessage,
    decode_message,
)
from signalfree.coordinator import exchange as ex
from signalfree.coordinator.exchange import ExchangeBook, Predecessors


def announce(vid: str, d: str, t: float, pid: int = 100) -> AnnounceMessage:
    return AnnounceMessage(vid=vid, vtype="bev", direction=d, t=t, v=5.0, pid=pid)


def plan(book: ExchangeBook, vid: str, k: int, *, status: str = "optimal", pid: int = 100,
         t: float | None = None) -> PlanMessage:
    a = book.assignment(vid) if book.is_assigned(vid) else None
    return PlanMessage(
        vid=vid, order=a.order if a else 1, direction=a.direction if a else "N", vtype="bev",
        k=k, t=(t := t if t is not None else 0.2 * k), v=5.0, fuel_g=0.0, elec_J=10.0 * k,
        soc=0.6, pred_t=() if status == "exit" else (t, t + 0.4),
        pred_E=() if status == "exit" else (1e4, 1.1e4), solve_ms=1.0, status=status, pid=pid)


def record(book: ExchangeBook, p: PlanMessage) -> ex.RelayDecision:
    return book.record_plan(p, p.encode())


SEQ = "NENSWWE"  # v1..v7
EXPECTED = {  # (h, q, p), worked out by hand
    "v1": (None, None, None),
    "v2": (None, "v1", None),  # E: v1 (N) is perpendicular
    "v3": ("v1", "v2", None),  # N: behind v1; v2 (E) perpendicular; no S yet
    "v4": (None, "v2", "v3"),  # S: first S; last E/W is v2; last N is v3
    "v5": (None, "v4", "v2"),  # W: last N/S is v4 (after v3); last E is v2
    "v6": ("v5", "v4", "v2"),  # W: behind v5
    "v7": ("v2", "v4", "v6"),  # E: behind v2; last N/S v4; last W v6
}


def test_direction_tables_cover_the_message_directions() -> None:
    assert set(ex.OPPOSITE) == set(DIRECTIONS) == set(ex.PERPENDICULAR)
    for d in DIRECTIONS:
        assert ex.OPPOSITE[ex.OPPOSITE[d]] == d
        assert d not in ex.PERPENDICULAR[d] and ex.OPPOSITE[d] not in ex.PERPENDICULAR[d]


def test_predecessors_of_a_hand_worked_sequence() -> None:
    book = ExchangeBook()
    for i, d in enumerate(SEQ, start=1):
        decision = book.announce(announce(f"v{i}", d, float(i)))
        assert decision.ok and len(decision.assigned) == 1
        a = decision.assigned[0]
        assert (a.vid, a.order, a.direction, a.t) == (f"v{i}", i, d, float(i))
        assert (a.leader, a.lateral, a.opposite) == EXPECTED[a.vid]
    for vid, (h, q, p) in EXPECTED.items():
        assert book.predecessors(vid) == Predecessors(h, q, p)
    assert book.dependents("v1") == ["v2", "v3"]  # q of v2, h of v3
    assert book.dependents("v2") == ["v3", "v4", "v5", "v6", "v7"]
    assert book.dependents("v3") == ["v4"]
    assert book.dependents("v4") == ["v5", "v6", "v7"]
    assert book.dependents("v5") == ["v6"]
    assert book.dependents("v6") == ["v7"]
    assert book.dependents("v7") == []
    assert book.crossing_order() == tuple(f"v{i}" for i in range(1, 8))
    assert list(Predecessors("a", None, "c")) == ["a", "c"]


def test_roster_assigns_in_time_order_whatever_the_arrival_order() -> None:
    roster = [(f"v{i}", float(i)) for i in range(1, 8)]
    book = ExchangeBook(roster=list(reversed(roster)))
    assert book.roster == tuple(roster)
    # Announcements arrive v3, v1, v2, v7, v5, v4, v6 in wall-clock time.
    released: dict[str, list[str]] = {}
    for i in (3, 1, 2, 7, 5, 4, 6):
        vid = f"v{i}"
        decision = book.announce(announce(vid, SEQ[i - 1], float(i)))
        assert decision.ok
        released[vid] = [a.vid for a in decision.assigned]
    assert released == {"v3": [], "v1": ["v1"], "v2": ["v2", "v3"], "v7": [], "v5": [],
                        "v4": ["v4", "v5"], "v6": ["v6", "v7"]}
    for vid, preds in EXPECTED.items():  # same result as arrivals in sim-time order
        assert tuple([book.predecessors(vid).h, book.predecessors(vid).q,
                      book.predecessors(vid).p]) == preds
        assert book.assignment(vid).order == int(vid[1:])


def test_roster_waiting_and_pending() -> None:
    book = ExchangeBook(roster=[("a", 0.0), ("b", 1.0), ("c", 2.0)])
    assert book.waiting_for() == ("a",)
    assert book.announce(announce("c", "N", 2.0)).assigned == ()
    assert book.pending() == ("c",)
    assert book.waiting_for() == ("a",)
    assert [x.vid for x in book.announce(announce("a", "E", 0.0)).assigned] == ["a"]
    assert book.waiting_for() == ("b",)
    # A plan from a CAV still waiting for its assignment is dropped.
    p = PlanMessage(vid="c", order=3, direction="N", vtype="bev", k=0, t=2.0, v=5.0,
                    fuel_g=0.0, elec_J=0.0, soc=0.6, pred_t=(), pred_E=(), solve_ms=1.0,
                    status="optimal", pid=100)
    assert record(book, p).dropped == ex.DROP_UNASSIGNED
    assert [x.vid for x in book.announce(announce("b", "S", 1.0)).assigned] == ["b", "c"]
    assert book.pending() == () and book.waiting_for() == ()


def test_roster_ties_are_broken_by_vid_with_a_warning(caplog) -> None:
    with caplog.at_level(logging.WARNING):
        book = ExchangeBook(roster=[("b", 1.0), ("a", 1.0), ("c", 0.5)])
    assert book.roster == (("c", 0.5), ("a", 1.0), ("b", 1.0))
    assert book.notes[ex.NOTE_EQUAL_TIMES] == 1
    assert "Assumption 2" in caplog.text


@pytest.mark.parametrize("roster", [
    [("a", 0.0), ("a", 1.0)],
    [("a/b", 0.0)],
    [("a", float("nan"))],
    [("a", "zero")],
    [("a",)],
])
def test_bad_rosters_are_config_errors(roster) -> None:
    with pytest.raises(ConfigError):
        ExchangeBook(roster=roster)


def test_real_time_mode_assigns_in_receipt_order_and_warns_on_inversions(caplog) -> None:
    book = ExchangeBook()
    book.announce(announce("a", "N", 2.0))
    with caplog.at_level(logging.WARNING):
        late = book.announce(announce("b", "N", 1.0))
        tie = book.announce(announce("c", "E", 1.0))
    assert late.assigned[0].order == 2 and late.notes == (ex.NOTE_TIME_INVERSION,)
    assert tie.assigned[0].order == 3 and tie.notes == (ex.NOTE_EQUAL_TIMES,)
    assert book.notes == {ex.NOTE_TIME_INVERSION: 1, ex.NOTE_EQUAL_TIMES: 1}
    assert "receipt order" in caplog.text


def test_announcement_drops() -> None:
    book = ExchangeBook(roster=[("a", 0.0), ("b", 1.0)])
    assert book.announce(announce("zz", "N", 0.5)).dropped == ex.DROP_NOT_IN_ROSTER
    assert book.announce(announce("a", "N", 0.25)).dropped == ex.DROP_ROSTER_TIME
    assert book.announce(announce("a", "N", 0.0 + 1e-9)).ok  # within roster_tol_s
    other_pid = book.announce(announce("a", "N", 1e-9, pid=999))
    assert other_pid.dropped == ex.DROP_DUPLICATE_ANNOUNCE
    assert book.announce(announce("a", "S", 1e-9)).dropped == ex.DROP_CONFLICTING_ANNOUNCE
    again = book.announce(announce("a", "N", 1e-9))
    assert again.ok and again.assigned == () and again.resend == book.assignment("a")
    assert book.notes[ex.NOTE_REANNOUNCE] == 1
    # Real-time mode: nothing is "not in the roster".
    assert ExchangeBook().announce(announce("zz", "N", 0.5)).ok


def test_plans_are_kept_in_order_and_relayed_to_current_dependents() -> None:
    book = ExchangeBook()
    for i, d in enumerate("NEN", start=1):  # v1 is q of v2 and h of v3
        book.announce(announce(f"v{i}", d, float(i)))
    p0, p1 = plan(book, "v1", 0), plan(book, "v1", 1)
    assert record(book, p0).targets == ("v2", "v3")
    assert record(book, p1).targets == ("v2", "v3")
    assert book.history("v1") == [p0.encode(), p1.encode()]
    assert record(book, plan(book, "v3", 0)).targets == ()
    assert book.history("nobody") == [] and book.dependents("nobody") == []


def test_plan_drops() -> None:
    book = ExchangeBook()
    book.announce(announce("a", "N", 0.0, pid=100))
    book.announce(announce("b", "N", 1.0, pid=101))
    assert record(book, plan(book, "zz", 0)).dropped == ex.DROP_UNASSIGNED
    assert record(book, plan(book, "a", 0, pid=555)).dropped == ex.DROP_WRONG_PID
    wrong_order = PlanMessage(**{**plan(book, "a", 0).__dict__, "order": 7})
    assert record(book, wrong_order).dropped == ex.DROP_IDENTITY
    assert record(book, plan(book, "a", -1)).dropped == ex.DROP_OUT_OF_ORDER_K
    assert record(book, plan(book, "a", 0)).ok
    assert record(book, plan(book, "a", 0)).dropped == ex.DROP_DUPLICATE_K
    assert record(book, plan(book, "a", 1)).ok
    assert record(book, plan(book, "a", 0)).dropped == ex.DROP_OUT_OF_ORDER_K
    gap = record(book, plan(book, "a", 3))  # a skipped step is kept, with a note
    assert gap.ok and gap.notes == (ex.NOTE_K_GAP,) and book.notes[ex.NOTE_K_GAP] == 1
    assert len(book.history("a")) == 3


def test_exit_plan_marks_the_cav_left() -> None:
    book = ExchangeBook()
    book.announce(announce("a", "N", 0.0))
    book.announce(announce("b", "N", 1.0))
    record(book, plan(book, "a", 0))
    exit_plan = record(book, plan(book, "a", 1, status="exit"))
    assert exit_plan.left and exit_plan.targets == ("b",)
    assert book.exited("a")
    assert record(book, plan(book, "a", 2)).dropped == ex.DROP_AFTER_EXIT
    assert book.vanished("a") is None  # a token going after the exit plan is no news
    assert not book.mark_exit("a")


def test_vanished_cav_tells_its_dependents_and_late_ones_too() -> None:
    book = ExchangeBook()
    book.announce(announce("a", "N", 0.0))
    book.announce(announce("b", "E", 1.0))  # q = a
    record(book, plan(book, "a", 0, t=0.0))
    record(book, plan(book, "a", 1, t=0.4))
    gone = book.vanished("a")
    assert gone is not None and gone.targets == ("b",)
    ev = gone.event
    assert isinstance(ev, EventMessage)
    assert (ev.event, ev.vid, ev.t, ev.source) == ("vanished", "a", 0.4, "coordinator")
    assert ev.detail["k"] == 1 and ev.detail["plans"] == 2
    assert decode_message(gone.payload) == ev
    assert book.history("a")[-1] == gone.payload  # a dependent assigned later learns it too
    assert book.vanished("a") is None
    assert record(book, plan(book, "a", 2)).dropped == ex.DROP_AFTER_VANISHED
    c = book.announce(announce("c", "S", 2.0)).assigned[0]  # p = a, assigned after it vanished
    assert c.opposite == "a" and book.history("a")[-1] == gone.payload
    assert book.vanished("unknown") is None


def test_vanished_before_announcing_is_taken_off_the_roster() -> None:
    book = ExchangeBook(roster=[("a", 0.0), ("b", 1.0), ("c", 2.0)])
    assert book.announce(announce("b", "N", 1.0)).assigned == ()
    released = book.vanished_unannounced("a")
    assert released is not None and [x.vid for x in released] == ["b"]
    assert book.assignment("b").order == 1
    assert book.vanished_unannounced("a") is None  # only once
    assert book.vanished_unannounced("b") is None  # announced: use vanished()
    assert book.announce(announce("a", "N", 0.0)).dropped == ex.DROP_NOT_IN_ROSTER
    assert ExchangeBook().vanished_unannounced("a") is None


def test_vanished_while_waiting_for_the_roster() -> None:
    book = ExchangeBook(roster=[("a", 0.0), ("b", 1.0), ("c", 2.0)])
    book.announce(announce("b", "N", 1.0))
    gone = book.vanished("b")
    assert gone is not None and gone.targets == () and gone.event.detail["assigned"] is False
    book.announce(announce("a", "N", 0.0))
    c = book.announce(announce("c", "N", 2.0)).assigned[0]
    assert c.leader == "b" and book.history("b") == [gone.payload]


def test_queries_on_unknown_vids() -> None:
    book = ExchangeBook()
    with pytest.raises(KeyError):
        book.predecessors("x")
    with pytest.raises(KeyError):
        book.assignment("x")
    assert not book.is_assigned("x") and "x" not in book and book.last_sim_time("x") is None
    with pytest.raises(ConfigError):
        ExchangeBook(roster_tol_s=-1.0)


def test_a_vanished_cavs_dependents_inherit_its_predecessors() -> None:
    """The chain of the exchange rule goes on through the vanished CAV (issue 11)."""
    book = ExchangeBook()
    book.announce(announce("a", "N", 0.0))
    book.announce(announce("b", "S", 0.5))  # p = a
    book.announce(announce("x", "N", 1.0))  # h = a, p = b
    book.announce(announce("d", "E", 2.0))  # q = x (the last perpendicular), h = None
    record(book, plan(book, "b", 0, t=0.5))
    gone = book.vanished("x")
    assert gone is not None and gone.targets == ("d",)
    assert gone.event.detail["inherit"] == {"d": [["lateral", "a"], ["lateral", "b"]]}
    assert gone.inherited == (("d", "a"), ("d", "b"))
    assert "d" in book.dependents("a") and "d" in book.dependents("b")
    assert record(book, plan(book, "b", 1, t=0.9)).targets == ("x", "d")
