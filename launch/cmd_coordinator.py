"""``signalfree coordinator``: the coordinator process on its own (docker-compose, by hand).

Deterministic mode orders CAVs by the scenario's admission times (its roster); ``--realtime``
assigns them in the order they announce themselves. The scenario is resolved as for ``run``
(``launch/node_scenario.py``).
"""

from __future__ import annotations

import argparse

from signalfree.common.zenoh_security import COORDINATOR
from signalfree.launch.node_scenario import (
    add_scenario_arguments,
    load_configuration,
    node_security,
    print_config,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    p.add_argument("--realtime", action="store_true", help="no roster: order by arrival")


def coordinator_config(args: argparse.Namespace, configuration):
    """The :class:`~signalfree.coordinator.node.CoordinatorConfig` of the scenario."""
    from signalfree.coordinator.node import CoordinatorConfig
    from signalfree.coordinator.plan_check import PlanLimits

    roster = None if args.realtime else tuple(configuration.scenario.roster())
    return CoordinatorConfig(endpoint=args.endpoint, run_id=args.run_id, roster=roster,
                             allow_remote=args.allow_remote,
                             security=node_security(args, COORDINATOR),
                             plan_limits=PlanLimits.of(configuration.params),
                             limits=configuration.params.limits)


def command(args: argparse.Namespace) -> int:
    from signalfree.common.zenoh_config import check_endpoint
    from signalfree.coordinator.node import main

    check_endpoint(args.endpoint, allow_remote=args.allow_remote)
    configuration = load_configuration(args)
    if args.print_config:
        print_config(configuration)
        return 0
    return main(coordinator_config(args, configuration))
