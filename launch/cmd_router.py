"""``signalfree router``: plugs :mod:`signalfree.launch.router` into the CLI.

The router module imports zenoh at its top, so it is imported only inside :func:`command`;
the arguments are the router's own (``--port`` or, docker-compose only, ``--listen``), kept in
step with ``router.build_parser`` by the CLI tests.

Use::

    signalfree router --port 7447              # prints "router ready tcp/127.0.0.1:7447"
    signalfree router --listen tcp/0.0.0.0:7447   # inside a docker-compose container only
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--port", type=int, default=None,
                       help="listen on tcp/127.0.0.1:<port> (default: a free port, printed "
                            "in the ready line)")
    where.add_argument("--listen", default=None, metavar="ENDPOINT",
                       help="docker-compose only: tcp/0.0.0.0:<port> inside the container")
    parser.add_argument("--credentials", type=Path, default=None, metavar="DIR",
                        help="a secure run's materials (`signalfree credentials`): passwords, "
                             "access control and (if made with TLS) a tls/ endpoint")


def command(args: argparse.Namespace) -> int:
    from signalfree.launch.router import main

    return main(args.port, listen=args.listen, credentials=args.credentials)
