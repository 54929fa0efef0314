"""Fault schedules: the ``[[fault]]`` entries of a scenario file, checked against its traffic.

A fault is ``{kind = "kill", target = "v03", at_s = 42.0}``: the CAV ``target`` dies as a
``kill -9`` would right after its first plan at or past its own sim time ``at_s``
(``AgentConfig.crash_at_s`` in a multi-process run; in-process, the agent stops publishing and
its liveliness token goes). ``target = "recorder"`` or ``"router"`` kills that node once the
run's sim time (the latest plan time the launcher has seen) reaches ``at_s``; the launcher
restarts it unless ``restart = false`` (``launch/node_faults.py``; the default for nodes is true).
``target = "coordinator"`` kills -9 the coordinator at that time; the launcher restarts it
(``launch/node_supervisor.py``: its third crash is not restarted, exit code 3) and the
restarted coordinator rebuilds its books from the agents (``docs/coordinator.md``,
"Restart"). ``restart`` must be false for a CAV (a dead CAV is not restarted).

A fault at a time the target is not on the road (before its admission, after its exit) is
skipped with a logged warning when it comes due, as the issue asks; a target that is not in
the scenario is an error.

Use::

    faults = parse_faults(scenario_file.faults, scenario, where="scenario file s.toml")
    crash_at_s = {f.target: f.at_s for f in faults}
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from signalfree.common.errors import ConfigError, UnknownKeyError

FAULT_KINDS = ("kill",)
NODE_TARGETS = ("coordinator", "recorder", "router")
# launch/node_faults.py carries them out (recorder, coordinator: launch/node_supervisor.py)
SUPPORTED_NODE_TARGETS = ("coordinator", "recorder", "router")
_FAULT_KEYS = ("kind", "target", "at_s", "restart")


@dataclass(frozen=True)
class Fault:
    kind: str  # "kill"
    target: str  # a vehicle id, or a node of SUPPORTED_NODE_TARGETS
    at_s: float  # [s sim] the target's own sim time (a node: the run's)
    restart: bool = False  # whether the launcher restarts the node (never a CAV)

    @property
    def on_node(self) -> bool:
        return self.target in NODE_TARGETS

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "target": self.target, "at_s": self.at_s,
                "restart": self.restart}


def parse_faults(entries: Sequence[Mapping[str, Any]], vids: Sequence[str], *,
                 where: str) -> tuple[Fault, ...]:
    """The checked faults of ``entries`` for a scenario whose vehicles are ``vids``."""
    out: list[Fault] = []
    known = set(vids)
    for i, entry in enumerate(entries):
        label = f"{where}: fault #{i + 1}"
        unknown = [str(k) for k in entry if k not in _FAULT_KEYS]
        if unknown:
            raise UnknownKeyError(label, unknown, list(_FAULT_KEYS))
        for key in ("kind", "target", "at_s"):
            if key not in entry:
                raise ConfigError(f"{label}: needs {key!r}")
        kind, target, at_s = entry["kind"], entry["target"], entry["at_s"]
        if kind not in FAULT_KINDS:
            raise ConfigError(f"{label}: kind must be one of {', '.join(FAULT_KINDS)}, "
                              f"got {kind!r}")
        if target in NODE_TARGETS and target not in SUPPORTED_NODE_TARGETS:
            raise ConfigError(f"{label}: killing the {target} is not supported yet; targets "
                              f"are vehicle ids and {', '.join(SUPPORTED_NODE_TARGETS)}")
        node = target in NODE_TARGETS
        if not node and (not isinstance(target, str) or target not in known):
            raise ConfigError(f"{label}: target {target!r} is not a vehicle of the scenario")
        if isinstance(at_s, bool) or not isinstance(at_s, (int, float)) \
                or not math.isfinite(at_s) or at_s < 0:
            raise ConfigError(f"{label}: at_s must be a number >= 0, got {at_s!r}")
        restart = entry.get("restart", node)
        if not isinstance(restart, bool):
            raise ConfigError(f"{label}: restart must be true or false, got {restart!r}")
        if restart and not node:
            raise ConfigError(f"{label}: restart must be false for a vehicle (a dead CAV is "
                              f"not restarted), got {restart!r}")
        if any(f.target == target for f in out) and not node:
            raise ConfigError(f"{label}: {target} has two faults")
        out.append(Fault(kind, target, float(at_s), restart))
    return tuple(out)
