"""``signalfree replay``: put a recorded run back on the bus, or re-verify it (``--check``).

**Replay** re-publishes every recorded message onto Zenoh, byte for byte, in log-time order and
with its original timing (the differences of ``log_time``: sim time for a ``sim``-mode log)
divided by ``--rate``, under a NEW run id, so a replay never collides with a live run: a
message recorded on ``sf/<old>/cav/v03/plan`` is published on ``sf/<new>/cav/v03/plan``.
``--topics`` keeps only the messages whose key, without the run prefix, matches one of the
key expressions (``cav/*/plan``). With ``--endpoint`` it connects to a running router; with
``--router`` (the default when no endpoint is given) it opens its own router on a free
loopback port and prints that endpoint first, so a viewer can connect to it. Messages
published before a viewer has connected are not delivered to it (Zenoh keeps no history):
use ``--loop`` to see them again. Ctrl-C (SIGINT) or SIGTERM stops it cleanly, exit 0::

    signalfree replay run.mcap                            # own router, real time
    signalfree replay run.mcap --rate 10 --topics 'cav/*/plan' --loop
    signalfree replay run.mcap --endpoint tcp/127.0.0.1:7447 --run-id view1 --rate 0

``--rate 0`` (or ``--as-fast-as-possible``) publishes without waiting.

**Check** (``--check``) re-runs every agent on its recorded inputs instead, and publishes
nothing: ``launch/log_check.py``, which this command's ``--check`` hands over to.

Exit codes: 0 a replay finished or was stopped; 2 not a log, or bad arguments. (``--check``:
0 every plan reproduced, 1 a difference, 2 an unreadable log.)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from signalfree.common.bus import Bus, key_expr_regex
from signalfree.common.errors import ConfigError
from signalfree.common.keys import RunKeys, check_id, new_run_id
from signalfree.launch.recording import LogReader, RecordedMessage
from signalfree.launch import log_check
from signalfree.launch.logs import recorded_run_id, split_topic

PROGRESS_EVERY_S = 5.0  # wall time between progress lines of a replay [s]


class StopFlag:
    """A stop request that a signal handler may set (a Condition on an RLock, unlike
    ``threading.Event``, whose plain lock can deadlock a handler that interrupts its holder).
    Anything with ``is_set()`` and ``wait(timeout)`` serves :func:`replay`, ``Event`` too."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.RLock())
        self._set = False

    def set(self) -> None:
        with self._cond:
            self._set = True
            self._cond.notify_all()

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._set, timeout=timeout)


class _Stop(Protocol):
    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


def _reader_of(source: Any) -> tuple[LogReader, bool]:
    """(reader, whether we opened it) for a path, a LogReader or a RunLog (``.reader``)."""
    if isinstance(source, LogReader):
        return source, False
    reader = getattr(source, "reader", None)
    if isinstance(reader, LogReader):
        return reader, False
    if isinstance(source, (str, Path)):
        return LogReader(source), True
    raise ConfigError(f"not a log path or reader: {type(source).__name__}")


# -- replay ------------------------------------------------------------------------------------
@dataclass
class ReplayStats:
    """What :func:`replay` published."""

    run_id: str  # the new run id
    published: int = 0
    passes: int = 0  # complete passes over the log
    skipped: int = 0  # messages on a topic outside ``sf/<run_id>/`` (not published)
    filtered: int = 0  # messages left out by ``topics``
    per_topic: dict[str, int] = field(default_factory=dict)  # stripped key -> count
    stopped: bool = False  # a stop request ended it
    last_log_time_ns: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_rate(rate: float) -> float:
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or math.isnan(rate) \
            or rate < 0:
        raise ConfigError(f"--rate must be a number >= 0 (0: as fast as possible), got {rate!r}")
    return float(rate)


def _topic_filter(patterns: Sequence[str] | None, known: Iterable[str]
                  ) -> Callable[[str], bool] | None:
    """A predicate on stripped keys; ConfigError for a pattern that matches no recorded key."""
    if not patterns:
        return None
    stripped = [s[1] for s in map(split_topic, known) if s is not None]
    regexes = []
    for pattern in patterns:
        if not isinstance(pattern, str) or not pattern or "" in pattern.split("/"):
            raise ConfigError(f"--topics {pattern!r} is not a key expression")
        rx = key_expr_regex(pattern)
        if not any(rx.match(k) for k in stripped):
            raise ConfigError(f"--topics {pattern!r} matches no topic of the log (keys are "
                              f"matched without the run prefix, e.g. cav/*/plan)")
        regexes.append(rx)
    return lambda key: any(rx.match(key) for rx in regexes)


def replay(source: Any, bus: Bus, keys: RunKeys, *, rate: float = 1.0,
           topics: Sequence[str] | None = None, loop: bool = False,
           stop_event: _Stop | None = None, clock: Callable[[], float] = time.monotonic,
           sleep: Callable[[float], None] | None = None,
           on_message: Callable[[ReplayStats, RecordedMessage], None] | None = None
           ) -> ReplayStats:
    """Publish the messages of ``source`` (a path, LogReader or RunLog) on ``bus`` under
    ``keys.prefix``, in log-time order, ``rate`` times as fast as recorded (0 or inf: no
    waiting). ``topics``: key expressions on the key without the run prefix. ``loop``: start
    again after the last message, until ``stop_event`` is set. ``clock`` [s] and ``sleep``
    are for tests; without ``sleep`` the waits are ``stop_event.wait``, so a stop is prompt.
    ``on_message`` is called after each publish. Returns the counts.
    """
    rate = _check_rate(rate)
    stop = stop_event if stop_event is not None else StopFlag()
    reader, opened = _reader_of(source)
    stats = ReplayStats(keys.run_id)
    try:
        wanted = _topic_filter(topics, reader.topics())
        prefix = keys.prefix + "/"

        def wait(delay: float) -> None:
            if sleep is not None:
                sleep(delay)
            else:
                stop.wait(delay)

        def one_pass() -> int:
            """Publish the log once (until a stop); the number of messages published."""
            base_wall: float | None = None
            base_log = sent = 0
            for rec in reader.messages():
                split = split_topic(rec.topic)
                if split is None:
                    stats.skipped += 1
                    continue
                key = split[1]
                if wanted is not None and not wanted(key):
                    stats.filtered += 1
                    continue
                if base_wall is None:  # the first message of a pass goes out at once
                    base_wall, base_log = clock(), rec.log_time_ns
                elif 0 < rate < math.inf:
                    delay = base_wall + (rec.log_time_ns - base_log) / 1e9 / rate - clock()
                    if delay > 0:
                        wait(delay)
                if stop.is_set():
                    return sent
                bus.publish(prefix + key, rec.payload)
                sent += 1
                stats.published += 1
                stats.per_topic[key] = stats.per_topic.get(key, 0) + 1
                stats.last_log_time_ns = rec.log_time_ns
                if on_message is not None:
                    on_message(stats, rec)
            stats.passes += 1
            return sent

        while not stop.is_set():
            if not one_pass() or not loop:  # nothing to loop over, or once only
                break
        stats.stopped = stop.is_set()
        return stats
    finally:
        if opened:
            reader.close()


# -- the process -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayConfig:
    """Everything ``signalfree replay`` needs (without ``--check``)."""

    log: Path
    rate: float = 1.0
    topics: tuple[str, ...] = ()
    loop: bool = False
    run_id: str | None = None  # None: a fresh new_run_id()
    endpoint: str | None = None  # None: open an own router on a free loopback port
    json: bool = False

    def __post_init__(self) -> None:
        from signalfree.common.zenoh_config import check_endpoint

        object.__setattr__(self, "log", Path(self.log))
        _check_rate(self.rate)
        object.__setattr__(self, "topics", tuple(self.topics))
        if self.run_id is not None:
            check_id("run id", self.run_id)
        if self.endpoint is not None:
            check_endpoint(self.endpoint)


def main(config: ReplayConfig, *, stop: StopFlag | None = None, out=None) -> int:
    """Replay one log onto Zenoh. Returns 0 when done or stopped (SIGINT/SIGTERM, or
    ``stop``). Signal handlers are installed only when called from the main thread."""
    from signalfree.common.zenoh_bus import ZenohBus, open_router
    from signalfree.common.zenoh_config import client_config
    from signalfree.launch.router import SignalStop

    out = out or sys.stdout
    stop = stop or StopFlag()
    info = sys.stderr if config.json else out
    with contextlib.ExitStack() as stack:
        reader = stack.enter_context(LogReader(config.log))
        old = recorded_run_id(reader)
        run_id = config.run_id or new_run_id()
        if run_id == old:
            raise ConfigError(f"--run-id {run_id} is the recorded run's own id; a replay "
                              f"needs a new one, so it cannot collide with a live run")
        keys = RunKeys(run_id)
        total = reader.message_count()
        _topic_filter(config.topics, reader.topics())  # fail before opening any session
        if threading.current_thread() is threading.main_thread():
            stack.enter_context(SignalStop(stop.set))
        endpoint = config.endpoint
        if endpoint is None:
            endpoint = stack.enter_context(open_router()).endpoint
            print(f"replay router ready {endpoint}", file=info, flush=True)
        bus = stack.enter_context(ZenohBus.open(client_config(endpoint)))
        speed = "as fast as possible" if config.rate in (0, math.inf) else f"x{config.rate:g}"
        print(f"replaying {config.log} ({total} message(s), run {old}) as run {run_id} on "
              f"{endpoint}, {speed}"
              + (f", topics {' '.join(config.topics)}" if config.topics else "")
              + (", looping until Ctrl-C" if config.loop else ""), file=info, flush=True)
        last = [time.monotonic()]

        def progress(stats: ReplayStats, rec: RecordedMessage) -> None:
            now = time.monotonic()
            if now - last[0] >= PROGRESS_EVERY_S:
                last[0] = now
                print(f"  {stats.published} published (pass {stats.passes + 1}), "
                      f"log time {rec.log_time_ns / 1e9:.3f} s", file=info, flush=True)

        stats = replay(reader, bus, keys, rate=config.rate, topics=config.topics or None,
                       loop=config.loop, stop_event=stop, on_message=progress)
    why = "stopped" if stats.stopped else "done"
    print(f"replay {why}: {stats.published} message(s) published as run {run_id}, "
          f"{stats.passes} complete pass(es), {stats.filtered} filtered out, "
          f"{stats.skipped} outside sf/<run_id>/", file=info, flush=True)
    if config.json:
        print(json.dumps(stats.to_dict(), sort_keys=True), file=out, flush=True)
    return 0


# -- CLI ---------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="LOG", help="the MCAP log")
    parser.add_argument("--check", action="store_true",
                        help="re-run every agent on its recorded inputs and report the steps "
                             "whose plan differs (exit 1 if any); nothing is published")
    g = parser.add_argument_group("replay")
    g.add_argument("--rate", type=float, default=1.0, metavar="X",
                   help="speed-up of the recorded timing (2: twice as fast; 0: no waiting); "
                        "default 1")
    g.add_argument("--as-fast-as-possible", action="store_true",
                   help="publish without waiting (same as --rate 0)")
    g.add_argument("--topics", nargs="+", default=None, metavar="KEYEXPR",
                   help="only keys matching these key expressions, without the run prefix "
                        "(e.g. 'cav/*/plan')")
    g.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    g.add_argument("--run-id", default=None, metavar="ID",
                   help="run id to publish under (default: a fresh one)")
    where = g.add_mutually_exclusive_group()
    where.add_argument("--endpoint", default=None, metavar="tcp/127.0.0.1:PORT",
                       help="connect to this router")
    where.add_argument("--router", action="store_true",
                       help="open an own router on a free loopback port and print it "
                            "(the default without --endpoint)")
    log_check.add_arguments(parser.add_argument_group("check"))
    parser.add_argument("--json", action="store_true",
                        help="one JSON object on stdout (the check report, or the replay "
                             "counts; progress then goes to stderr)")


def command(args: argparse.Namespace) -> int:
    if args.check:
        return log_check.command(args)
    rate = 0.0 if args.as_fast_as_possible else args.rate
    return main(ReplayConfig(log=args.log, rate=rate, topics=tuple(args.topics or ()),
                             loop=args.loop, run_id=args.run_id, endpoint=args.endpoint,
                             json=args.json))
