"""What starts an agent: its CAV (:class:`AgentSpec`) and its process (:class:`AgentConfig`).

Kept apart from ``vehicle_agent/agent.py`` so that a launcher can build and pickle them without
importing the MPC (cvxpy): only the agent process itself needs that.

Use::

    spec = AgentSpec.of(scenario, "v03")
    cfg = AgentConfig("tcp/127.0.0.1:7447", run_id, spec, params.to_dict())
"""

from __future__ import annotations

import math

from dataclasses import dataclass

from signalfree.common.errors import ConfigError
from signalfree.common.scenario import DEFAULT_ENTRY_MARGIN_S, Scenario
from signalfree.common.zenoh_security import NodeSecurity


@dataclass(frozen=True)
class AgentSpec:
    vid: str
    vtype: str
    direction: str
    admit_s: float  # scheduled admission into the control zone [s] (the entry rule may hold it)
    v0_mps: float
    entry_margin_s: float = DEFAULT_ENTRY_MARGIN_S  # the scenario's margin over β(0) [s]
    entry_rule: str = "delay"  # the scenario's: "plan" chooses neighbours.entry_hold_plan

    @classmethod
    def of(cls, scenario: Scenario, vid: str) -> AgentSpec:
        """The spec of the scenario's vehicle ``vid`` (KeyError if none), with its margin."""
        v = scenario.vehicle(vid)
        return cls(v.vid, v.vtype, v.direction, v.admit_s, v.v0_mps, scenario.entry_margin_s,
                   scenario.entry_rule)


@dataclass(frozen=True)
class AgentConfig:
    """What one agent process needs (picklable: it crosses the fork server)."""

    endpoint: str  # the router, tcp/127.0.0.1:<port>
    run_id: str
    spec: AgentSpec
    params: dict  # Params.to_dict()
    realtime: float | None = None  # speed-up over real time; None: deterministic sim time
    wall_epoch_s: float = 0.0  # real time (time.time()) at sim time 0, for real-time mode
    wait_timeout_s: float = 120.0  # [s wall] longest wait for a predecessor before giving up
    allow_remote: bool = False  # the --allow-remote opt-in: an endpoint off 127.0.0.1
    # Fault injection (tests): SIGKILL this process right after its plan of step k is handed
    # to the bus, as a crash would; None: never. Whether that last plan leaves the process
    # before the kill is up to Zenoh's transmit queue.
    crash_at_k: int | None = None
    security: NodeSecurity | None = None  # a secure run's credentials (common/zenoh_security)
    # The same as crash_at_k, at the first plan at or past its own sim time crash_at_s (a
    # scenario's [[fault]]); a time after its exit is skipped with a warning.
    crash_at_s: float | None = None
    # the channel on the plans relayed to it (ChannelParams.to_dict()); None: a perfect one
    network: dict | None = None
    # [s wall] how long the process and its token outlive the exit plan: the coordinator
    # takes a token that goes before the CAV's exit plan has been handled as a vanishing; its
    # plans and the tokens come on separate subscriber threads, and under load its plan queue
    # can lag the token by more than its grace (an hour's run on a loaded machine: by 0.7 s).
    # And a coordinator lost before relaying the exit plan is waited for and rejoined
    # (docs/run.md, "Node restarts"). A crash still takes the token at once.
    exit_linger_s: float = 2.0

    def __post_init__(self) -> None:
        if isinstance(self.exit_linger_s, bool) or not isinstance(
                self.exit_linger_s, (int, float)) or not 0 <= self.exit_linger_s < math.inf:
            raise ConfigError(f"exit_linger_s must be a number of seconds >= 0, got "
                              f"{self.exit_linger_s!r}")
        k = self.crash_at_k
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 0):
            raise ConfigError(f"crash_at_k must be an integer >= 0 or None, got {k!r}")
        s = self.crash_at_s
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, float))
                              or not math.isfinite(s) or s < 0):
            raise ConfigError(f"crash_at_s must be a number >= 0 or None, got {s!r}")
