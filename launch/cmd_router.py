"""``signalfree router``: plugs :mod:`signalfree.launch.router` into the CLI.

The router module imports zenoh at its top, so it is imported only inside :func:`command`;
the router's flags are defined here, the one list of them (``router.build_parser`` reuses it).

Use::

    signalfree router --port 7447              # prints "router ready tcp/127.0.0.1:7447"
    signalfree router --port 7448 --connect tcp/127.0.0.1:7447     # a second, linked router
    signalfree router --listen tcp/0.0.0.0:7447 --allow-remote     # docker-compose, real hosts
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPORT_EVERY_S = 5.0  # [s wall] how often a configured peer still not linked is reported


def add_arguments(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument("--port", type=int, default=None,
                       help="listen on tcp/127.0.0.1:<port> (default: a free port, printed "
                            "in the ready line)")
    where.add_argument("--listen", default=None, metavar="ENDPOINT",
                       help="listen on ENDPOINT: tcp/127.0.0.1:<port>, or with --allow-remote "
                            "tcp/0.0.0.0:<port> (every interface) or one interface's address")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="link to the router at ENDPOINT (repeatable); off 127.0.0.1 only "
                        "with --allow-remote; retried until it answers")
    p.add_argument("--allow-remote", action="store_true",
                   help="the one opt-in for endpoints off 127.0.0.1 (another host's address "
                        "or name, a docker service name, listening on 0.0.0.0); never "
                        "needed on one machine")
    p.add_argument("--report-every", type=float, default=REPORT_EVERY_S, metavar="S",
                   dest="report_every_s",
                   help=f"warn every S seconds about a --connect peer not linked yet "
                        f"(default {REPORT_EVERY_S:g})")
    p.add_argument("--credentials", type=Path, default=None, metavar="DIR",
                   help="a secure run's materials (`signalfree credentials`): passwords, "
                        "access control and (if made with TLS) a tls/ endpoint")


def command(args: argparse.Namespace) -> int:
    from signalfree.launch.router import command as router_command

    return router_command(args)
