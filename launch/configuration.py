"""The one run configuration: (``--params`` file, ``--scenario`` file, CLI flags) -> the final
:class:`~signalfree.common.params.Params` and :class:`~signalfree.common.scenario.Scenario`,
and where each value came from.

Every command that takes parameters or traffic goes through here: ``run``, the node commands
(``coordinator``, ``agent``, ``recorder``, by ``launch/node_scenario.py``), ``solo`` and
``study``. The precedence is the same everywhere; a later level wins:

1. the defaults (``common/params.py``; for the traffic, the paper's scenario:
   ``common.scenario.TRAFFIC_DEFAULTS``), with the ``--formulation`` preset laid over them
   (``common.params.FORMULATIONS``: ``corrected``, the default, or ``paper``, the local problem
   as printed);
2. the ``--params FILE.toml`` file (tables ``road``, ``body``, ``shev``, ``cv``, ``bev``,
   ``weights``, ``solver``);
3. the ``--scenario FILE.toml`` file: its ``[params]`` tables and its traffic keys;
4. the command line: ``--set GROUP.KEY=VALUE`` for a parameter (repeatable), and ``--vehicles``
   or ``--duration`` (sim seconds of Poisson arrivals: a continuous run; not both), ``--rate``,
   ``--seed``, ``--fleet`` for the traffic.

A traffic flag given together with ``--scenario`` is an error naming both (the file says what
the traffic is; two answers would be a guess). The traffic is sampled, or the file's vehicle
list admitted by the entry rule, only once every parameter is final, so the parameters that
shape it (the speed range, t_δ, the mass) are the ones the vehicles then run with. Each level
is checked as it is applied, so an error names the file or the flag that made it; errors are
:class:`~signalfree.common.errors.ConfigError` (unknown keys: ``UnknownKeyError``), exit 2.

Use::

    add_arguments(parser)                      # --formulation --params --scenario --set [...]
    config = from_args(args)                   # a Configuration
    config.params, config.scenario             # the final Params and Scenario
    config.sources["params.road.t_delta_s"]    # "default", "params file p.toml",
                                               # "scenario file s.toml" or "cli --set"
    print(json.dumps(config.to_dict()))        # what --print-config shows
    load(params_file="p.toml", scenario_file="s.toml", settings=["road.t_delta_s=2"])
    load(formulation="paper")                  # the paper's formulation as printed
"""

from __future__ import annotations

import argparse
import copy
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from signalfree.common.channel import ChannelParams
from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.params import FORMULATIONS, Params
from signalfree.common.scenario import (ENTRY_RULES, FLEETS, MAX_VEHICLES, TRAFFIC_DEFAULTS,
                                        Scenario, generate, read_toml)
from signalfree.launch.faults import Fault, parse_faults

DEFAULT = "default"
CLI_SET = "cli --set"
# traffic flag (its dest) -> (its option string, the scenario file's key it stands for)
TRAFFIC_FLAGS: Mapping[str, tuple[str, str]] = {
    "vehicles": ("--vehicles", "n_vehicles"), "duration": ("--duration", "duration_s"),
    "rate": ("--rate", "rate_veh_h_lane"), "seed": ("--seed", "seed"),
    "fleet": ("--fleet", "fleet"), "entry_rule": ("--entry-rule", "entry_rule")}
# channel flag (its dest) -> (its option string, the [network] key it sets)
NETWORK_FLAGS: Mapping[str, tuple[str, str]] = {
    "network": ("--network", "preset"), "loss": ("--loss", "loss"),
    "burst_len": ("--burst-len", "burst_len_msgs"), "delay_ms": ("--delay-ms", "delay_ms"),
    "jitter_ms": ("--jitter-ms", "jitter_ms"), "network_seed": ("--network-seed", "seed")}


def add_network_arguments(parser: argparse.ArgumentParser) -> None:
    """The channel flags (``signalfree run``), over the scenario's ``[network]`` table."""
    from signalfree.common.channel import PRESETS

    g = parser.add_argument_group("channel model (common/channel.py; default: perfect)")
    g.add_argument("--network", choices=tuple(PRESETS), metavar="PRESET",
                   help=f"a named channel: {', '.join(PRESETS)}")
    g.add_argument("--loss", type=float, metavar="P", help="probability a message is lost")
    g.add_argument("--burst-len", type=float, metavar="MSGS",
                   help="mean length of a loss burst (default 3; bursty loss)")
    g.add_argument("--delay-ms", type=float, metavar="D", help="mean delay [ms]")
    g.add_argument("--jitter-ms", type=float, metavar="J", help="uniform jitter ± J [ms]")
    g.add_argument("--network-seed", type=int, metavar="N", help="seed of the channel")


@dataclass(frozen=True)
class Configuration:
    """The final parameters and traffic of a command, and the origin of every value.

    ``scenario`` is None only where no traffic was asked for (``solo`` and ``study`` without
    ``--scenario``). ``sources`` maps a dotted key of :meth:`to_dict` (``params.road.t_delta_s``,
    ``scenario.seed``) to where its value came from: ``"default"``, ``"params file X"``,
    ``"scenario file Y"``, ``"cli --set"`` or ``"cli --seed"`` (etc.).
    """

    params: Params
    scenario: Scenario | None
    sources: Mapping[str, str]
    network: ChannelParams = ChannelParams()  # the channel model (perfect by default)
    faults: tuple[Fault, ...] = ()  # the scenario file's [[fault]] entries

    def to_dict(self) -> dict[str, Any]:
        return {"params": self.params.to_dict(),
                "scenario": None if self.scenario is None else self.scenario.to_dict(),
                "network": self.network.to_dict(),
                "faults": [f.to_dict() for f in self.faults],
                "sources": dict(self.sources)}


def add_arguments(parser: argparse.ArgumentParser, *, traffic: bool = True,
                  scenario_help: str | None = None) -> None:
    """``--formulation``, ``--params``, ``--scenario``, ``--set`` and, with ``traffic``, the
    four traffic flags.

    The traffic flags default to None, so that :func:`from_args` can tell a flag given on the
    command line from its default (and refuse one given with ``--scenario``).
    """
    parser.add_argument("--formulation", choices=tuple(FORMULATIONS), default="corrected",
                        help="corrected (default): the local problem as docs/models.md "
                             "corrects it; paper: as printed (time bounds on Σζ, Euler time, "
                             "eq. 4, relaxed power bounds, eq. 27's SOC term), to show why the "
                             "corrections exist; --params and --set apply over it")
    parser.add_argument("--params", type=Path, metavar="FILE.toml",
                        help="parameter overrides (tables road, body, shev, cv, bev, weights, "
                             "solver); unknown keys are an error")
    parser.add_argument("--scenario", type=Path, metavar="FILE.toml",
                        help=scenario_help or "scenario file: the traffic and its [params] "
                             "(not with --vehicles, --rate, --seed, --fleet)")
    parser.add_argument("--set", action="append", metavar="GROUP.KEY=VALUE", default=None,
                        help="one parameter, over --params and the scenario's [params] "
                             "(repeatable), e.g. --set road.t_delta_s=1.5")
    if traffic:
        d = TRAFFIC_DEFAULTS
        parser.add_argument("--vehicles", type=int, metavar="N",
                            help=f"number of CAVs (default {d['n_vehicles']})")
        parser.add_argument("--duration", type=float, metavar="SECONDS",
                            help="sim seconds of Poisson arrivals instead of a number of CAVs "
                                 "(a continuous run; not with --vehicles)")
        parser.add_argument("--rate", type=float, metavar="VEH_H",
                            help=f"arrivals per lane [veh/h] (default {d['rate_veh_h_lane']:g})")
        parser.add_argument("--seed", type=int, help=f"sampling seed (default {d['seed']})")
        parser.add_argument("--fleet", choices=FLEETS,
                            help=f"vehicle types (default {d['fleet']})")
        parser.add_argument("--entry-rule", choices=ENTRY_RULES,
                            help=f"when a CAV enters (default {d['entry_rule']}, the paper's "
                                 "Assumption 3 headway; plan: as soon as its lane leader's "
                                 "plan lets the MPC's rear-end constraint hold; "
                                 "docs/models.md §5.8)")


def from_args(args: argparse.Namespace, *, traffic: bool = True) -> Configuration:
    """:func:`load` from the arguments of :func:`add_arguments` (those absent count as not
    given). ``traffic=False``: the command has no traffic flags and needs a scenario only if
    ``--scenario`` is given."""
    flags = {name: getattr(args, name, None) for name in TRAFFIC_FLAGS} if traffic else {}
    network = {name: getattr(args, name) for name in NETWORK_FLAGS
               if getattr(args, name, None) is not None}
    return load(formulation=getattr(args, "formulation", None) or "corrected",
                params_file=getattr(args, "params", None),
                scenario_file=getattr(args, "scenario", None),
                settings=getattr(args, "set", None) or (), traffic=traffic,
                network=network, **flags)


def load(*, formulation: str = "corrected", params_file: str | Path | None = None,
         scenario_file: str | Path | None = None, settings: Sequence[str] = (),
         vehicles: int | None = None, rate: float | None = None, seed: int | None = None,
         fleet: str | None = None, duration: float | None = None,
         entry_rule: str | None = None,
         traffic: bool = True, network: Mapping[str, Any] | None = None) -> Configuration:
    """The final configuration; see the module docstring for the precedence.

    ``formulation``: a key of ``common.params.FORMULATIONS`` (``--formulation``).
    ``settings``: ``GROUP.KEY=VALUE`` strings (``--set``); VALUE is read as a TOML value, or
    taken as a bare string when it is not one (``solver.braking_bound=paper``). The traffic
    arguments are the flags' values, None when not given; ``duration`` [s of sim time] samples
    every arrival before it (``common.scenario.arrivals_within``) instead of ``vehicles`` of
    them, and the two together are an error. ``traffic=False``: no scenario unless
    ``scenario_file``. ``network``: the channel flags given (dests of :data:`NETWORK_FLAGS`),
    over the scenario's ``[network]`` table.
    """
    given = {name: value for name, value in
             (("vehicles", vehicles), ("duration", duration), ("rate", rate), ("seed", seed),
              ("fleet", fleet), ("entry_rule", entry_rule))
             if value is not None}
    if given and not traffic:
        raise TypeError("traffic flags given to load(traffic=False)")
    if isinstance(settings, str):
        settings = [settings]
    if vehicles is not None and duration is not None:
        raise ConfigError("--vehicles and --duration: a run is sized by a number of CAVs or "
                          "by a duration of arrivals; give one or the other")
    if scenario_file is not None and given:
        flags = ", ".join(TRAFFIC_FLAGS[name][0] for name in given)
        raise ConfigError(f"--scenario {scenario_file} and {flags}: the scenario file sets the "
                          "traffic; give one or the other")

    merged = Params().to_dict()
    sources = {f"params.{group}.{key}": DEFAULT
               for group, values in merged.items() for key in values}
    if formulation not in FORMULATIONS:
        raise ConfigError(f"--formulation must be one of {', '.join(FORMULATIONS)}, got "
                          f"{formulation!r}")
    origin = f"formulation {formulation}"
    _apply(merged, sources, FORMULATIONS[formulation], origin, f"--formulation {formulation}")
    if params_file is not None:
        origin = f"params file {params_file}"
        _apply(merged, sources, _read_params_file(Path(params_file)), origin, origin)
    file = None
    if scenario_file is not None:
        file = read_toml(scenario_file)
        _apply(merged, sources, file.params, file.where, file.where)
    for text in settings:
        _apply(merged, sources, _parse_setting(text), CLI_SET, f"--set {text}")
    params = Params.from_dict(merged)  # checked level by level in _apply

    traffic_sources: dict[str, str] = {}
    scenario = None
    if file is not None:
        for key in TRAFFIC_DEFAULTS:
            traffic_sources[f"scenario.{key}"] = file.where if key in file.traffic else DEFAULT
        if file.vehicles is not None:
            traffic_sources["scenario.n_vehicles"] = file.where
            traffic_sources["scenario.vehicles"] = file.where
        scenario = file.build(params.road, params.body)
    elif traffic:
        values = dict(TRAFFIC_DEFAULTS)
        for key in TRAFFIC_DEFAULTS:
            traffic_sources[f"scenario.{key}"] = DEFAULT
        for name, value in given.items():
            flag, key = TRAFFIC_FLAGS[name]
            values[key] = _check_flag(flag, value)
            traffic_sources[f"scenario.{key}"] = f"cli {flag}"
        if duration is not None:  # the number of CAVs follows from the duration
            traffic_sources["scenario.n_vehicles"] = "cli --duration"
        try:
            scenario = generate(values["n_vehicles"], values["rate_veh_h_lane"],
                                seed=values["seed"], fleet=values["fleet"], road=params.road,
                                body=params.body, entry_rule=values["entry_rule"],
                                entry_margin_s=values["entry_margin_s"],
                                duration_s=values.get("duration_s"))
        except ConfigError as exc:
            if duration is None:
                raise
            raise ConfigError(f"--duration {duration:g}: {exc}") from None
    channel, network_sources = _network(file, network or {})
    faults: tuple[Fault, ...] = ()
    if file is not None and file.faults:
        faults = parse_faults(file.faults, [v.vid for v in scenario.vehicles], where=file.where)
    return Configuration(params=params, scenario=scenario,
                         sources={**sources, **traffic_sources, **network_sources},
                         network=channel, faults=faults)


def _network(file, flags: Mapping[str, Any]) -> tuple[ChannelParams, dict[str, str]]:
    """The channel: the scenario's ``[network]`` (a preset first, then its keys), then the
    flags (``--network`` preset first, then the others), each level checked as applied."""
    table: dict[str, Any] = {}
    sources: dict[str, str] = {}
    levels = []
    if file is not None and file.network:
        levels.append((file.network, file.where, f"[network] of {file.where}"))
    if flags:
        levels.append(({NETWORK_FLAGS[name][1]: value for name, value in flags.items()},
                       "cli", " ".join(NETWORK_FLAGS[name][0] for name in flags)))
    for layer, source, where in levels:
        layer = dict(layer)
        preset = layer.pop("preset", None)
        if preset is not None:
            table = {"preset": preset}
            sources = {"network.preset": source}
        ChannelParams.from_dict({**table, **layer}, where=where)  # names the level at fault
        table.update(layer)
        sources.update({f"network.{key}": source for key in layer})
    return ChannelParams.from_dict(table), sources


# -- the levels ------------------------------------------------------------------------------

def _read_params_file(path: Path) -> Mapping[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"params file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read params file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"params file {path}: not valid TOML: {exc}") from None


def _apply(merged: dict[str, dict[str, Any]], sources: dict[str, str], layer: Any,
           source: str, where: str) -> None:
    """Lay ``layer`` (Params.to_dict() layout, any subset) over ``merged`` and check the result.

    Its keys are checked first (an unknown key names ``where``); then the merged values, so
    that a value made wrong by this level is reported against it.
    """
    if not isinstance(layer, Mapping):
        raise ConfigError(f"{where}: the parameters must be a table, got {type(layer).__name__}")
    unknown = [str(g) for g in layer if g not in merged]
    if unknown:
        raise UnknownKeyError(f"params of {where}", unknown, list(merged))
    for group, values in layer.items():
        if not isinstance(values, Mapping):
            raise ConfigError(f"{where}: params.{group} must be a table, got "
                              f"{type(values).__name__} {values!r}")
        unknown = [str(k) for k in values if k not in merged[group]]
        if unknown:
            raise UnknownKeyError(f"params.{group} of {where}", unknown, list(merged[group]))
    for group, values in layer.items():
        for key, value in values.items():
            merged[group][key] = copy.deepcopy(value)
            sources[f"params.{group}.{key}"] = source
    try:
        Params.from_dict(merged)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _parse_setting(text: str) -> dict[str, dict[str, Any]]:
    """``GROUP.KEY=VALUE`` -> {GROUP: {KEY: VALUE}}."""
    key, sep, raw = str(text).partition("=")
    parts = key.strip().split(".")
    if not sep or len(parts) != 2 or not all(parts) or not raw.strip():
        raise ConfigError(f"--set {text!r}: expected GROUP.KEY=VALUE, e.g. road.t_delta_s=1.5")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word: a string setting such as solver.braking_bound=paper
    return {parts[0]: {parts[1]: value}}


def _check_flag(flag: str, value: Any) -> Any:
    if flag == "--entry-rule" and value not in ENTRY_RULES:
        raise ConfigError(f"--entry-rule must be one of {', '.join(ENTRY_RULES)}, got {value!r}")
    if flag not in ("--fleet", "--entry-rule") and isinstance(value, bool):
        raise ConfigError(f"{flag} must be a number, got {value!r}")
    if flag == "--vehicles" and not (isinstance(value, int) and 1 <= value <= MAX_VEHICLES):
        raise ConfigError(f"--vehicles must be an integer in [1, {MAX_VEHICLES}], got {value!r}")
    if flag == "--duration" and not (isinstance(value, (int, float)) and math.isfinite(value)
                                     and value > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {value!r}")
    if flag == "--rate" and not (isinstance(value, (int, float)) and math.isfinite(value)
                                 and value > 0):
        raise ConfigError(f"--rate must be a positive number, got {value!r}")
    if flag == "--seed" and not (isinstance(value, int) and value >= 0):
        raise ConfigError(f"--seed must be an integer >= 0, got {value!r}")
    if flag == "--fleet" and value not in FLEETS:
        raise ConfigError(f"--fleet must be one of {', '.join(FLEETS)}, got {value!r}")
    return float(value) if flag in ("--rate", "--duration") else value

