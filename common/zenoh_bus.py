"""The :class:`~signalfree.common.bus.Bus` seam over a real Zenoh session.

Every process of a run opens one :class:`ZenohBus` on a client config from
``signalfree.common.zenoh_config`` and closes it on the way out (a Zenoh session left open with
a callback subscriber keeps a Python process from exiting). ``signalfree router`` holds a
router-mode session from :func:`open_router`, optionally linked to other routers
(``connect=[...]``; ``launch/mesh.py`` builds a mesh of them for ``signalfree run --routers``).

Use::

    from signalfree.common.zenoh_config import client_config, endpoint_for

    with open_router() as router:                          # a free port on 127.0.0.1
        with ZenohBus.open(client_config(router.endpoint)) as bus:
            bus.subscribe("sf/r1/cav/*/plan", lambda key, payload: ...)
            bus.publish("sf/r1/cav/v1/plan", b"...")
            token = bus.liveliness_token("sf/r1/cav/v1/alive")
            ...
            token.undeclare()          # or let bus.close() undeclare everything

Semantics, beyond the protocol in ``bus.py``:

- ``publish`` declares one publisher per key the first time it is used and keeps it: reliable,
  ``CongestionControl.BLOCK`` (a full queue blocks the sender; nothing is dropped).
- Handlers run on Zenoh's threads. An exception in a handler is logged and swallowed so that
  one bad message cannot kill a subscription.
- ``watch_liveliness`` reports tokens present at declaration time too (``history=True``), but
  asynchronously, unlike :class:`~signalfree.common.bus.InMemoryBus`.
- Readiness: declarations from one session reach the router in order, so once a remote
  observer sees a liveliness token that was declared after a subscriber, that subscriber is
  routed. Nodes declare their token last for this reason.
- After :meth:`ZenohBus.close`, ``publish`` is a no-op (as on a closed InMemoryBus) and
  declaring anything raises :class:`~signalfree.common.errors.SignalfreeError`.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from collections import Counter

from signalfree.common.bus import (
    MAX_PAYLOAD_BYTES,
    Handle,
    Handler,
    KeyHandler,
    SizeHandler,
    size_guard,
)
from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.zenoh_config import endpoint_for, free_port, port_of, router_config

log = logging.getLogger(__name__)

ROUTER_PORT_ATTEMPTS = 8  # free_port() can race with another process binding the same port
LinkHandler = Callable[[str, str], None]  # (remote locator, remote Zenoh id)


class _Declared:
    """A handle on one Zenoh entity: undeclares it once and forgets it in the bus."""

    def __init__(self, bus: ZenohBus, entity: Any) -> None:
        self._bus = bus
        self._entity = entity
        self._done = False
        self._lock = threading.Lock()

    def undeclare(self) -> None:
        with self._lock:
            if self._done:
                return
            self._done = True
        self._bus._forget(self)
        try:
            self._entity.undeclare()
        except zenoh.ZError as exc:  # already gone with its session
            log.debug("undeclare: %s", exc)

    def __enter__(self) -> _Declared:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


def _guarded(what: str, fn: Callable[..., None]) -> Callable[..., None]:
    def call(*args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # a handler bug must not end the subscription
            log.exception("%s handler raised", what)
    return call


class ZenohBus:
    """A :class:`~signalfree.common.bus.Bus` on one Zenoh session, which it owns and closes."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._lock = threading.RLock()
        self._publishers: dict[str, Any] = {}
        self._declared: set[_Declared] = set()
        self.closed = False
        self.max_payload_bytes = MAX_PAYLOAD_BYTES
        self.oversized: Counter[str] = Counter()  # key -> payloads above max_payload_bytes

    @classmethod
    def open(cls, config: zenoh.Config) -> ZenohBus:
        """Open a session on ``config`` (build it with ``zenoh_config``).

        Raises ConfigError when Zenoh cannot open it (e.g. no router listens on the endpoint
        of a client config: that fails at once rather than retrying).
        """
        try:
            return cls(zenoh.open(config))
        except zenoh.ZError as exc:
            raise ConfigError(f"cannot open a Zenoh session: {exc}") from exc

    @property
    def session(self) -> zenoh.Session:
        return self._session

    # -- Bus ---------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self.closed:
                log.debug("publish on a closed bus dropped: %s", key)
                return
            pub = self._publishers.get(key)
            if pub is None:
                try:
                    pub = self._session.declare_publisher(
                        key,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                except zenoh.ZError as exc:  # e.g. a key that is not a valid key expression
                    raise SignalfreeError(f"cannot publish on {key!r}: {exc}") from exc
                self._publishers[key] = pub
        # Outside the lock: BLOCK may wait for the queue, and other keys need not.
        try:
            pub.put(bytes(payload))
        except zenoh.ZError as exc:
            if self.closed:  # closed by another thread meanwhile: as if published after close
                log.debug("publish raced with close, dropped: %s", key)
                return
            raise SignalfreeError(f"zenoh publish on {key} failed: {exc}") from exc

    def subscribe(self, key_expr: str, handler: Handler,
                  on_oversized: SizeHandler | None = None) -> Handle:
        """Payloads above ``max_payload_bytes`` are not handed to ``handler``: counted in
        ``oversized`` and reported to ``on_oversized(key, size)`` (``bus.MAX_PAYLOAD_BYTES``)."""
        call = _guarded(f"subscriber {key_expr}", size_guard(
            handler, on_oversized, self.max_payload_bytes, self.oversized, self._lock))

        def on_sample(sample: zenoh.Sample) -> None:
            call(str(sample.key_expr), sample.payload.to_bytes())

        return self._declare(lambda: self._session.declare_subscriber(key_expr, on_sample))

    def liveliness_token(self, key: str) -> Handle:
        return self._declare(lambda: self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, on_alive: KeyHandler,
                         on_gone: KeyHandler) -> Handle:
        alive = _guarded(f"liveliness {key_expr} on_alive", on_alive)
        gone = _guarded(f"liveliness {key_expr} on_gone", on_gone)

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                alive(key)
            else:
                gone(key)

        return self._declare(lambda: self._session.liveliness().declare_subscriber(
            key_expr, on_sample, history=True))

    def close(self) -> None:
        """Undeclare every publisher, subscriber and token, then close the session."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            declared = list(self._declared)
            publishers = list(self._publishers.values())
            self._publishers.clear()
        for handle in declared:
            handle.undeclare()
        for pub in publishers:
            try:
                pub.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare publisher: %s", exc)
        self._session.close()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------
    def _declare(self, make: Callable[[], Any]) -> _Declared:
        with self._lock:
            if self.closed:
                raise SignalfreeError("the bus is closed")
            try:
                handle = _Declared(self, make())
            except zenoh.ZError as exc:
                raise SignalfreeError(f"zenoh declaration failed: {exc}") from exc
            self._declared.add(handle)
            return handle

    def _forget(self, handle: _Declared) -> None:
        with self._lock:
            self._declared.discard(handle)


class RouterSession:
    """A router-mode Zenoh session listening on one endpoint. Close it (or use ``with``).

    ``bus`` is a :class:`ZenohBus` on the router's own session (liveliness tokens and watches
    of the router itself, as ``launch/mesh.py`` uses for readiness); closing the router
    closes it. :meth:`watch_links` reports the router's links to other Zenoh nodes.
    """

    def __init__(self, session: zenoh.Session, endpoint: str) -> None:
        self.session = session
        self.endpoint = endpoint
        self.bus = ZenohBus(session)

    @property
    def port(self) -> int:
        return port_of(self.endpoint)

    def watch_links(self, on_up: LinkHandler, on_down: LinkHandler) -> Handle:
        """Call ``on_up(remote_locator, remote_zid)`` for each link of this router to another
        node (router, peer or client), those present now included, and ``on_down`` with the
        same arguments when one goes. ``remote_locator`` is the far end as Zenoh reports it
        (``tcp/127.0.0.1:7448``): for a link this router opened, the endpoint it connected to.
        The handlers run on Zenoh's threads; an exception in one is logged and swallowed."""
        up = _guarded("link up", on_up)
        down = _guarded("link down", on_down)

        def on_event(event: Any) -> None:
            link = event.link
            (up if event.kind == zenoh.SampleKind.PUT else down)(str(link.dst), str(link.zid))

        return self.bus._declare(lambda: self.session.info.declare_link_events_listener(
            on_event, history=True))

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> RouterSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_router(port: int | None = None, *, listen: str | None = None,
                connect: Iterable[str] = (), allow_remote: bool = False,
                security=None) -> RouterSession:
    """Open a router on ``tcp/127.0.0.1:<port>``; on a free port (retried on collision) when
    ``port`` is None. ``connect``: other routers to link to (Zenoh retries an unreachable one
    for ever, in the background: this does not wait for the links). ``listen`` off loopback,
    and ``connect`` endpoints off loopback, need ``allow_remote``: see ``zenoh_config``.
    ``security``: a run's ``zenoh_security.Materials`` (credentials, access control, and with
    TLS a ``tls/127.0.0.1`` endpoint). The router listens once this returns.

    Raises ConfigError if an endpoint is refused or the listen endpoint cannot be bound
    (CredentialsError if the materials are missing or do not match).
    """
    connect = tuple(connect)
    scheme = "tcp" if security is None else security.router.scheme

    def config_at(candidate: int | None, listen: str | None = None) -> zenoh.Config:
        return router_config(candidate, listen=listen, connect=connect,
                             allow_remote=allow_remote, security=security)

    if listen is not None:
        if port is not None:
            raise ConfigError("give at most one of port and listen")
        return RouterSession(_open(config_at(None, listen), listen), listen)
    if port is not None:
        endpoint = endpoint_for(port, scheme=scheme)
        return RouterSession(_open(config_at(port), endpoint), endpoint)
    last: ConfigError | None = None
    for _ in range(ROUTER_PORT_ATTEMPTS):
        candidate = free_port()
        endpoint = endpoint_for(candidate, scheme=scheme)
        # built (and its endpoints and materials checked) before the bind, so a refused
        # endpoint or bad materials are not mistaken for a port collision
        config = config_at(candidate)
        try:
            return RouterSession(_open(config, endpoint), endpoint)
        except ConfigError as exc:  # taken between free_port() and the bind: try another
            last = exc
    raise ConfigError(f"no free port for the router after {ROUTER_PORT_ATTEMPTS} tries: {last}")


def _open(config: zenoh.Config, endpoint: str) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open a router on {endpoint}: {exc}") from exc
