"""The bus seam: what the coordinator, agents and recorder need from a pub/sub network.

Two implementations: :class:`InMemoryBus` (this module; one process, synchronous delivery, for
unit tests and in-process sweeps) and ``signalfree.common.zenoh_bus.ZenohBus`` (real Zenoh on
loopback). Logic is written against :class:`Bus` only.

Key expressions follow Zenoh's syntax: ``*`` matches one chunk, ``**`` any number of chunks.

Use::

    with InMemoryBus() as bus:
        sub = bus.subscribe("sf/r1/cav/*/plan", lambda key, payload: ...)
        bus.publish("sf/r1/cav/v1/plan", b"...")
        token = bus.liveliness_token("sf/r1/cav/v1/alive")
        watch = bus.watch_liveliness("sf/r1/cav/*/alive", on_alive, on_gone)
        token.undeclare()          # on_gone("sf/r1/cav/v1/alive") is called
        sub.undeclare()
"""

from __future__ import annotations

import re
import threading
from typing import Callable, Protocol

Handler = Callable[[str, bytes], None]  # (key, payload)
KeyHandler = Callable[[str], None]  # (key)


class Handle(Protocol):
    def undeclare(self) -> None: ...


class Bus(Protocol):
    """What every node needs. Handlers may run on another thread; keep them short."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, handler: Handler) -> Handle: ...

    def liveliness_token(self, key: str) -> Handle: ...

    def watch_liveliness(self, key_expr: str, on_alive: KeyHandler,
                         on_gone: KeyHandler) -> Handle:
        """Call ``on_alive`` for every token present now or later, ``on_gone`` when one goes."""
        ...

    def close(self) -> None: ...


def key_expr_regex(key_expr: str) -> re.Pattern[str]:
    """A regex equivalent to a Zenoh key expression made of literal chunks, ``*`` and ``**``."""
    pattern = ""
    need_sep = False  # whether the next literal chunk must be preceded by "/"
    for chunk in key_expr.split("/"):
        if chunk == "**":
            pattern += "(?:/[^/]+)*" if need_sep else "(?:[^/]+/)*"
            continue  # need_sep unchanged: "**" may match nothing
        piece = "[^/]+" if chunk == "*" else re.escape(chunk)
        pattern += ("/" if need_sep else "") + piece
        need_sep = True
    if pattern.endswith("(?:[^/]+/)*"):  # bare "**"
        pattern = "[^/]+(?:/[^/]+)*"
    return re.compile("^" + pattern + "$")


class _Handle:
    def __init__(self, release: Callable[[], None]) -> None:
        self._release = release
        self._done = False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._release()


class InMemoryBus:
    """A synchronous in-process bus: ``publish`` calls matching handlers before it returns.

    Delivery order is publish order, which makes single-process runs deterministic. Re-entrant
    publishing from a handler is allowed (delivered depth-first). A key's handlers are called
    in subscription order. Subscriptions to a literal key (no ``*``) are indexed by it, so a
    publish costs a dict look-up plus a regex match per wildcard subscription, whatever the
    number of vehicles.
    """

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: dict[int, tuple[re.Pattern[str], Handler]] = {}  # wildcard subscriptions
        self._exact: dict[str, dict[int, Handler]] = {}  # literal key -> {id: handler}
        self._tokens: dict[int, str] = {}
        self._watchers: dict[int, tuple[re.Pattern[str], KeyHandler, KeyHandler]] = {}
        self._next = 0
        self.closed = False

    def _id(self) -> int:
        self._next += 1
        return self._next

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [(i, h) for i, (rx, h) in self._subs.items() if rx.match(key)]
            exact = self._exact.get(key)
            if exact:
                targets.extend(exact.items())
                targets.sort(key=lambda item: item[0])  # subscription order
        for _, handler in targets:
            handler(key, bytes(payload))

    def subscribe(self, key_expr: str, handler: Handler) -> Handle:
        with self._lock:
            i = self._id()
            if "*" in key_expr:
                self._subs[i] = (key_expr_regex(key_expr), handler)
            else:
                self._exact.setdefault(key_expr, {})[i] = handler
        return _Handle(lambda: self._unsubscribe(i, key_expr))

    def _unsubscribe(self, i: int, key_expr: str) -> None:
        with self._lock:
            self._subs.pop(i, None)
            exact = self._exact.get(key_expr)
            if exact is not None:
                exact.pop(i, None)
                if not exact:
                    del self._exact[key_expr]

    def liveliness_token(self, key: str) -> Handle:
        with self._lock:
            i = self._id()
            self._tokens[i] = key
            watchers = [w for w in self._watchers.values() if w[0].match(key)]
        for _, on_alive, _ in watchers:
            on_alive(key)

        def release() -> None:
            with self._lock:
                self._tokens.pop(i, None)
                still = key in self._tokens.values()
                gone = [] if still else [w for w in self._watchers.values() if w[0].match(key)]
            for _, _, on_gone in gone:
                on_gone(key)

        return _Handle(release)

    def watch_liveliness(self, key_expr: str, on_alive: KeyHandler,
                         on_gone: KeyHandler) -> Handle:
        rx = key_expr_regex(key_expr)
        with self._lock:
            i = self._id()
            self._watchers[i] = (rx, on_alive, on_gone)
            present = sorted({k for k in self._tokens.values() if rx.match(k)})
        for key in present:
            on_alive(key)
        return _Handle(lambda: self._watchers.pop(i, None))

    def close(self) -> None:
        with self._lock:
            self._subs.clear()
            self._exact.clear()
            self._watchers.clear()
            self._tokens.clear()
            self.closed = True

    def __enter__(self) -> "InMemoryBus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
