"""A channel model at the bus seam: loss (independent or bursty), delay and jitter.

:class:`ChannelBus` wraps any :class:`~signalfree.common.bus.Bus` (the in-memory one or Zenoh's)
for one receiving node and applies :class:`ChannelParams` to the messages it receives on the
keys it is told to (``applies``): each message is lost, or delivered after a delay. The default
channel is perfect, and a perfect channel changes nothing (no random draw, delay 0.0), so runs
without a ``[network]`` table stay bit-identical.

Loss models (``loss_model``):

- ``"independent"``: each message is lost with probability ``loss``;
- ``"bursty"`` (the default): a two-state Gilbert–Elliott chain, every message lost in the
  bad state, none in the good one; the chain leaves the bad state with probability
  1/``burst_len_msgs`` per message (mean burst ``burst_len_msgs`` messages, default 3) and
  enters it at the rate that makes the long-run loss ``loss``. Needs
  ``loss <= burst_len_msgs / (burst_len_msgs + 1)`` (or ``loss == 1``).

Delay: ``delay_ms`` plus a uniform jitter in ±``jitter_ms``, clipped at 0 (so reordering can
happen when the jitter exceeds a message interval).

Two modes:

- ``"sim"`` (deterministic runs): delay is in sim time. :meth:`ChannelBus.subscribe_timed`
  hands every message to its handler at once with its fate: ``delay_s`` (it reaches the
  receiver at the sender's sim time + ``delay_s``; the receiver must treat it as unknown before
  then) or None (lost: the receiver may use only the fact that the sender's clock passed the
  message, never its content — what a real receiver gets from its own clock). The results then
  do not depend on process scheduling.
- ``"wall"`` (real-time runs): a lost message is dropped; a delayed one is delivered by a
  timer after ``delay_s / speedup`` wall seconds (``timer`` is injectable for tests).

Every draw is seeded from (``seed``, the receiver, the stream): a stream is one sender's
messages on one key (:func:`message_stream`), whose order the bus preserves, so a seed gives
the same fates whatever the interleaving of senders.

Reliable messages (:func:`is_reliable`): a CAV's exit plan, the events relayed to it (a
predecessor vanished) and its assignments. They are what releases a follower or starts a CAV,
so their sender repeats them every ``retry_ms`` until they are acknowledged (the coordinator
re-sends an assignment when a CAV announces itself again; ``docs/run.md``, "Faults"). The
channel models exactly that: each copy is lost or not on the stream's loss chain, and the
message arrives ``retry_ms`` later for every copy lost (at most ``MAX_COPIES`` copies; at
``loss = 1`` the last gets through), plus its delay. So loss costs them time, never content.

``PRESETS`` holds named channels; ``"realistic"`` follows the V2X requirements of 3GPP
TS 22.185 (V2X basic safety messages: 100 ms maximum latency, 90 % reliability): 10 % loss in
bursts of 3 messages (losses of 802.11p / C-V2X links come in bursts), 50 ± 50 ms delay, so
every delivered message is within the 100 ms budget. Packet delivery falling with distance is
not modelled (the intersection is 320 m across; all CAVs are in range of the relay).

Use::

    net = ChannelParams.from_dict({"loss": 0.1, "delay_ms": 100, "seed": 7})
    bus_v03 = ChannelBus(bus, net, receiver="v03", mode="sim",
                         applies=lambda key: key == keys.relay("v03"))
    subscribe_timed(bus_v03, keys.relay("v03"), lambda key, payload, delay_s: ...)
"""

from __future__ import annotations

import hashlib
import math
import random
import threading
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Mapping

from signalfree.common.bus import Bus, Handle, Handler, KeyHandler, SizeHandler
from signalfree.common.errors import ConfigError, MessageError, UnknownKeyError

TimedHandler = Callable[[str, bytes, "float | None"], None]  # (key, payload, delay_s | None)
LOSS_MODELS = ("bursty", "independent")
CHANNEL_MODES = ("sim", "wall")


@dataclass(frozen=True)
class ChannelParams:
    """One channel; the defaults are a perfect one."""

    loss: float = 0.0  # long-run probability that a message is lost, in [0, 1]
    loss_model: str = "bursty"  # "bursty" (Gilbert–Elliott) or "independent"
    burst_len_msgs: float = 3.0  # mean length of a loss burst [messages], >= 1
    delay_ms: float = 0.0  # [ms] mean delay
    jitter_ms: float = 0.0  # [ms] half-width of the uniform jitter around delay_ms
    seed: int = 0
    retry_ms: float = 100.0  # [ms] a reliable message's sender repeats it this often until acked

    def __post_init__(self) -> None:
        for name in ("loss", "burst_len_msgs", "delay_ms", "jitter_ms", "retry_ms"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ConfigError(f"network.{name} must be a finite number, got {value!r}")
        if not 0.0 <= self.loss <= 1.0:
            raise ConfigError(f"network.loss must lie in [0, 1], got {self.loss}")
        if self.loss_model not in LOSS_MODELS:
            raise ConfigError(f"network.loss_model must be one of {', '.join(LOSS_MODELS)}, "
                              f"got {self.loss_model!r}")
        if self.burst_len_msgs < 1.0:
            raise ConfigError(f"network.burst_len_msgs must be >= 1, got {self.burst_len_msgs}")
        if self.delay_ms < 0:
            raise ConfigError(f"network.delay_ms must be >= 0, got {self.delay_ms}")
        if self.jitter_ms < 0:
            raise ConfigError(f"network.jitter_ms must be >= 0, got {self.jitter_ms}")
        if self.retry_ms <= 0:
            raise ConfigError(f"network.retry_ms must be > 0, got {self.retry_ms}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"network.seed must be an integer >= 0, got {self.seed!r}")
        b = self.burst_len_msgs
        if self.loss_model == "bursty" and self.loss < 1.0 and self.loss > b / (b + 1.0):
            raise ConfigError(f"network.loss {self.loss} is too high for bursts of {b:g} "
                              f"messages (at most {b / (b + 1.0):.3g}, or 1)")

    @property
    def perfect(self) -> bool:
        return self.loss == 0.0 and self.delay_ms == 0.0 and self.jitter_ms == 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str = "[network]") -> ChannelParams:
        """From a ``[network]`` table: ``preset`` (a name of :data:`PRESETS`) and any field."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where} must be a table, got {type(data).__name__}")
        known = ["preset"] + [f.name for f in fields(cls)]
        unknown = [str(k) for k in data if k not in known]
        if unknown:
            raise UnknownKeyError(where, unknown, known)
        values = dict(data)
        base: dict[str, Any] = {}
        if "preset" in values:
            name = values.pop("preset")
            if name not in PRESETS:
                raise ConfigError(f"{where}: preset must be one of {', '.join(PRESETS)}, "
                                  f"got {name!r}")
            base = PRESETS[name].to_dict()
        try:
            return cls(**{**base, **values})
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


PRESETS: Mapping[str, ChannelParams] = {
    "perfect": ChannelParams(),
    # 3GPP TS 22.185: 100 ms latency budget and 90 % reliability for V2X safety messages.
    "realistic": ChannelParams(loss=0.10, loss_model="bursty", burst_len_msgs=3.0,
                               delay_ms=50.0, jitter_ms=50.0),
}


class LossChain:
    """The loss process of one stream: ``lost()`` draws the fate of its next message."""

    def __init__(self, params: ChannelParams, rng: random.Random) -> None:
        self.p = params
        self.rng = rng
        self.bad = False
        b = params.burst_len_msgs
        self._leave_bad = 1.0 / b
        loss = params.loss
        self._enter_bad = 1.0 if loss >= 1.0 else loss * self._leave_bad / (1.0 - loss)

    def lost(self) -> bool:
        if self.p.loss <= 0.0:
            return False
        if self.p.loss_model == "independent":
            return self.rng.random() < self.p.loss
        if self.p.loss >= 1.0:
            return True
        u = self.rng.random()
        self.bad = (u >= self._leave_bad) if self.bad else (u < self._enter_bad)
        return self.bad


def message_stream(key: str, payload: bytes) -> str:
    """The stream a message belongs to: its key and, for a decodable message, its sender."""
    from signalfree.common.messages import decode_message  # the message layer, on demand

    try:
        vid = getattr(decode_message(payload), "vid", None)
    except MessageError:
        vid = None
    return key if vid is None else f"{key}|{vid}"


MAX_COPIES = 100  # copies of a reliable message the channel draws before the last gets through


def is_reliable(payload: bytes) -> bool:
    """An exit plan, an event (a vanished predecessor) or an assignment: repeated until
    acknowledged (the module docstring)."""
    from signalfree.common.messages import (
        STATUS_EXIT,
        AssignMessage,
        EventMessage,
        PlanMessage,
        ReassignMessage,
        decode_message,
    )

    try:
        msg = decode_message(payload)
    except MessageError:
        return False
    return isinstance(msg, (EventMessage, AssignMessage, ReassignMessage)) or (
        isinstance(msg, PlanMessage) and msg.status == STATUS_EXIT)


def _seed_of(*parts: object) -> int:
    digest = hashlib.sha256("\x1f".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "big")


class PendingCall:  # what a timer factory returns
    def cancel(self) -> None: ...


def thread_timer(delay_s: float, fn: Callable[[], None]) -> threading.Timer:
    timer = threading.Timer(delay_s, fn)
    timer.daemon = True
    timer.start()
    return timer


class ChannelBus:
    """A :class:`~signalfree.common.bus.Bus` for one receiver, with a channel on its inputs.

    Publishing, liveliness and subscriptions on keys ``applies`` rejects pass through.
    """

    def __init__(self, inner: Bus, params: ChannelParams, *, receiver: str, mode: str = "sim",
                 applies: Callable[[str], bool] = lambda key: True, speedup: float = 1.0,
                 timer: Callable[[float, Callable[[], None]], Any] = thread_timer,
                 stream_of: Callable[[str, bytes], str] = message_stream) -> None:
        if mode not in CHANNEL_MODES:
            raise ConfigError(f"channel mode must be one of {', '.join(CHANNEL_MODES)}, "
                              f"got {mode!r}")
        self.inner = inner
        self.params = params
        self.receiver = receiver
        self.mode = mode
        self.applies = applies
        self.speedup = speedup
        self.timer = timer
        self.stream_of = stream_of
        self._chains: dict[str, tuple[LossChain, random.Random]] = {}
        self._lock = threading.Lock()
        self._pending: set[Any] = set()
        self.counts = {"delivered": 0, "lost": 0}

    @property
    def closed(self) -> bool:
        return getattr(self.inner, "closed", False)

    def fate(self, key: str, payload: bytes) -> float | None:
        """The delay [s] of this message, or None when it is lost (advances its stream)."""
        p = self.params
        if p.perfect:
            return 0.0
        stream = self.stream_of(key, payload)
        with self._lock:
            entry = self._chains.get(stream)
            if entry is None:
                loss_rng = random.Random(_seed_of(p.seed, self.receiver, stream, "loss"))
                delay_rng = random.Random(_seed_of(p.seed, self.receiver, stream, "delay"))
                entry = self._chains[stream] = (LossChain(p, loss_rng), delay_rng)
            chain, delay_rng = entry
            lost = chain.lost()
            jitter = (2.0 * delay_rng.random() - 1.0) * p.jitter_ms if p.jitter_ms else 0.0
            retries = 0
            if lost and is_reliable(payload):  # repeated every retry_ms until a copy arrives
                lost = False
                retries = 1
                while retries < MAX_COPIES - 1 and chain.lost():
                    retries += 1
                self.counts["retried"] = self.counts.get("retried", 0) + retries
            self.counts["lost" if lost else "delivered"] += 1
        if lost:
            return None
        return (max(0.0, p.delay_ms + jitter) + retries * p.retry_ms) / 1000.0

    # -- Bus ---------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, payload)

    def release(self, key: str) -> None:
        self.inner.release(key)

    def subscribe(self, key_expr: str, handler: Handler,
                  on_oversized: SizeHandler | None = None,
                  on_limited: KeyHandler | None = None) -> Handle:
        """Plain handlers get what is not lost (sim mode: at once; wall mode: after the delay)."""
        return self.subscribe_timed(key_expr, lambda key, payload, delay_s: (
            None if delay_s is None else handler(key, payload)), on_oversized, on_limited)

    def subscribe_timed(self, key_expr: str, handler: TimedHandler,
                        on_oversized: SizeHandler | None = None,
                        on_limited: KeyHandler | None = None) -> Handle:
        if not self.applies(key_expr):
            return self.inner.subscribe(
                key_expr, lambda key, payload: handler(key, payload, 0.0), on_oversized,
                on_limited)

        def on_message(key: str, payload: bytes) -> None:
            delay_s = self.fate(key, payload)
            if self.mode == "sim":
                handler(key, payload, delay_s)
            elif delay_s is None:
                return
            elif delay_s <= 0.0:
                handler(key, payload, delay_s)
            else:
                self._later(delay_s / self.speedup, lambda: handler(key, payload, delay_s))

        return self.inner.subscribe(key_expr, on_message, on_oversized, on_limited)

    def _later(self, wall_s: float, fn: Callable[[], None]) -> None:
        box: list[Any] = []

        def fire() -> None:
            with self._lock:
                if box:
                    self._pending.discard(box[0])
            if not self.closed:
                fn()

        call = self.timer(wall_s, fire)
        with self._lock:
            box.append(call)
            self._pending.add(call)

    def liveliness_token(self, key: str) -> Handle:
        return self.inner.liveliness_token(key)

    def watch_liveliness(self, key_expr: str, on_alive: KeyHandler,
                         on_gone: KeyHandler) -> Handle:
        return self.inner.watch_liveliness(key_expr, on_alive, on_gone)

    def close(self) -> None:
        """Cancel the deliveries still pending; the inner bus is its owner's to close."""
        with self._lock:
            pending, self._pending = list(self._pending), set()
        for call in pending:
            call.cancel()

    def __enter__(self) -> ChannelBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subscribe_timed(bus: Bus, key_expr: str, handler: TimedHandler,
                    on_oversized: SizeHandler | None = None,
                    on_limited: KeyHandler | None = None) -> Handle:
    """Subscribe with fates on a :class:`ChannelBus`; on any other bus every delay is 0.0."""
    timed = getattr(bus, "subscribe_timed", None)
    if timed is not None:
        return timed(key_expr, handler, on_oversized, on_limited)
    return bus.subscribe(key_expr, lambda key, payload: handler(key, payload, 0.0), on_oversized,
                         on_limited)
