"""``signalfree router``: a Zenoh router, alone or linked to other routers (a mesh).

A Python Zenoh session in router mode listening on ``tcp/127.0.0.1:<port>``, with scouting
off (``common/zenoh_config.py``). It prints one ready line once it listens::

    router ready tcp/127.0.0.1:7447

and runs until SIGTERM or SIGINT, then closes its session and returns 0.

``--connect ENDPOINT`` (repeatable) links it to other routers, one per host of a deployment:
the nodes of each host connect to their local router and reach every other node through the
mesh. Zenoh keeps retrying a peer it cannot reach, for ever; this process says so: a line on
stdout each time a configured peer is linked, and a warning on stderr for every configured
peer still not linked, every ``--report-every`` seconds (5 by default)::

    router linked tcp/127.0.0.1:7448 (router 1f2e...)
    WARNING signalfree.launch.router: no link to tcp/127.0.0.1:7449 yet; Zenoh keeps retrying

A ``--connect`` endpoint that does not parse is a ConfigError (exit 2) before anything opens.

Off this machine's loopback (another host's address or name in ``--connect``, or
``--listen tcp/0.0.0.0:7447`` to be reachable from other hosts or containers) only with the
one explicit opt-in ``--allow-remote``: for docker-compose and real multi-host deployments
(``docs/deployment.md``), never a default, never in tests or ``signalfree run``.

Use::

    main(7447)                                   # blocks until a signal
    main(None)                                   # a free port, printed in the ready line
    main(7448, connect=["tcp/127.0.0.1:7447"])   # linked to the router on 7447
    main(None, listen="tcp/0.0.0.0:7447", allow_remote=True)   # docker-compose, real hosts
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys
import threading
from collections.abc import Iterable
from pathlib import Path

from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.signals import SignalStop
from signalfree.common.zenoh_bus import open_router
from signalfree.common.zenoh_security import ROUTER, check_router, load_materials
from signalfree.launch.cmd_router import REPORT_EVERY_S

log = logging.getLogger(__name__)

READY = "router ready"
LINKED = "router linked"


class PeerLinks:
    """Which of a router's configured peers (its ``connect`` endpoints) are linked now.

    Fed by :meth:`RouterSession.watch_links`; a link counts for a configured endpoint when
    its remote locator is that endpoint, or (a hostname endpoint) one of the addresses the
    name resolves to. ``on_linked`` is called once per configured peer each time it links.
    """

    def __init__(self, endpoints: Iterable[str], on_linked=None) -> None:
        self.endpoints = tuple(endpoints)
        self._on_linked = on_linked
        self._lock = threading.Lock()
        self._links: dict[str, str] = {}  # remote locator -> remote zid

    def up(self, locator: str, zid: str) -> None:
        with self._lock:
            before = set(self.linked())
            self._links[locator] = zid
            new = [e for e in self.linked() if e not in before]
        for endpoint in new:
            if self._on_linked is not None:
                self._on_linked(endpoint, zid)

    def down(self, locator: str, _zid: str) -> None:
        with self._lock:
            self._links.pop(locator, None)

    def linked(self) -> list[str]:
        """The configured endpoints that have a link now."""
        return [e for e in self.endpoints if _matches(e, self._links)]

    def missing(self) -> list[str]:
        with self._lock:
            return [e for e in self.endpoints if not _matches(e, self._links)]


def _matches(endpoint: str, links: dict[str, str]) -> bool:
    if endpoint in links:
        return True
    proto, _, hostport = endpoint.partition("/")
    host, _, port = hostport.rpartition(":")
    if not host[:1].isalpha():  # an address: compared literally above
        return False
    try:  # a hostname (--allow-remote only): Zenoh reports the address it connected to
        addresses = {info[4][0] for info in socket.getaddrinfo(host, int(port),
                                                               proto=socket.IPPROTO_TCP)}
    except OSError:
        return False
    return any(f"{proto}/{a}:{port}" in links for a in addresses)


def main(port: int | None, *, listen: str | None = None, connect: Iterable[str] = (),
         allow_remote: bool = False, report_every_s: float = REPORT_EVERY_S,
         credentials: Path | None = None) -> int:
    """Run the router until SIGTERM/SIGINT (call from the main thread). Returns 0.
    ``credentials``: a secure run's materials folder (``common/zenoh_security.py``).

    Raises ConfigError for a refused endpoint (before anything is opened), CredentialsError
    for missing or mismatched materials (one line naming the file)."""
    materials = None
    if credentials is not None:
        materials = load_materials(credentials, node=ROUTER)
        check_router(materials)
    if not report_every_s > 0:
        raise ConfigError(f"--report-every must be > 0, got {report_every_s!r}")
    connect = tuple(connect)
    with SignalStop() as stop:
        with open_router(port, listen=listen, connect=connect,
                         allow_remote=allow_remote, security=materials) as router:
            print(f"{READY} {router.endpoint}", flush=True)
            peers = PeerLinks(connect, on_linked=lambda e, zid: print(
                f"{LINKED} {e} (router {zid})", flush=True))
            if connect:
                router.watch_links(peers.up, peers.down)
            # the reports are for the operator; nothing waits on them
            while not stop.wait(report_every_s):
                for endpoint in peers.missing():
                    log.warning("no link to %s yet; Zenoh keeps retrying", endpoint)
    return 0


def command(args: argparse.Namespace) -> int:
    """Run the router from arguments parsed by ``cmd_router.add_arguments``."""
    return main(args.port, listen=args.listen, connect=args.connect,
                allow_remote=args.allow_remote, report_every_s=args.report_every_s,
                credentials=args.credentials)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The router's arguments on a new parser (or on ``parser``)."""
    from signalfree.launch.cmd_router import add_arguments  # the one list of its flags

    p = parser or argparse.ArgumentParser(prog="signalfree-router",
                                          description="Zenoh router on 127.0.0.1.")
    add_arguments(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    """``python -m signalfree.launch.router ...`` (tests, debugging)."""
    args = build_parser().parse_args(argv)
    try:
        return command(args)
    except SignalfreeError as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ConfigError) else 3


if __name__ == "__main__":
    sys.exit(cli())
