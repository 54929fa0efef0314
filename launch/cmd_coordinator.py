"""``signalfree coordinator``: the coordinator process on its own (docker-compose, by hand).

Deterministic mode orders CAVs by the scenario's admission times (its roster); ``--realtime``
assigns them in the order they announce themselves. ``--order NAME`` chooses the crossing-order
policy as ``run --order`` does (``coordinator/ordering.py``; a reordering one needs the roster).
The scenario is resolved as for ``run`` (``launch/node_scenario.py``).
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
    from signalfree.coordinator.ordering import DEFAULT_ORDER, ORDER_POLICIES

    p.add_argument("--order", choices=ORDER_POLICIES, default=DEFAULT_ORDER,
                   help="crossing-order policy (default: %(default)s, the paper's; a reordering "
                        "one needs the roster, so not with --realtime; docs/coordinator.md)")


def coordinator_config(args: argparse.Namespace, configuration):
    """The :class:`~signalfree.coordinator.node.CoordinatorConfig` of the scenario."""
    from signalfree.coordinator.node import CoordinatorConfig
    from signalfree.coordinator.plan_check import PlanLimits

    from signalfree.common.errors import ConfigError
    from signalfree.coordinator.ordering import make_policy
    from signalfree.common.scenario import entry_lane_margin_s

    if args.realtime and make_policy(args.order).reorders:
        raise ConfigError(f"--order {args.order} reorders CAVs: it needs the deterministic "
                          "mode (no --realtime)")
    roster = None if args.realtime else tuple(configuration.scenario.roster())
    return CoordinatorConfig(endpoint=args.endpoint, run_id=args.run_id, roster=roster,
                             order=args.order, road=configuration.params.to_dict()["road"],
                             lane_margin_s=entry_lane_margin_s(configuration.scenario,
                                                               configuration.params),
                             allow_remote=args.allow_remote,
                             security=node_security(args, COORDINATOR),
                             plan_limits=PlanLimits.of(configuration.params),
                             limits=configuration.params.limits)


def command(args: argparse.Namespace) -> int:
    from signalfree.common.zenoh_config import check_endpoint
    from signalfree.coordinator.node import main

    check_endpoint(args.endpoint, allow_remote=args.allow_remote)
    configuration = load_configuration(args)
    config = coordinator_config(args, configuration)  # bad options fail here, before anything
    if args.print_config:
        print_config(configuration)
        return 0
    return main(config)
