"""The configuration a single node (coordinator, agent or recorder started on its own) works from.

``signalfree coordinator``, ``agent`` and ``recorder`` are the pieces ``signalfree run`` starts
for you; started by hand or by docker-compose they need the same scenario and parameters as
each other, so each takes the same ``--params``, ``--scenario``, ``--set`` and traffic flags as
``run`` and resolves them through the one loader, ``launch/configuration.py`` (default: the
paper's scenario with the default parameters). ``--print-config`` prints what a node resolved,
with the origin of every value, and exits.
"""

from __future__ import annotations

import argparse
import json


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """The configuration flags of ``run`` (``configuration.add_arguments``) and
    ``--print-config``."""
    from signalfree.launch.configuration import add_arguments

    add_arguments(p)
    p.add_argument("--print-config", action="store_true",
                   help="print the scenario and parameters this node would use (and where "
                        "each value came from), and exit")


def add_endpoint_arguments(p: argparse.ArgumentParser) -> None:
    """``--endpoint`` (the node's local router) and the one opt-in off loopback,
    ``--allow-remote`` (``common/zenoh_config.check_endpoint``)."""
    p.add_argument("--endpoint", required=True,
                   help="the local router, tcp/127.0.0.1:<port>")
    p.add_argument("--allow-remote", action="store_true",
                   help="the one opt-in for an --endpoint off 127.0.0.1 (another host's "
                        "address or name, a docker service name); never needed on one "
                        "machine")


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """Endpoint, run id, ``--allow-remote`` and :func:`add_config_arguments`."""
    add_endpoint_arguments(p)
    p.add_argument("--run-id", required=True)
    add_config_arguments(p)


def load_configuration(args: argparse.Namespace):
    """The node's :class:`~signalfree.launch.configuration.Configuration` (the same one ``run``
    would build from the same flags)."""
    from signalfree.launch.configuration import from_args

    return from_args(args)


def print_config(config) -> None:
    print(json.dumps(config.to_dict(), indent=2))
