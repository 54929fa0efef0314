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
from pathlib import Path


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
    add_credentials_argument(p)
    add_config_arguments(p)


def add_credentials_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--credentials", type=Path, default=None, metavar="DIR",
                   help="a secure run's materials (`signalfree credentials --out DIR`): this "
                        "node's password and certificate; the endpoint is then tls/...")


def node_security(args: argparse.Namespace, name: str):
    """The ``NodeSecurity`` of node ``name`` from ``--credentials`` (None without it), its
    files checked: CredentialsError naming the node and the file, before anything starts."""
    if getattr(args, "credentials", None) is None:
        return None
    from signalfree.common.errors import CredentialsError
    from signalfree.common.zenoh_security import MANIFEST, check_node, load_materials

    materials = load_materials(args.credentials, node=name)
    if getattr(args, "run_id", materials.run_id) != materials.run_id:
        raise CredentialsError(name, args.credentials / MANIFEST,
                               f"made for run {materials.run_id}, not {args.run_id}")
    sec = materials.node(name)
    check_node(sec)
    return sec


def load_configuration(args: argparse.Namespace):
    """The node's :class:`~signalfree.launch.configuration.Configuration` (the same one ``run``
    would build from the same flags)."""
    from signalfree.launch.configuration import from_args

    return from_args(args)


def print_config(config) -> None:
    print(json.dumps(config.to_dict(), indent=2))
