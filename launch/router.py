"""``signalfree router``: the Zenoh router every process of a run connects to.

A Python Zenoh session in router mode listening on ``tcp/127.0.0.1:<port>``, with scouting
off (``common/zenoh_config.py``). It prints one ready line once it listens::

    router ready tcp/127.0.0.1:7447

and runs until SIGTERM or SIGINT, then closes its session and returns 0.

``--listen tcp/0.0.0.0:7447`` exists for docker-compose only, where the router runs in its own
container and the other services reach it by name (``tcp/router:7447``); it is never used by
tests or by ``signalfree run``. Any other listen address is refused.

Use::

    main(7447)                                   # blocks until a signal
    main(None)                                   # a free port, printed in the ready line
    main(None, listen="tcp/0.0.0.0:7447")        # docker-compose only
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.signals import SignalStop
from signalfree.common.zenoh_bus import open_router
from signalfree.common.zenoh_security import ROUTER, check_router, load_materials

READY = "router ready"


def main(port: int | None, *, listen: str | None = None, credentials: Path | None = None) -> int:
    """Run the router until SIGTERM/SIGINT (call from the main thread). Returns 0.
    ``credentials``: a secure run's materials folder (``common/zenoh_security.py``)."""
    materials = None
    if credentials is not None:
        materials = load_materials(credentials, node=ROUTER)
        check_router(materials)  # one line naming the file, before listening
    with SignalStop() as stop:
        with open_router(port, listen=listen, allow_any_interface=listen is not None,
                         security=materials) as router:
            print(f"{READY} {router.endpoint}", flush=True)
            stop.wait()
    return 0


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The router's arguments (``signalfree router`` may reuse them)."""
    p = parser or argparse.ArgumentParser(prog="signalfree-router",
                                          description="Zenoh router on 127.0.0.1.")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--port", type=int, default=None,
                       help="listen on tcp/127.0.0.1:<port> (default: a free port)")
    where.add_argument("--listen", default=None, metavar="ENDPOINT",
                       help="docker-compose only: tcp/0.0.0.0:<port> inside the container")
    p.add_argument("--credentials", type=Path, default=None, metavar="DIR",
                   help="a secure run's materials folder")
    return p


def cli(argv: list[str] | None = None) -> int:
    """``python -m signalfree.launch.router ...`` (tests, debugging)."""
    args = build_parser().parse_args(argv)
    try:
        return main(args.port, listen=args.listen, credentials=args.credentials)
    except SignalfreeError as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ConfigError) else 3


if __name__ == "__main__":
    sys.exit(cli())
