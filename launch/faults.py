"""Fault schedules: the ``[[fault]]`` entries of a scenario file, checked against its traffic.

A fault is ``{kind = "kill", target = "v03", at_s = 42.0}``: the CAV ``target`` dies as a
``kill -9`` would right after its first plan at or past its own sim time ``at_s``
(``AgentConfig.crash_at_s`` in a multi-process run; in-process, the agent stops publishing and
its liveliness token goes). Only CAVs can be targets here: killing the coordinator, recorder or
router needs the launcher's supervision (issue 11, item 5), which this module does not provide;
such a target is refused (exit 2) rather than ignored. ``restart`` is accepted for the format of
issue 11 and must be false for a CAV (a dead CAV is not restarted).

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
_FAULT_KEYS = ("kind", "target", "at_s", "restart")


@dataclass(frozen=True)
class Fault:
    kind: str  # "kill"
    target: str  # a vehicle id
    at_s: float  # [s sim] the target's own sim time

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "target": self.target, "at_s": self.at_s}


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
        if target in NODE_TARGETS:
            raise ConfigError(f"{label}: killing the {target} is not supported (no node "
                              "supervision yet); targets are vehicle ids")
        if not isinstance(target, str) or target not in known:
            raise ConfigError(f"{label}: target {target!r} is not a vehicle of the scenario")
        if isinstance(at_s, bool) or not isinstance(at_s, (int, float)) \
                or not math.isfinite(at_s) or at_s < 0:
            raise ConfigError(f"{label}: at_s must be a number >= 0, got {at_s!r}")
        restart = entry.get("restart", False)
        if restart is not False:
            raise ConfigError(f"{label}: restart must be false for a vehicle (a dead CAV is "
                              f"not restarted), got {restart!r}")
        if any(f.target == target for f in out):
            raise ConfigError(f"{label}: {target} has two faults")
        out.append(Fault(kind, target, float(at_s)))
    return tuple(out)
