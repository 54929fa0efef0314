"""``signalfree recorder``: the recorder process on its own (docker-compose, by hand).

Its log's ``scenario`` and ``params`` metadata are those of the scenario and parameters
resolved as for ``run`` (``launch/node_scenario.py``: the paper's default unless
``--scenario``, ``--params``, ``--set`` or the traffic flags say otherwise), so a log recorded
by the compose nodes is summarised, audited and replayed like one of ``signalfree run``.
"""

from __future__ import annotations

import argparse

from signalfree.launch.node_scenario import (
    add_config_arguments,
    add_credentials_argument,
    load_configuration,
    node_security,
    print_config,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from signalfree.launch.recorder import build_parser

    build_parser(p, metadata_json=False)
    from signalfree.coordinator.ordering import DEFAULT_ORDER, ORDER_POLICIES

    p.add_argument("--order", choices=ORDER_POLICIES, default=DEFAULT_ORDER,
                   help="the coordinator's crossing-order policy, recorded in the log's params "
                        "(give the coordinator's --order; default: %(default)s)")
    add_credentials_argument(p)
    add_config_arguments(p)


def recorder_config(args: argparse.Namespace, configuration):
    """The :class:`~signalfree.launch.recorder.RecorderConfig`, metadata from
    ``configuration``."""
    from dataclasses import replace

    from signalfree.common.zenoh_security import RECORDER
    from signalfree.launch.analysis.run_metadata import params_record, scenario_record
    from signalfree.launch.recorder import config_from_args

    config = config_from_args(
        args, scenario=scenario_record(configuration.scenario, configuration.params),
        params=params_record(configuration.params, mode=args.mode,
                             extra={"run_id": args.run_id, "order": args.order}))
    return replace(config, security=node_security(args, RECORDER))


def command(args: argparse.Namespace) -> int:
    from signalfree.launch.recorder import main

    configuration = load_configuration(args)
    config = recorder_config(args, configuration)
    if args.print_config:
        print_config(configuration)
        return 0
    return main(config)
