"""The channel model at the bus seam (common/channel.py): statistics, modes, bad values."""

import pytest

from signalfree.common.bus import InMemoryBus
from signalfree.common.channel import (
    MAX_COPIES,
    PRESETS,
    ChannelBus,
    ChannelParams,
    LossChain,
    subscribe_timed,
)
from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.messages import AssignMessage, EventMessage, PlanMessage
import random


def fates(params, n=20000):
    chain = LossChain(params, random.Random(params.seed))
    return [chain.lost() for _ in range(n)]


def bursts(lost):
    out, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            out.append(run)
            run = 0
    return out


def test_independent_loss_has_the_seeded_rate_and_no_memory():
    lost = fates(ChannelParams(loss=0.2, loss_model="independent", seed=4))
    assert abs(sum(lost) / len(lost) - 0.2) < 0.01
    b = bursts(lost)
    assert abs(sum(b) / len(b) - 1 / 0.8) < 0.05  # geometric: mean 1/(1-p)


@pytest.mark.parametrize("burst", [1.0, 3.0, 6.0])
def test_gilbert_elliott_loss_has_the_rate_and_the_mean_burst_length(burst):
    lost = fates(ChannelParams(loss=0.3, burst_len_msgs=burst, seed=9), n=60000)
    assert abs(sum(lost) / len(lost) - 0.3) < 0.015
    b = bursts(lost)
    assert abs(sum(b) / len(b) - burst) < 0.06 * burst


def test_a_seed_gives_the_same_fates_and_another_seed_others():
    a = fates(ChannelParams(loss=0.3, seed=1), 500)
    assert a == fates(ChannelParams(loss=0.3, seed=1), 500)
    assert a != fates(ChannelParams(loss=0.3, seed=2), 500)


def plan(vid, k, t, status="optimal"):
    return PlanMessage(vid=vid, order=1, direction="N", vtype="cv", k=k, t=t, v=10.0,
                       fuel_g=0.0, elec_J=0.0, soc=None, pred_t=(t,), pred_E=(6e4,),
                       solve_ms=0.0, status=status, pid=1)


def test_sim_mode_hands_every_message_with_its_fate_per_sender_stream():
    net = ChannelParams(loss=0.5, loss_model="independent", delay_ms=100, jitter_ms=20,
                        seed=3)
    got = {}
    with InMemoryBus() as bus:
        ch = ChannelBus(bus, net, receiver="v09", mode="sim")
        subscribe_timed(ch, "sf/r/relay/v09", lambda k, p, d: got.setdefault(
            PlanMessage.decode(p).vid, []).append(d))
        for k in range(200):  # two senders interleaved: each keeps its own stream
            bus.publish("sf/r/relay/v09", plan("v01", k, 0.2 * k).encode())
            bus.publish("sf/r/relay/v09", plan("v02", k, 0.2 * k).encode())
        bus.publish("sf/r/relay/v09", plan("v01", 200, 40.0, status="exit").encode())
    alone = []
    with InMemoryBus() as bus:
        ch = ChannelBus(bus, net, receiver="v09", mode="sim")
        subscribe_timed(ch, "sf/r/relay/v09", lambda k, p, d: alone.append(d))
        for k in range(200):
            bus.publish("sf/r/relay/v09", plan("v01", k, 0.2 * k).encode())
    assert got["v01"][:200] == alone  # the interleaving of v02 changes nothing for v01
    assert len(got["v01"]) == 201 and len(got["v02"]) == 200  # lost ones come as None
    delivered = [d for d in got["v02"] if d is not None]
    assert 70 < len(delivered) < 130
    assert all(0.08 - 1e-12 <= d <= 0.12 + 1e-12 for d in delivered)
    assert got["v01"][-1] is not None  # an exit plan is never lost


def test_a_perfect_channel_delivers_everything_at_once_with_delay_zero():
    got = []
    with InMemoryBus() as bus:
        ch = ChannelBus(bus, ChannelParams(), receiver="v01")
        subscribe_timed(ch, "a/b", lambda k, p, d: got.append(d))
        for _ in range(5):
            bus.publish("a/b", b"x")
    assert got == [0.0] * 5 and ch.counts == {"delivered": 0, "lost": 0}  # no draw at all


def test_wall_mode_drops_the_lost_and_delivers_the_rest_by_the_timer():
    timers = []
    got = []
    net = ChannelParams(loss=0.4, loss_model="independent", delay_ms=200, seed=5)
    with InMemoryBus() as bus:
        ch = ChannelBus(bus, net, receiver="v01", mode="wall", speedup=2.0,
                        timer=lambda s, fn: timers.append((s, fn)) or _Call())
        ch.subscribe("a/b", lambda k, p: got.append(p))
        for i in range(50):
            bus.publish("a/b", bytes([i]))
        assert got == []  # nothing before its time
        assert {s for s, _ in timers} == {0.1}  # 200 ms of sim time at 2x
        for _, fn in timers:
            fn()
    assert len(got) == ch.counts["delivered"] == len(timers)
    assert ch.counts["lost"] == 50 - len(got) > 0


class _Call:
    def cancel(self):
        pass


def test_reliable_messages_are_repeated_until_a_copy_gets_through():
    got = []
    with InMemoryBus() as bus:
        ch = ChannelBus(bus, ChannelParams(loss=1.0, retry_ms=50.0), receiver="v02",
                        mode="sim")
        subscribe_timed(ch, "r", lambda k, p, d: got.append(d))
        bus.publish("r", EventMessage("vanished", "v01", 3.0, "coordinator").encode())
        bus.publish("r", plan("v01", 0, 0.0).encode())
    # a link that loses everything: the event's last copy gets through, the plan is lost
    assert got == [pytest.approx((MAX_COPIES - 1) * 0.05), None]


def test_a_lost_copy_of_an_assignment_costs_one_retry_interval():
    net = ChannelParams(loss=0.5, loss_model="independent", delay_ms=40.0, retry_ms=100.0,
                        seed=2)
    got = []
    with InMemoryBus() as bus:
        ch = ChannelBus(bus, net, receiver="v01", mode="sim")
        subscribe_timed(ch, "a", lambda k, p, d: got.append(d))
        for _ in range(200):
            bus.publish("a", AssignMessage("v01", 1, "N", 0.0, None, None, None).encode())
    assert None not in got  # never lost
    retries = [round((d - 0.04) / 0.1) for d in got]
    assert all(abs(d - 0.04 - 0.1 * r) < 1e-9 for d, r in zip(got, retries))
    assert 60 < sum(r > 0 for r in retries) < 140  # about half needed a repeat
    assert ch.counts["retried"] == sum(retries) and ch.counts["lost"] == 0


@pytest.mark.parametrize("table, needle", [
    ({"loss": 1.5}, "loss must lie in"), ({"loss": -0.1}, "loss must lie in"),
    ({"delay_ms": -1}, "delay_ms must be >= 0"), ({"jitter_ms": -2}, "jitter_ms"),
    ({"burst_len_msgs": 0.5}, "burst_len_msgs"), ({"loss": 0.8}, "too high for bursts"),
    ({"loss_model": "fancy"}, "loss_model"), ({"preset": "moon"}, "preset"),
    ({"loss": True}, "finite number"), ({"seed": -1}, "seed"),
])
def test_bad_network_tables_are_one_clear_error(table, needle):
    with pytest.raises(ConfigError, match=needle):
        ChannelParams.from_dict(table)


def test_unknown_network_keys_are_refused_and_presets_can_be_overridden():
    with pytest.raises(UnknownKeyError, match="lossy"):
        ChannelParams.from_dict({"lossy": 0.1})
    net = ChannelParams.from_dict({"preset": "realistic", "delay_ms": 10})
    assert net.loss == PRESETS["realistic"].loss and net.delay_ms == 10
    assert PRESETS["realistic"].delay_ms + PRESETS["realistic"].jitter_ms <= 100  # the budget
