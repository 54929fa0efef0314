"""A whole run in one process: the real coordinator and agents over an in-memory bus.

The same :class:`~signalfree.coordinator.node.Coordinator` and
:class:`~signalfree.vehicle_agent.agent.AgentCore` as the distributed run, on
:class:`~signalfree.common.bus.InMemoryBus`. A deterministic scheduler advances any agent whose
predecessor plans are known, so the applied states are the same as in the multi-process run
(``tests/test_run_e2e.py`` checks it bit for bit). Used by sweeps (``signalfree
study``) and tests; optionally records to MCAP through the real recorder.

Use::

    result = run_inprocess(scenario, params)
    result.plans["v03"]      # every PlanMessage of v03, k = 0..80
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from signalfree.common.access import Access
from signalfree.common.bus import InMemoryBus
from signalfree.common.channel import ChannelParams
from signalfree.common.keys import RunKeys
from signalfree.common.messages import PlanMessage, decode_message
from signalfree.common.params import Params
from signalfree.common.scenario import Scenario, entry_lane_margin_s
from signalfree.common.zenoh_security import COORDINATOR, LAUNCHER, RECORDER, default_nodes
from signalfree.coordinator.node import Coordinator
from signalfree.coordinator.ordering import DEFAULT_ORDER, OrderPolicy
from signalfree.coordinator.plan_check import PlanLimits
from signalfree.vehicle_agent.agent import AgentCore, AgentSpec, channel_for
from signalfree.vehicle_agent.mpc import LocalMpc


@dataclass
class InProcessResult:
    plans: dict[str, list[PlanMessage]] = field(default_factory=dict)
    coordinator: dict = field(default_factory=dict)
    agent_dropped: dict = field(default_factory=dict)
    denied: dict = field(default_factory=dict)  # (node, key) -> messages the access table refused
    ordering: dict = field(default_factory=dict)  # Coordinator.ordering_stats()
    killed: dict = field(default_factory=dict)  # vid -> k of its last plan
    safe_state_steps: dict = field(default_factory=dict)  # vid -> steps on a stale bound
    held_s: dict = field(default_factory=dict)  # vid -> [s] stood at rest in the safe state
    channel_counts: dict = field(default_factory=dict)  # vid -> {"delivered", "lost"}


class MpcPool:
    """Built MPCs kept between in-process runs of one parameter set, renewed for each trip.

    Building a vehicle's MPC (cvxpy's canonicalisation) is 40–80 ms, about a quarter of a
    20-CAV study run's CPU; a run that takes its MPCs from a pool gets them renewed
    (``LocalMpc.renew``: bit for bit a new one) and hands them back at its end. Only the
    parameter set of the latest run is kept (its weights are constants of the problem).

    Use::

        pool = MpcPool()
        run_inprocess(scenario, params, mpc_pool=pool)   # builds 20 MPCs
        run_inprocess(other, params, mpc_pool=pool)      # reuses them
    """

    def __init__(self) -> None:
        self._params: Params | None = None
        self._free: dict[str, list[LocalMpc]] = {}
        self.built = self.reused = 0

    def take(self, vtype: str, params: Params) -> LocalMpc:
        if params != self._params:
            self._params, self._free = params, {}
        free = self._free.get(vtype)
        if free:
            mpc = free.pop()
            mpc.renew()
            self.reused += 1
            return mpc
        self.built += 1
        return LocalMpc(vtype, params)

    def give(self, mpc: LocalMpc) -> None:
        if mpc.p == self._params:
            self._free.setdefault(mpc.vtype, []).append(mpc)


def agent_specs(scenario: Scenario) -> list[AgentSpec]:
    return [AgentSpec.of(scenario, v.vid) for v in scenario.vehicles]


def run_inprocess(scenario: Scenario, params: Params, *, run_id: str = "inproc",
                  record_path: str | None = None, metadata: dict | None = None,
                  progress=None, order: str | OrderPolicy = DEFAULT_ORDER,
                  network: ChannelParams | None = None,
                  kills: Mapping[str, int] | None = None,
                  mpc_pool: MpcPool | None = None) -> InProcessResult:
    """Run ``scenario`` to the end. ``order``: the crossing-order policy, a name of
    ``ORDER_POLICIES`` or an ``OrderPolicy``. ``network``: the channel on every CAV's relayed
    plans (sim time; None: perfect). ``kills``: vid -> k; that agent stops (publishes nothing
    more, its liveliness token goes) right after its plan of step k, as a crashed process
    would."""
    keys = RunKeys(run_id)
    kills = dict(kills or {})
    result = InProcessResult()
    mpcs: dict[str, LocalMpc] = {}
    # Every node on its own handle, under the access table of a secure run: what a node may not
    # say is dropped, as the router would (common/access.py).
    access = Access(run_id, default_nodes(v.vid for v in scenario.vehicles))
    with InMemoryBus(access=access, limits=params.limits) as bus:
        def collect(key: str, payload: bytes) -> None:
            msg = decode_message(payload)
            if isinstance(msg, PlanMessage):
                result.plans.setdefault(msg.vid, []).append(msg)

        bus.node(LAUNCHER).subscribe(keys.all_plans(), collect)
        recorder = writer = None
        if record_path is not None:
            from signalfree.launch.recording import LogWriter
            from signalfree.launch.recorder import Recorder

            writer = LogWriter(record_path)
            for name, data in (metadata or {}).items():
                writer.add_metadata(name, data)
            recorder = Recorder(bus.node(RECORDER), keys, writer, mode="sim")
            recorder.start()
        coordinator = Coordinator(bus.node(COORDINATOR), keys, roster=scenario.roster(),
                                  order=order, road=params.road,
                                  lane_margin_s=entry_lane_margin_s(scenario, params),
                                  plan_limits=PlanLimits.of(params))
        coordinator.start()
        agents = []
        for spec in agent_specs(scenario):
            # One MPC per vehicle, as in the distributed run (its warm state is its own).
            mpc = (LocalMpc(spec.vtype, params) if mpc_pool is None
                   else mpc_pool.take(spec.vtype, params))
            mpcs[spec.vid] = mpc
            agents.append(AgentCore(channel_for(bus.node(spec.vid), keys, spec.vid, network),
                                    keys, spec, params, mpc=mpc, pid=0))
        for agent in agents:
            agent.start()
        pending = list(agents)
        while pending:
            moved = False
            for agent in pending:
                while agent.ready():
                    plan = agent.advance()
                    moved = True
                    if plan is None:  # standing in the safe state; its clock moved on
                        continue
                    if progress is not None:
                        progress()
                    if kills.get(agent.spec.vid) == plan.k and not agent.done:
                        agent.stop()  # killed: no clean-up, no more plans
                        result.killed[agent.spec.vid] = plan.k
                        break
            pending = [a for a in pending if not a.done and a.spec.vid not in result.killed]
            if pending and not moved:
                waiting = {a.spec.vid: sorted(a.tracks) for a in pending}
                raise RuntimeError(f"in-process run stalled; waiting: {waiting}")
        for agent in agents:
            agent.stop()
            result.agent_dropped[agent.spec.vid] = dict(agent.stats.dropped)
            result.safe_state_steps[agent.spec.vid] = agent.safe_state_steps
            result.held_s[agent.spec.vid] = agent.ctl.held_s
            result.channel_counts[agent.spec.vid] = dict(getattr(agent.bus, "counts", {}))
        result.coordinator = coordinator.counters.to_dict()
        result.denied = dict(bus.denied)
        result.ordering = coordinator.ordering_stats()
        coordinator.close()
        if mpc_pool is not None:
            for mpc in mpcs.values():
                mpc_pool.give(mpc)
        if recorder is not None:
            recorder.stop()
            writer.close()
    return result
