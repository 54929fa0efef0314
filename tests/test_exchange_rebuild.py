"""A restarted coordinator's books rebuilt from the agents' rejoins (ExchangeBook.rejoin)."""

from __future__ import annotations

from test_exchange import announce, plan, record

from signalfree.common.messages import PlanMessage, RejoinMessage, decode_message
from signalfree.coordinator.exchange import ExchangeBook

ROSTER = [("v1", 0.0), ("v2", 1.0), ("v3", 2.0), ("v4", 3.0)]
DIRS = {"v1": "N", "v2": "N", "v3": "E", "v4": "N"}


def before_the_crash():
    """The old book: v1..v3 assigned (v2 behind v1, v3 with v2 lateral), some plans; and the
    plans each agent has (its own, including those made while no coordinator was there)."""
    book = ExchangeBook(ROSTER)
    for vid, t in ROSTER[:3]:
        book.announce(announce(vid, DIRS[vid], t))
    own = {"v1": [plan(book, "v1", k) for k in range(7)],  # k 5, 6: during the outage
           "v2": [plan(book, "v2", k) for k in range(4)],  # k 3: during the outage
           "v3": [plan(book, "v3", k) for k in range(2)]}
    relayed = {}
    for p in own["v1"][:5] + own["v2"][:3] + own["v3"]:
        for target in record(book, p).targets:
            relayed.setdefault((target, p.vid), []).append(p)
    return book, own, relayed


def rejoin(book, vid, own, relayed) -> list[RejoinMessage]:
    a = book.assignment(vid)
    sources = [x for x in (a.leader, a.lateral, a.opposite) if x]
    sets = [(vid, own[vid])] + [(x, relayed.get((vid, x), [])) for x in sources]
    return [RejoinMessage(vid=vid, vtype="bev", direction=a.direction, t=a.t, v=5.0, pid=100,
                          order=a.order, leader=a.leader, lateral=a.lateral,
                          opposite=a.opposite, inherited=(), part=i, parts=len(sets),
                          source=src, plans=tuple(p.encode() for p in plans))
            for i, (src, plans) in enumerate(sets)]


def feed(book, parts):
    relays, assigned = [], []
    for part in parts:
        d = book.rejoin(part)
        assert d.dropped is None, d.detail
        relays += [(t, decode_message(p)) for t, p in d.relays]
        assigned += d.assigned
    return relays, assigned


def test_rejoins_restore_the_order_and_send_each_dependent_what_it_lacks():
    old, own, relayed = before_the_crash()
    new = ExchangeBook(ROSTER, rebuilding=True)
    relays, assigned = [], []
    for vid in ("v3", "v2", "v1"):  # any order: the cache of v2 comes before v1's own rejoin
        r, a = feed(new, rejoin(old, vid, own, relayed))
        relays += r
        assigned += a
    assert assigned == []
    assert new.crossing_order() == ("v1", "v2", "v3")
    for vid in ("v1", "v2", "v3"):
        assert new.assignment(vid) == old.assignment(vid)
        assert new.rejoined(vid)
    # the plans made while no coordinator relayed, to the dependents that lack them, in order
    assert [(t, m.vid, m.k) for t, m in relays] == [("v3", "v2", 3), ("v2", "v1", 5),
                                                    ("v2", "v1", 6)]
    # from now on as any book: the next plan goes to every dependent
    assert record(new, plan(new, "v1", 7)).targets == ("v2",)
    # and the next CAV gets what an uninterrupted book would give it
    d = new.announce(announce("v4", "N", 3.0))
    expected = old.announce(announce("v4", "N", 3.0)).assigned
    assert d.assigned == expected and expected[0].order == 4


def test_a_live_cav_known_only_from_a_cache_holds_back_the_next_assignment():
    old, own, relayed = before_the_crash()
    new = ExchangeBook(ROSTER, rebuilding=True)
    feed(new, rejoin(old, "v2", own, relayed))  # v1 known from v2's cache only (k 0..4)
    feed(new, rejoin(old, "v3", own, relayed))
    assert new.announce(announce("v4", "N", 3.0)).assigned == ()  # v1 is not rebuilt yet
    relays, assigned = feed(new, rejoin(old, "v1", own, relayed))
    assert [a.vid for a in assigned] == ["v4"]
    history = [PlanMessage.decode(p).k for p in new.history("v2")]
    assert history == [0, 1, 2, 3]  # v4's replay of its leader v2 is complete


def test_a_cav_that_finished_before_the_restart_is_skipped_and_orders_stay_unique():
    old, own, relayed = before_the_crash()
    # nobody is left to rejoin
    new = ExchangeBook(ROSTER, finished=("v1", "v2", "v3"), rebuilding=True)
    d = new.announce(announce("v4", "N", 3.0))
    assert [(a.vid, a.order) for a in d.assigned] == [("v4", 4)]


def test_an_exited_cav_is_kept_until_its_last_dependent_has_rejoined():
    """Three CAVs in one lane. v1 exits while no coordinator relays; its own rejoin (with the
    exit plan) comes first, then v3's (which makes v1 no lane's last), then v2's, which
    lacks v1's last plans."""
    book = ExchangeBook(ROSTER)
    for vid, t in ROSTER[:3]:
        book.announce(announce(vid, "N", t))
    own = {"v1": [plan(book, "v1", k) for k in range(7)]
           + [plan(book, "v1", 7, status="exit")],
           "v2": [plan(book, "v2", k) for k in range(3)],
           "v3": [plan(book, "v3", k) for k in range(2)]}
    relayed = {}
    for p in own["v1"][:5] + own["v2"] + own["v3"]:
        for target in record(book, p).targets:
            relayed.setdefault((target, p.vid), []).append(p)
    for rebuilding, lacks in ((False, []), (True, [5, 6, 7])):
        new = ExchangeBook(ROSTER, rebuilding=rebuilding)
        feed(new, rejoin(book, "v1", own, relayed))
        feed(new, rejoin(book, "v3", own, relayed))
        relays, _ = feed(new, rejoin(book, "v2", own, relayed))
        assert [m.k for t, m in relays if (t, m.vid) == ("v2", "v1")] == lacks
    new.end_rebuild()
    record(new, plan(new, "v2", 3))
    # kept while v2, its dependent, may still vanish (v2's dependents would inherit v1) ...
    assert "v1" in new
    record(new, plan(new, "v2", 4, status="exit"))
    record(new, plan(new, "v3", 2))  # the book collects first thing on a change
    assert "v1" not in new  # ... and forgotten once no dependent of it may
