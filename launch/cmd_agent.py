"""``signalfree agent --vid V``: one CAV's agent process on its own (docker-compose, by hand).

The CAV's type, direction, admission time and initial speed come from the scenario (the
paper's default unless ``--scenario`` or the traffic flags say otherwise) by its vid; the
scenario and parameters are resolved as for ``run`` (``launch/node_scenario.py``).
"""

from __future__ import annotations

import argparse

from signalfree.launch.node_scenario import (
    add_scenario_arguments,
    load_configuration,
    node_security,
    print_config,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    p.add_argument("--vid", required=True, help="the CAV's id in the scenario (e.g. v01)")
    p.add_argument("--realtime", type=float, metavar="X", help="real time at X times speed")
    p.add_argument("--wall-epoch", type=float, default=None,
                   help="real-time mode: the wall-clock time (Unix s) of sim time 0")


def agent_config(args: argparse.Namespace, configuration):
    """The :class:`~signalfree.vehicle_agent.agent.AgentConfig` of ``args.vid``."""
    import time

    from signalfree.common.errors import ConfigError
    from signalfree.vehicle_agent.agent import AgentConfig, AgentSpec

    try:
        v = configuration.scenario.vehicle(args.vid)
    except (KeyError, ConfigError):
        raise ConfigError(f"no vehicle {args.vid!r} in the scenario") from None
    spec = AgentSpec.of(configuration.scenario, v.vid)
    epoch = args.wall_epoch if args.wall_epoch is not None else time.time()
    network = configuration.network
    crash_at_s = next((f.at_s for f in configuration.faults
                       if f.kind == "kill" and f.target == spec.vid), None)
    return AgentConfig(args.endpoint, args.run_id, spec, configuration.params.to_dict(),
                       args.realtime, epoch, allow_remote=args.allow_remote,
                       security=node_security(args, spec.vid), crash_at_s=crash_at_s,
                       network=None if network.perfect else network.to_dict())


def command(args: argparse.Namespace) -> int:
    from signalfree.common.zenoh_config import check_endpoint
    from signalfree.vehicle_agent.agent import main

    check_endpoint(args.endpoint, allow_remote=args.allow_remote)
    configuration = load_configuration(args)
    config = agent_config(args, configuration)  # an unknown --vid fails before printing
    if args.print_config:
        print_config(configuration)
        return 0
    return main(config)
