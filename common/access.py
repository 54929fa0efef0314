"""Who may say what on a run's bus: the one table of roles and the keys each may use.

Two enforcers read this table: the router's Zenoh ``access_control`` (built from it by
``zenoh_security.acl_dict``) and :class:`~signalfree.common.bus.InMemoryBus` (a node's handle,
``bus.node(name)``, drops what its role may not publish and delivers it only what its role may
receive), so a unit test on the in-memory bus meets the same rules as a secure run.

Keys are relative to the run prefix ``sf/<run>/``; ``{name}`` stands for the node's own name
(a vehicle's vid).

Use::

    access = Access("r1", {"v01": Role.VEHICLE, "coordinator": Role.COORDINATOR})
    access.may_publish("v01", "sf/r1/cav/v01/plan")     # True
    access.may_publish("v01", "sf/r1/cav/v02/plan")     # False
    access.may_receive("v01", "sf/r1/cav/v01/assign")   # True
"""

from __future__ import annotations

import re
from enum import StrEnum
from typing import Iterable, Mapping

from signalfree.common.errors import ConfigError
from signalfree.common.keys import ROOT, check_id


class Role(StrEnum):
    VEHICLE = "vehicle"
    COORDINATOR = "coordinator"
    RECORDER = "recorder"  # subscribes to everything, declares only its own token
    OBSERVER = "observer"  # the launcher, a live view: subscribes to everything, says nothing
    ROUTER = "router"  # another router of a mesh: forwards everything


# (role) -> relative key expressions; "**" is the whole run.
PUBLISH: dict[Role, tuple[str, ...]] = {
    Role.VEHICLE: ("cav/{name}/announce", "cav/{name}/plan", "cav/{name}/event",
                   "cav/{name}/rejoin"),
    Role.COORDINATOR: ("cav/*/assign", "cav/*/relay", "coord/event"),
    Role.RECORDER: (),
    Role.OBSERVER: (),
    Role.ROUTER: ("**",),
}
TOKENS: dict[Role, tuple[str, ...]] = {
    Role.VEHICLE: ("cav/{name}/alive",),
    Role.COORDINATOR: ("coord/alive",),
    Role.RECORDER: ("recorder/alive",),
    Role.OBSERVER: (),
    Role.ROUTER: ("**",),
}
RECEIVE: dict[Role, tuple[str, ...]] = {
    Role.VEHICLE: ("cav/{name}/assign", "cav/{name}/relay"),
    Role.COORDINATOR: ("cav/*/announce", "cav/*/plan", "cav/*/rejoin"),
    Role.RECORDER: ("**",),
    Role.OBSERVER: ("**",),
    Role.ROUTER: ("**",),
}
WATCH: dict[Role, tuple[str, ...]] = {  # liveliness tokens a role may see
    Role.VEHICLE: ("coord/alive",),
    Role.COORDINATOR: ("cav/*/alive",),
    Role.RECORDER: ("**",),
    Role.OBSERVER: ("**",),
    Role.ROUTER: ("**",),
}


def keys_for(run_id: str, table: Mapping[Role, tuple[str, ...]], role: Role,
             name: str) -> list[str]:
    """The full key expressions of ``table`` for node ``name`` of ``role``."""
    prefix = f"{ROOT}/{check_id('run id', run_id)}"
    return [f"{prefix}/{k.format(name=name)}" for k in table[role]]


def _regex(exprs: Iterable[str]) -> re.Pattern[str]:
    from signalfree.common.bus import key_expr_regex

    parts = [key_expr_regex(e).pattern for e in exprs]
    return re.compile("|".join(f"(?:{p})" for p in parts) if parts else r"(?!)")


class Access:
    """One run's table: which of its nodes may publish, declare, receive and watch which key."""

    def __init__(self, run_id: str, nodes: Mapping[str, Role]) -> None:
        self.run_id = check_id("run id", run_id)
        self.nodes = {check_id("node name", n): Role(r) for n, r in nodes.items()}
        self._rx: dict[tuple[str, str], re.Pattern[str]] = {}
        for name, role in self.nodes.items():
            for what, table in (("publish", PUBLISH), ("token", TOKENS),
                                ("receive", RECEIVE), ("watch", WATCH)):
                self._rx[(what, name)] = _regex(keys_for(run_id, table, role, name))

    def _may(self, what: str, name: str, key: str) -> bool:
        rx = self._rx.get((what, name))
        if rx is None:
            raise ConfigError(f"no node {name!r} in the access table of run {self.run_id}")
        return rx.match(key) is not None

    def may_publish(self, name: str, key: str) -> bool:
        return self._may("publish", name, key)

    def may_token(self, name: str, key: str) -> bool:
        return self._may("token", name, key)

    def may_receive(self, name: str, key: str) -> bool:
        return self._may("receive", name, key)

    def may_watch(self, name: str, key: str) -> bool:
        return self._may("watch", name, key)
