"""``signalfree agent --vid V``: one CAV's agent process on its own (docker-compose, by hand).

The CAV's type, direction, admission time and initial speed come from the scenario (the
paper's default unless ``--scenario``) by its vid.
"""

from __future__ import annotations

import argparse

from signalfree.launch.node_scenario import add_scenario_arguments, load_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    p.add_argument("--vid", required=True, help="the CAV's id in the scenario (e.g. v01)")
    p.add_argument("--realtime", type=float, metavar="X", help="real time at X times speed")
    p.add_argument("--wall-epoch", type=float, default=None,
                   help="real-time mode: the wall-clock time (Unix s) of sim time 0")


def command(args: argparse.Namespace) -> int:
    import time

    from signalfree.common.errors import ConfigError
    from signalfree.common.zenoh_config import check_endpoint
    from signalfree.vehicle_agent.agent import AgentConfig, AgentSpec, main

    check_endpoint(args.endpoint, allow_hostname=args.docker)
    scenario, params = load_scenario(args)
    try:
        v = scenario.vehicle(args.vid)
    except (KeyError, ConfigError):
        raise ConfigError(f"no vehicle {args.vid!r} in the scenario") from None
    spec = AgentSpec.of(scenario, v.vid)
    epoch = args.wall_epoch if args.wall_epoch is not None else time.time()
    return main(AgentConfig(args.endpoint, args.run_id, spec, params.to_dict(),
                            args.realtime, epoch, allow_hostname=args.docker))
