"""Every Zenoh key expression of signalfree, under one run-id prefix.

A live run and a replay of it use different run ids, so they never collide. Never write a key
as a string literal elsewhere: build it here.

Use::

    keys = RunKeys("r1a2b3")
    keys.plan("v03")        # 'sf/r1a2b3/cav/v03/plan'
    keys.all_plans()        # 'sf/r1a2b3/cav/*/plan'
    keys.agent_event("v03") # 'sf/r1a2b3/cav/v03/event' (the coordinator's: keys.event())
    keys.everything()       # 'sf/r1a2b3/**'  (what the recorder subscribes to)
    parse_key('sf/r1a2b3/cav/v03/plan')   # ParsedKey(run_id='r1a2b3', vid='v03', kind='plan')

Parsing a key (which run, which vehicle, which kind of topic) is :func:`parse_key`'s job, here
and nowhere else.
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass

from signalfree.common.errors import ConfigError

ROOT = "sf"
_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def new_run_id() -> str:
    return "r" + secrets.token_hex(4)


def check_id(kind: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise ConfigError(f"bad {kind} {value!r}: use 1-64 letters, digits, '-' or '_'")
    return value


@dataclass(frozen=True)
class RunKeys:
    run_id: str

    def __post_init__(self) -> None:
        check_id("run id", self.run_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    # agent -> coordinator / everyone
    def announce(self, vid: str) -> str:
        return f"{self.prefix}/cav/{vid}/announce"

    def plan(self, vid: str) -> str:
        return f"{self.prefix}/cav/{vid}/plan"

    def rejoin(self, vid: str) -> str:
        """An agent's RejoinMessages to a restarted coordinator."""
        return f"{self.prefix}/cav/{vid}/rejoin"

    def alive(self, vid: str) -> str:
        """Liveliness token of an agent."""
        return f"{self.prefix}/cav/{vid}/alive"

    # coordinator -> agent
    def assign(self, vid: str) -> str:
        return f"{self.prefix}/cav/{vid}/assign"

    def relay(self, vid: str) -> str:
        """Predecessor plans relayed by the coordinator to ``vid``."""
        return f"{self.prefix}/cav/{vid}/relay"

    def agent_event(self, vid: str) -> str:
        """Events an agent publishes about itself (one key per CAV, so the router's access
        control can let each agent publish its own and nobody else's)."""
        return f"{self.prefix}/cav/{vid}/event"

    def event(self) -> str:
        """The coordinator's events."""
        return f"{self.prefix}/coord/event"

    def coordinator_alive(self) -> str:
        return f"{self.prefix}/coord/alive"

    def recorder_alive(self) -> str:
        return f"{self.prefix}/recorder/alive"

    # router -> router (``launch/mesh.py``: readiness of ``run --routers N``)
    def mesh_router(self, index: int) -> str:
        """Liveliness token of the run's router number ``index`` (0: the hub)."""
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ConfigError(f"router index must be an integer >= 0, got {index!r}")
        return f"{self.prefix}/mesh/router/{index}"

    def mesh_routers(self) -> str:
        return f"{self.prefix}/mesh/router/*"

    def mesh_probe(self, index: int) -> str:
        """A data probe published by the run's router number ``index``."""
        return self.mesh_router(index).replace("/mesh/router/", "/mesh/probe/")

    def mesh_probes(self) -> str:
        return f"{self.prefix}/mesh/probe/*"

    # wildcards
    def all_announces(self) -> str:
        return f"{self.prefix}/cav/*/announce"

    def all_plans(self) -> str:
        return f"{self.prefix}/cav/*/plan"

    def all_rejoins(self) -> str:
        return f"{self.prefix}/cav/*/rejoin"

    def all_relays(self) -> str:
        return f"{self.prefix}/cav/*/relay"

    def all_agent_events(self) -> str:
        return f"{self.prefix}/cav/*/event"

    def all_alive(self) -> str:
        return f"{self.prefix}/cav/*/alive"

    def everything(self) -> str:
        return f"{self.prefix}/**"

    def is_relay(self, key: str) -> bool:
        """Whether ``key`` is a relay key of this run (``relay(vid)`` for some vid)."""
        return key.endswith("/relay") and key.startswith(self.prefix + "/cav/") \
            and key.count("/") == self.prefix.count("/") + 3

    def strip(self, key: str) -> str:
        """The key without the run prefix (``cav/v03/plan``): stable across runs."""
        p = self.prefix + "/"
        return key[len(p):] if key.startswith(p) else key


@dataclass(frozen=True)
class ParsedKey:
    """What a key expression of a run says: the run, the vehicle (if any), the kind of topic.

    ``kind`` is one of :data:`CAV_KINDS` for ``sf/<run>/cav/<vid>/<kind>`` (``"event"``
    there: an agent's own events), ``"event"`` or ``"coordinator_alive"`` for
    ``sf/<run>/coord/...``, ``"recorder_alive"``, or ``None`` for
    a key of the run that is none of these.
    """

    run_id: str
    vid: str | None
    kind: str | None


CAV_KINDS = ("announce", "plan", "alive", "assign", "relay", "event", "rejoin")
_NODE_KINDS = {("coord", "event"): "event", ("coord", "alive"): "coordinator_alive",
               ("recorder", "alive"): "recorder_alive"}


def parse_key(key: str) -> ParsedKey | None:
    """Parse a signalfree key (``sf/<run>/...``); None when it is not one."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT or not parts[1]:
        return None
    run_id, rest = parts[1], parts[2:]
    if len(rest) == 3 and rest[0] == "cav" and rest[1]:
        return ParsedKey(run_id, rest[1], rest[2] if rest[2] in CAV_KINDS else None)
    return ParsedKey(run_id, None, _NODE_KINDS.get(tuple(rest)) if len(rest) == 2 else None)


def split_topic(key: str) -> tuple[str, str] | None:
    """(run id, the key without its run prefix) of ``sf/<run_id>/...``, else None."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def vid_of(key: str) -> str | None:
    """The vehicle id in a ``sf/<run>/cav/<vid>/<kind>`` key, else None."""
    parsed = parse_key(key)
    return None if parsed is None else parsed.vid
