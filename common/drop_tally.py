"""Drop events, aggregated: at most one ``dropped`` event per reason per interval.

A node that published one event per dropped message would amplify a flood of junk into a flood
of events. A :class:`DropTally` lets the first drop of a reason through at once (a single drop
shows promptly in the log), then counts the rest and hands them back as one event per reason
once the interval has passed (at the next drop) or when the node flushes it (on its exit or
close, and the coordinator on every CAV that leaves). The event's ``detail`` carries ``count``
(how many drops it stands for), ``reason`` and the last drop's own detail; log readers sum
``count`` (1 when absent, as in older logs).

Use::

    tally = DropTally(interval_s=1.0)              # clock: time.monotonic unless given
    for reason, detail in tally.add("undecodable", {"key": "cav/v1/plan"}):
        publish_event(reason, detail)              # detail has "count" and "reason"
    for reason, detail in tally.flush():
        publish_event(reason, detail)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

DEFAULT_INTERVAL_S = 1.0  # [s wall]


class DropTally:
    """Not thread-safe: the caller serialises calls (the coordinator's lock, an agent's)."""

    def __init__(self, interval_s: float = DEFAULT_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not interval_s >= 0:
            raise ValueError(f"interval_s must be >= 0, got {interval_s!r}")
        self.interval_s = float(interval_s)
        self._clock = clock
        self._since: dict[str, float] = {}  # reason -> when its last event went out
        self._pending: dict[str, tuple[int, dict[str, Any]]] = {}  # reason -> (count, last)

    def add(self, reason: str, detail: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        """Count one drop; the events due now (none while the interval runs)."""
        now = self._clock()
        count, _ = self._pending.get(reason, (0, {}))
        self._pending[reason] = (count + 1, detail)
        last = self._since.get(reason)
        if last is not None and now - last < self.interval_s:
            return []
        self._since[reason] = now
        return [self._take(reason)]

    def flush(self) -> list[tuple[str, dict[str, Any]]]:
        """Every pending count, as one event per reason."""
        now = self._clock()
        out = []
        for reason in sorted(self._pending):
            self._since[reason] = now
            out.append(self._take(reason))
        return out

    @property
    def pending(self) -> int:
        return sum(c for c, _ in self._pending.values())

    def _take(self, reason: str) -> tuple[str, dict[str, Any]]:
        count, detail = self._pending.pop(reason)
        return reason, {**detail, "reason": reason, "count": count}
