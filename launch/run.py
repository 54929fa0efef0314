"""``signalfree run``: the distributed run — router, recorder, coordinator and N agent processes.

With no arguments it runs the paper's scenario (20 CAVs, 700 veh/h per lane, seed 1, mixed
fleet) deterministically and writes one MCAP log. The pieces:

1. The BLAS thread count is set to one and a multiprocessing *fork server* is started with
   ``signalfree.vehicle_agent.prewarm`` preloaded (cvxpy imported, one MPC per type built),
   before this process opens any Zenoh session. Every node is forked from it, so an agent is
   ready to solve within milliseconds of being started.
   The last preload calls ``gc.freeze()`` (``launch/gc_freeze.py``).
2. This process opens the router (a Python Zenoh session in router mode on a free
   ``tcp/127.0.0.1`` port, multicast scouting off) and a client session for progress. With
   ``--routers N`` it opens N linked routers instead (``launch/mesh.py``: a star on loopback,
   standing in for N hosts) and waits until every router sees every other one (liveliness
   tokens and data probes; after 30 s: one line, exit code 3); the recorder, the coordinator
   and this process use router 0, the agents the others, round-robin.
3. The recorder, then the coordinator are started, each waited for through its liveliness
   token, never a sleep. Each runs under a ``NodeSupervisor``
   (``launch/node_supervisor.py``): restarted when it crashes (or a ``[[fault]]`` kills it,
   ``launch/node_faults.py``, which also crashes routers), given up at its third crash (exit
   code 3); a restarted recorder continues the log as a new part. Every node dies with this process
   (``launch/parent_death.py``). Then the agents are started over the run, each shortly before its
   CAV is admitted, and reaped once it has left (``launch/supervisor.py`` has the start
   trigger of each time mode): only the CAVs in the control zone and a small lead have a
   process at any time, so hours of traffic run in flat memory. An agent announces itself
   once the coordinator's token is there.
4. Agents exit after L+S; the recorder closes the log once every CAV's end is recorded (its
   exit plan, or the coordinator's ``vanished`` event for one that crashed).
5. The summary is computed from the log itself (``launch/analysis/summary.py``, on the log's
   assessment) and printed; the exit
   code is 0, or 1 if the safety verdict found a violation (2: bad input, 3: other failure).

Deterministic mode (default): the coordinator orders CAVs by the scenario's admission times
and each agent waits for the predecessor plans current at its own sim time, so two runs with
the same seed give bit-identical applied states. ``--realtime X``: paced by the wall clock at X
times real time, each CAV using the latest plans; not deterministic.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from signalfree.launch.mesh import MESH_TIMEOUT_S
from signalfree.launch.node_faults import NodeFaults
from signalfree.launch.supervisor import DEFAULT_LEAD_S, AgentSupervisor

log = logging.getLogger(__name__)

RECORDER_END_TIMEOUT_S = 60.0  # [s wall] safety net for the recorder's own stop
START_MARGIN_WALL_S = 2.0  # [s wall] real time: from the launch to sim time 0

SECURE_DEFAULT = False  # docs/security.md: the measured cost of --secure

BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
            "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from signalfree.launch.configuration import add_arguments as add_configuration

    from signalfree.launch.configuration import add_network_arguments

    add_configuration(p)  # --params --scenario --set --vehicles --rate --seed --fleet
    add_network_arguments(p)  # --network --loss --burst-len --delay-ms --jitter-ms
    p.add_argument("--out", type=Path, help="log file (default signalfree-<run id>.mcap)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    from signalfree.launch.recorder import add_split_arguments

    add_split_arguments(p)  # --max-log-duration, --max-log-size (checked by split_limits)
    p.add_argument("--realtime", type=float, metavar="X",
                   help="pace by the wall clock at X times real time (not deterministic)")
    from signalfree.coordinator.ordering import DEFAULT_ORDER, ORDER_POLICIES

    p.add_argument("--order", choices=ORDER_POLICIES, default=DEFAULT_ORDER,
                   help="crossing-order policy of the coordinator (default: %(default)s, the "
                        "paper's; docs/coordinator.md)")
    p.add_argument("--price", default="2022-10", help="price period for the costs")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--print-config", action="store_true",
                   help="print the scenario, parameters (and where each value came from) "
                        "and Zenoh configs, and exit")
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve the run live to Foxglove on ws://127.0.0.1:PORT")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after [s wall]")
    p.add_argument("--routers", type=int, default=1, metavar="N",
                   help="N linked routers on loopback, standing in for N hosts (1..8, "
                        "default 1): coordinator and recorder on the first, the agents "
                        "round-robin on the others (launch/mesh.py)")
    p.add_argument("--start-lead", type=float, default=DEFAULT_LEAD_S, metavar="SECONDS",
                   help="start each agent this many sim seconds before its CAV is admitted "
                        f"(default {DEFAULT_LEAD_S:g}; docs/run.md, 'Agent processes')")
    p.add_argument("--no-progress", action="store_true")
    secure = p.add_mutually_exclusive_group()
    secure.add_argument("--secure", dest="secure", action="store_true", default=SECURE_DEFAULT,
                        help="per-run credentials, the router's access control and mutual TLS"
                             + (" (default)" if SECURE_DEFAULT else ""))
    secure.add_argument("--no-secure", dest="secure", action="store_false",
                        help="plain TCP on 127.0.0.1, anyone on the host may join"
                             + ("" if SECURE_DEFAULT else " (default)"))
    p.add_argument("--credentials", type=Path, metavar="DIR",
                   help="use the materials in DIR (`signalfree credentials --out DIR`) instead "
                        "of new ones; implies --secure, and the run takes DIR's run id")


@dataclass(frozen=True)
class RunConfig:
    scenario: object  # common.scenario.Scenario
    params: object  # common.params.Params
    out: Path
    run_id: str
    realtime: float | None = None
    price_period: str = "2022-10"
    timeout_s: float = 600.0
    progress: bool = True
    foxglove_port: int | None = None
    overwrite: bool = False
    # Fault injection (tests). kill_after: {vid: k}, that agent SIGKILLs itself right after
    # publishing its plan of step k (AgentConfig.crash_at_k). kill_recorder_at_plans: the
    # launcher kills -9 the recorder once the log on disk holds at least this many plans.
    kill_after: dict = field(default_factory=dict)
    kill_recorder_at_plans: int | None = None
    # The channel on every CAV's relayed plans (common.channel.ChannelParams; None: perfect)
    # and the scenario's faults (launch.faults.Fault: kill a CAV at its own sim time, or the
    # coordinator at the run's sim time, restarted unless the fault says restart = false).
    network: object | None = None
    faults: tuple = ()
    recorder_flush_interval_s: float = 1.0  # [s wall] RecorderConfig.flush_interval_s
    measure_relay: bool = False  # benchmarks: receipt time of every plan and of its relays
    routers: int = 1  # linked routers on loopback (launch/mesh.py), 1..8
    mesh_timeout_s: float = MESH_TIMEOUT_S  # [s wall] wait for the mesh, then exit code 3
    start_lead_s: float = DEFAULT_LEAD_S  # [s sim] an agent starts this far before admission
    # [s wall] how long an agent's process outlives its exit plan (AgentConfig.exit_linger_s);
    # None: the agent's default
    agent_exit_linger_s: float | None = None
    # benchmarks: called with the AgentSupervisor on every turn of the launcher's loop
    observer: object = None
    # benchmarks/attacks.py: called with the routers' endpoints once they listen, before any
    # node starts (an attacker joins there; with ``credentials`` it may hold a vehicle's)
    on_routers: object = None
    sources: dict = field(default_factory=dict)  # configuration.Configuration.sources
    secure: bool = SECURE_DEFAULT  # credentials, access control and TLS (common/zenoh_security)
    credentials: Path | None = None  # a materials folder to use; None: new ones per run
    max_log_duration_s: float | None = None  # [s of log time] RecorderConfig's, splits the log
    max_log_size_mb: float | None = None  # [MB] RecorderConfig's
    order: str = "fifo"  # crossing-order policy (coordinator/ordering.py, ORDER_POLICIES)
    # rewrite the closed log in log-time order (recording.compact: ~40 % smaller; the same
    # messages in the same order for every reader)
    compact_log: bool = True


def build_config(args: argparse.Namespace) -> RunConfig:
    from signalfree.common.errors import ConfigError
    from signalfree.common.keys import new_run_id
    from signalfree.launch.configuration import from_args

    configuration = from_args(args)
    if args.realtime is not None and not (math.isfinite(args.realtime) and args.realtime > 0):
        raise ConfigError(f"--realtime X needs a finite X > 0, got {args.realtime}")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ConfigError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    if args.foxglove is not None and not 1 <= args.foxglove <= 65535:
        raise ConfigError(f"--foxglove PORT must be in [1, 65535], got {args.foxglove}")
    if not (math.isfinite(args.start_lead) and args.start_lead >= 0):
        raise ConfigError(f"--start-lead must be a number of seconds >= 0, got {args.start_lead}")
    run_id = new_run_id()
    credentials = getattr(args, "credentials", None)
    secure = bool(getattr(args, "secure", SECURE_DEFAULT)) or credentials is not None
    if credentials is not None:
        materials = _check_materials(credentials, configuration.scenario)
        run_id = materials.run_id
    out = args.out or Path(f"signalfree-{run_id}.mcap")
    if out.is_dir():
        raise ConfigError(f"--out {out} is a directory; give a file name")
    if out.exists() and not args.overwrite:
        raise ConfigError(f"{out} exists (use --overwrite or another --out)")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: no such folder {out.parent} (create it first)")
    from signalfree.launch.analysis.prices import price
    from signalfree.launch.recorder import split_limits

    price(args.price)  # an unknown period is a ConfigError now, not after the run
    from signalfree.launch.mesh import check_router_count

    if args.order != "fifo" and any(f.target == "coordinator" for f in configuration.faults):
        raise ConfigError(f"a [[fault]] on the coordinator needs --order fifo: a restarted "
                          f"coordinator does not rebuild the {args.order} order book")
    if args.order != "fifo" and args.realtime is not None:
        raise ConfigError(f"--order {args.order} reorders CAVs: it needs the deterministic "
                          "mode (no --realtime)")
    return RunConfig(configuration.scenario, configuration.params, out, run_id, args.realtime,
                     args.price, args.timeout, not args.no_progress and not args.json,
                     args.foxglove, args.overwrite, sources=dict(configuration.sources),
                     routers=check_router_count(args.routers), order=args.order,
                     start_lead_s=args.start_lead, **split_limits(args),
                     secure=secure, credentials=credentials,
                     network=configuration.network, faults=configuration.faults)


def _check_materials(folder: Path, scenario):
    """The materials in ``folder``, every node's files checked (CredentialsError naming the
    node and the file), and a node for every vehicle of ``scenario``."""
    from signalfree.common.errors import CredentialsError
    from signalfree.common.zenoh_security import (
        MANIFEST,
        check_node,
        check_router,
        load_materials,
    )

    materials = load_materials(folder)
    for v in scenario.vehicles:
        if v.vid not in materials.nodes:
            raise CredentialsError(v.vid, folder / MANIFEST, "no credentials for this vehicle")
    check_router(materials)
    for name in materials.nodes:
        check_node(materials.node(name))
    return materials


def _run_materials(config: RunConfig, folder: Path):
    """The one place a run's security materials come from: None for a plain run, the given
    folder (checked), or new ones in ``folder`` for this run's id and vehicles."""
    if not config.secure:
        return None
    if config.credentials is not None:
        return _check_materials(config.credentials, config.scenario)
    from signalfree.common.zenoh_security import create_materials

    return create_materials(folder, config.run_id, [v.vid for v in config.scenario.vehicles],
                            tls=True)


def print_config(config: RunConfig) -> None:
    from signalfree.common.zenoh_config import client_config_dict, config_text, router_config_dict

    print(json.dumps({
        "run_id": config.run_id, "out": str(config.out),
        "mode": "realtime" if config.realtime else "deterministic",
        "realtime": config.realtime,
        "order": config.order,
        "scenario": config.scenario.to_dict(),
        "params": config.params.to_dict(),
        "network": None if config.network is None else config.network.to_dict(),
        "faults": [f.to_dict() for f in config.faults],
        "sources": config.sources,
        "secure": config.secure,
        "zenoh": {"router": json.loads(config_text(router_config_dict(7447))),
                  "client": json.loads(config_text(client_config_dict("tcp/127.0.0.1:7447")))},
        "mesh": _mesh_description(config),
    }, indent=2))


def _mesh_description(config: RunConfig) -> dict:
    """``--print-config``'s view of the mesh (launch/mesh.py), with example ports from 7447:
    each router's Zenoh config and the nodes that connect to it."""
    from signalfree.common.zenoh_config import config_text, endpoint_for, router_config_dict
    from signalfree.launch.mesh import agent_router

    n = config.routers
    vids = [v.vid for v in config.scenario.vehicles]
    routers = []
    for i in range(n):
        connect = [endpoint_for(7447)] if i else []
        routers.append({
            "config": json.loads(config_text(router_config_dict(7447 + i, connect=connect))),
            "nodes": (["launcher", "recorder", "coordinator"] if i == 0 else [])
            + [vid for j, vid in enumerate(vids) if agent_router(j, n) == i]})
    return {"topology": "star", "routers": routers}


def command(args: argparse.Namespace) -> int:
    config = build_config(args)
    if args.print_config:
        print_config(config)
        return 0
    summary, code = main(config)
    summary.pop("_stats", None)  # raw measurements for the benchmark, not for the user
    from signalfree.launch.analysis.summary import format_summary

    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(format_summary(summary))
        for r in (summary.get("run") or {}).get("restarts") or ():
            print(f"restarted: the {r['node']} after crash {r['crash']} (exit code "
                  f"{r['exitcode']}{', a fault' if r['injected'] else ''}), back "
                  f"{r['restarted_wall_s'] - r['crash_wall_s']:.2f} s after it was seen")
        agents = (summary.get("run") or {}).get("agent_processes")
        if agents:
            print(f"agent processes: peak {agents['live_peak']} alive at once, mean "
                  f"{agents['live_mean']:.1f} over the wall time ({agents['agents']} CAVs)")
        print(f"log: {config.out}")
    failure = (summary.get("run") or {}).get("node_failure")
    if failure:
        print(f"NodeFailure: {failure}", file=sys.stderr)
    return code


# -- process targets (run in children forked by the fork server) -------------------------
CPU_REPORT_ENV = "SIGNALFREE_CPU_REPORT"  # benchmarks: a folder each node writes its CPU time to


def _exit(name: str, code: int) -> None:
    folder = os.environ.get(CPU_REPORT_ENV)
    if folder:
        Path(folder, f"{name}.json").write_text(json.dumps(
            {"name": name, "cpu_s": time.process_time(), "pid": os.getpid(),
             "threads": _thread_cpu_s()}))
    sys.exit(code)


def _thread_cpu_s() -> dict[str, float]:
    """This process's CPU time by thread name, digits dropped [s] (benchmarks): the main
    thread is ``main``, Zenoh's runtime threads have their own names."""
    ticks = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                head, rest = fh.read().rsplit(")", 1)
        except OSError:
            continue
        fields = rest.split()
        name = "main" if int(tid) == os.getpid() else \
            head.split("(", 1)[1].rstrip("0123456789-_") or "?"
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / ticks
    return out


def _agent_target(cfg) -> None:
    from signalfree.launch.parent_death import die_with_parent
    from signalfree.vehicle_agent.agent import main as agent_main

    die_with_parent()

    _exit(cfg.spec.vid, agent_main(cfg))


def _coordinator_target(cfg) -> None:
    from signalfree.coordinator.node import main as coordinator_main
    from signalfree.launch.parent_death import die_with_parent

    die_with_parent()

    _exit("coordinator", coordinator_main(cfg))


def _recorder_target(cfg) -> None:
    import signal

    from signalfree.launch.parent_death import die_with_parent
    from signalfree.launch.recorder import main as recorder_main

    die_with_parent(signal.SIGTERM)  # it closes the log on SIGTERM

    sys.stdout = open(os.devnull, "w")  # its status lines would mix with the run's output
    _exit("recorder", recorder_main(cfg))


# -- the launcher --------------------------------------------------------------------------
class _Watch:
    """What the launcher sees on the bus: readiness tokens and progress."""

    def __init__(self, *, measure_relay: bool = False) -> None:
        self.cond = threading.Condition()
        self.alive: set[str] = set()
        self.appeared: dict[str, int] = {}  # key -> times its token appeared (restarts)
        self.on_gone = None  # called with a key whose token went, outside the lock
        self.plans = 0
        self.exits = 0  # exit plans seen
        self.exited: set[str] = set()  # CAVs whose exit plan was seen
        self.t_max = 0.0  # [s sim] the run's sim time: the latest plan time seen
        self.on_stamp = None  # called with each plan's PlanStamp, outside the lock
        self.measure_relay = measure_relay
        self.seen_at: dict[tuple[str, int], float] = {}  # (vid, k) -> wall time a plan arrived
        self.relay_latency_s: list[float] = []

    def token(self, key: str) -> None:
        with self.cond:
            self.alive.add(key)
            self.appeared[key] = self.appeared.get(key, 0) + 1
            self.cond.notify_all()

    def gone(self, key: str) -> None:
        with self.cond:
            self.alive.discard(key)
            self.cond.notify_all()
        if self.on_gone is not None:
            self.on_gone(key)

    def plan(self, key: str, payload: bytes) -> None:
        """A plan: only its stamp (vid, k, t, status) is decoded; the launcher never uses the
        plan itself (the coordinator and the recorder check it)."""
        from signalfree.common.messages import STATUS_EXIT, MessageError, plan_stamp

        try:
            stamp = plan_stamp(payload)
        except MessageError:
            return
        if self.on_stamp is not None:  # before the notify: the loop then sees the new state
            self.on_stamp(stamp)
        with self.cond:
            self.plans += 1
            if self.measure_relay:
                self.seen_at[(stamp.vid, stamp.k)] = time.perf_counter()
            if isinstance(stamp.t, (int, float)) and math.isfinite(stamp.t):
                self.t_max = max(self.t_max, stamp.t)
            if stamp.status == STATUS_EXIT:
                self.exits += 1
                self.exited.add(stamp.vid)
            self.cond.notify_all()

    def relay(self, key: str, payload: bytes) -> None:
        """A relayed copy: its delay after the original plan arrived here (benchmarks)."""
        from signalfree.common.messages import MessageError, plan_stamp

        now = time.perf_counter()
        try:
            msg = plan_stamp(payload)
        except MessageError:
            return
        with self.cond:
            t0 = self.seen_at.get((msg.vid, msg.k))
            if t0 is not None:
                self.relay_latency_s.append(now - t0)

    def wait(self, predicate, timeout: float) -> bool:
        """``cond.wait_for``; Ctrl-C (SIGINT, maybe taken by a Zenoh thread) still ends it at
        once (``common/signals.wait_for``)."""
        from signalfree.common.signals import wait_for

        with self.cond:
            return wait_for(self.cond, predicate, timeout)

    def run_time_s(self) -> float:
        """The run's sim time [s]: the latest plan time seen (node faults are due by it)."""
        with self.cond:
            return self.t_max


def main(config: RunConfig) -> tuple[dict, int]:
    """Run the scenario as separate processes; return (summary, exit code)."""
    import multiprocessing as mp

    for name in BLAS_ENV:  # before numpy is imported by the fork server
        os.environ[name] = "1"
    os.environ["SIGNALFREE_PREWARM_PARAMS"] = json.dumps(config.params.to_dict())
    from signalfree.launch.parent_death import LAUNCHER_PID_ENV

    os.environ[LAUNCHER_PID_ENV] = str(os.getpid())  # the fork server dies with this process
    ctx = mp.get_context("forkserver")
    # preloaded in the server: cvxpy and the built MPCs, and the zenoh module (imported only:
    # no session exists in the server, each child opens its own after the fork)
    # and, last, gc.freeze(): what the server holds is never collected in a child
    ctx.set_forkserver_preload(["signalfree.launch.parent_death",
                                "signalfree.vehicle_agent.prewarm",
                                "signalfree.vehicle_agent.agent", "signalfree.common.zenoh_bus",
                                "signalfree.coordinator.node", "signalfree.launch.recorder",
                                # this module: it holds the process targets, so each child
                                # unpickles its target without importing (and, with
                                # PYTHONDONTWRITEBYTECODE, compiling) it again
                                "signalfree.launch.run",
                                "signalfree.launch.gc_freeze"])
    from multiprocessing import forkserver

    t_launch = time.perf_counter()
    forkserver.ensure_running()  # before any Zenoh session exists here
    t_forkserver = time.perf_counter() - t_launch

    from signalfree.common.errors import SignalfreeError
    from signalfree.common.keys import RunKeys
    from signalfree.common.scenario import entry_lane_margin_s
    from signalfree.common.zenoh_bus import NODE_CONNECT_RETRY_S, ZenohBus
    from signalfree.common.zenoh_config import client_config
    from signalfree.common.zenoh_security import COORDINATOR, LAUNCHER, RECORDER
    from signalfree.coordinator.node import CoordinatorConfig
    from signalfree.coordinator.plan_check import PlanLimits
    from signalfree.launch.analysis.prices import price
    from signalfree.launch.analysis.run_metadata import params_record, scenario_record
    from signalfree.launch.recorder import RecorderConfig
    from signalfree.vehicle_agent.config import AgentConfig, AgentSpec

    sc, params = config.scenario, config.params
    keys = RunKeys(config.run_id)
    mode = "wall" if config.realtime else "sim"
    n = len(sc.vehicles)
    stats: dict = {"forkserver_s": t_forkserver}
    procs: dict[str, mp.process.BaseProcess] = {}
    watch = _Watch(measure_relay=config.measure_relay)
    progress = None
    supervisor = None
    recorder = node_faults = None
    nodes: list = []
    code = 0
    import tempfile

    # a secure run's credentials and certificates: made here, for every node, before any starts
    materials_dir = tempfile.TemporaryDirectory(prefix="signalfree-credentials-")
    materials = _run_materials(config, Path(materials_dir.name))

    def security(name: str):
        """The node's credentials in a secure run, else None."""
        return None if materials is None else materials.node(name)

    stats["secure"] = materials is not None
    with materials_dir, _open_mesh(config, stats, materials) as mesh, \
            ZenohBus.open(client_config(mesh.hub.endpoint, security=security(LAUNCHER))) as bus:
        router = mesh.hub  # the coordinator's, the recorder's and this process's router
        if config.on_routers is not None:
            config.on_routers(list(mesh.endpoints))
        agent_endpoints = _agent_endpoints(mesh, sc)
        bus.watch_liveliness(keys.everything(), watch.token, watch.gone)
        bus.subscribe(keys.all_plans(), watch.plan)
        if config.measure_relay:
            bus.subscribe(keys.all_relays(), watch.relay)
        live = None
        if config.foxglove_port is not None:
            live = _start_foxglove(bus, keys, config)
        try:
            rec_cfg = RecorderConfig(
                endpoint=router.endpoint, run_id=config.run_id, out=config.out, mode=mode,
                scenario=scenario_record(sc, params),
                params=params_record(params, mode=mode, extra={"run_id": config.run_id,
                                                                      "order": config.order}),
                expected_exits=n, timeout_s=config.timeout_s, overwrite=config.overwrite,
                flush_interval_s=config.recorder_flush_interval_s,
                max_log_duration_s=config.max_log_duration_s,
                max_log_size_mb=config.max_log_size_mb,
                security=security(RECORDER), connect_retry_s=NODE_CONNECT_RETRY_S)
            recorder = _node_supervisor("recorder", ctx, _recorder_target, procs, watch,
                                        keys.recorder_alive(), mesh.lock,
                                        lambda attempt: _recorder_config(rec_cfg, watch,
                                                                         attempt),
                                        may_finish=True)
            nodes = [recorder]
            recorder.start()
            if keys.recorder_alive() not in watch.alive:
                raise SignalfreeError("the recorder did not become ready")
            # the coordinator first: agents start over the run and announce once it is up
            roster = None if config.realtime else tuple(sc.roster())
            coord_cfg = CoordinatorConfig(endpoint=router.endpoint, run_id=config.run_id,
                                          roster=roster, log_level="WARNING",
                                          order=config.order,
                                          road=params.to_dict()["road"],
                                          lane_margin_s=entry_lane_margin_s(sc, params),
                                          security=security(COORDINATOR),
                                          plan_limits=PlanLimits.of(params),
                                          limits=params.limits,
                                          local_processes=True)
            coordinator = _node_supervisor(
                "coordinator", ctx, _coordinator_target, procs, watch, keys.coordinator_alive(),
                mesh.lock, lambda attempt: _coordinator_config(coord_cfg, supervisor, attempt),
                # a reordering policy's order book is not rebuilt from the rejoins: no restart
                restart=coord_cfg.order == "fifo")
            nodes.append(coordinator)
            coordinator.start()
            if keys.coordinator_alive() not in watch.alive:
                raise SignalfreeError("the coordinator did not become ready")
            # real time: sim time 0 a little after now, so the first agents are up by then
            epoch = time.time() + START_MARGIN_WALL_S if config.realtime else 0.0
            params_dict = params.to_dict()
            network = (None if config.network is None or config.network.perfect
                       else config.network.to_dict())
            crash_at_s = {f.target: f.at_s for f in config.faults
                          if f.kind == "kill" and not f.on_node}

            def start_agent(vid: str):
                cfg = AgentConfig(agent_endpoints[vid], config.run_id, AgentSpec.of(sc, vid),
                                  params_dict, config.realtime, epoch,
                                  crash_at_k=config.kill_after.get(vid),
                                  security=security(vid), crash_at_s=crash_at_s.get(vid),
                                  network=network,
                                  **({} if config.agent_exit_linger_s is None else
                                     {"exit_linger_s": config.agent_exit_linger_s}))
                p = ctx.Process(target=_agent_target, args=(cfg,), name=f"agent-{vid}")
                with mesh.lock:  # not while a router is down (Mesh.lock, launch/mesh.py)
                    p.start()
                if config.realtime:
                    # Real time: each agent ready before the next starts, so that agents
                    # that are late for their admission (a machine too slow for the pace)
                    # still announce in admission order, the crossing order the coordinator
                    # gives in receipt order. Deterministic mode needs no wait: the roster
                    # orders the announcements.
                    key = keys.alive(vid)
                    watch.wait(lambda: key in watch.alive or not p.is_alive(), 30.0)
                return p

            supervisor = AgentSupervisor(sc.roster(), start_agent,
                                         lead_s=_start_lead_s(config),
                                         realtime=config.realtime, wall_epoch_s=epoch)
            watch.on_stamp = supervisor.observe
            node_faults = NodeFaults(config.faults, {n.name: n for n in nodes}, mesh,
                                     now_s=watch.run_time_s, on_failure=supervisor.poke)
            node_faults.start(watch.cond)
            node_keys = {keys.coordinator_alive(), keys.recorder_alive()}
            watch.on_gone = lambda key: supervisor.poke() if key in node_keys else None
            if config.progress:
                progress = _progress_bar(n * (params.road.exit_step + 1))
            killer = None
            if config.kill_recorder_at_plans is not None:
                killer = _in_thread(lambda: stats.__setitem__(
                    "killed_recorder", _kill_recorder_once_logged(
                        watch, recorder, config.out, n,
                        config.kill_recorder_at_plans, config.timeout_s)))
            hung, gave_up = _supervise_agents(supervisor, watch, progress, config.timeout_s,
                                              config.observer, nodes,
                                              lambda: node_faults.failure)
            coordinator.stop()
            if killer is not None:
                killer.join(config.timeout_s)
            stats["agents"] = supervisor.stats()
            if hung:
                code = 3
                if gave_up is None:
                    log.error("agents still running at the timeout: %s", hung)
            failed = {v: c for v, c in supervisor.exitcodes.items() if c != 0}
            failed.update({v: None for v in hung})
            stats["agent_exitcodes"] = failed
            # the recorder stops by itself once every CAV's end is recorded: its exit plan, or
            # the coordinator's "vanished" event; until then it is restarted if it crashes, and
            # the wait is only a safety net
            if hung or gave_up is not None:
                recorder.stop()  # the run has failed: the recorder is stopped, not waited for
            ended = recorder.wait_finished(RECORDER_END_TIMEOUT_S)
            recorder.stop()
            if gave_up is None and recorder.gave_up:
                gave_up = recorder.reason
            if gave_up is not None:
                code = 3
                stats["node_failure"] = gave_up
            stats["recorder_terminated"] = not ended and recorder.proc.is_alive()
            if stats["recorder_terminated"]:
                log.error("the recorder had not recorded every CAV's end; stopping it")
                recorder.proc.terminate()
                recorder.proc.join(10.0)
        finally:
            for node in nodes:
                node.stop()
            stats["nodes"] = [node.to_dict() for node in nodes]
            if node_faults is not None:
                node_faults.stop()
                stats["node_faults"] = node_faults.injected
            if progress is not None:
                progress.close()
            if supervisor is not None:  # agents still running after an error or the timeout
                procs.update(supervisor.running())
            # a router closed for good: a node's close would wait for it (ZenohBus._drain)
            router_lost = node_faults is not None and node_faults.failure is not None
            for name, p in procs.items():
                if p.is_alive() and name != "recorder":
                    if router_lost:
                        p.kill()
                    else:
                        p.terminate()
            for p in procs.values():
                p.join(10.0)
                if p.is_alive():
                    p.kill()
            if live is not None:  # stop serving while the bus is still open
                live[0].set()
                live[1].join(5.0)
    stats["wall_s"] = time.perf_counter() - t_launch
    stats["relay_latency_s"] = watch.relay_latency_s
    if config.compact_log and not stats.get("recorder_terminated", True) \
            and config.kill_recorder_at_plans is None:
        from signalfree.launch.recording import compact

        cpu0, wall0 = time.process_time(), time.perf_counter()
        stats["log_bytes_recorded"], stats["log_bytes"] = compact(config.out)
        stats["compact_cpu_s"] = time.process_time() - cpu0  # benchmarks/scaling.py
        stats["compact_wall_s"] = time.perf_counter() - wall0
    cpu0, wall0 = time.process_time(), time.perf_counter()
    summary = summarise_log(config.out, price(config.price_period))
    stats["summary_cpu_s"] = time.process_time() - cpu0  # benchmarks/scaling.py
    stats["summary_wall_s"] = time.perf_counter() - wall0
    summary["order"] = config.order  # the crossing-order policy (also in the log's params)
    summary["entry_rule"] = config.scenario.entry_rule
    summary["run"] = {"run_id": config.run_id, "mode": mode, "log": str(config.out),
                      "wall_s": stats["wall_s"], "agent_exitcodes": stats.get("agent_exitcodes"),
                      "agent_processes": stats.get("agents"),
                      "secure": stats["secure"],
                      "nodes": stats.get("nodes", []),
                      "router_restarts": mesh.restarts,
                      "node_faults": stats.get("node_faults", []),
                      "restarts": [r for node in stats.get("nodes", ())
                                   for r in node["restarts"]],
                      "node_failure": stats.get("node_failure")}
    summary["_stats"] = stats
    vehicle_faults = config.kill_after or any(not f.on_node for f in config.faults)
    if code == 0:
        if not summary["safety"]["ok"]:
            code = 1
        elif stats.get("agent_exitcodes") and not vehicle_faults:
            code = 3
        elif summary["log_lacks"]:  # docs/run.md, "Summary and exit code"
            code = 3
    return summary, code


def _open_mesh(config: RunConfig, stats: dict, materials=None):
    """The run's routers (``launch/mesh.py``), open and connected: one, or ``config.routers``
    linked on loopback; secure with ``materials``. Raises MeshError (exit code 3) if they do
    not connect in time."""
    from signalfree.launch.mesh import open_mesh

    secure = {} if materials is None else {"security": materials}
    mesh = open_mesh(config.routers, config.run_id, timeout_s=config.mesh_timeout_s, **secure)
    stats["routers"] = mesh.endpoints
    stats["mesh_ready_s"] = mesh.ready_s
    return mesh


def _agent_endpoints(mesh, scenario) -> dict[str, str]:
    """{vid: the endpoint of the router its agent connects to}: round-robin in scenario
    order over the routers other than the hub (``mesh.agent_router``)."""
    return {v.vid: mesh.agent_endpoint(i) for i, v in enumerate(scenario.vehicles)}
def _supervise_agents(supervisor, watch: _Watch, progress, timeout_s: float,
                      observer=None, nodes=(),
                      failure=lambda: None) -> tuple[list[str], str | None]:
    """Start and reap the agents (``launch/supervisor.py``) and supervise the nodes
    (``launch/node_supervisor.py``; the scenario's node faults come from
    ``launch/node_faults.py``'s thread) until every CAV is done, a node has crashed for good,
    a router was closed for good (``failure()``: why, else None), or ``timeout_s`` [s wall]
    has passed. Returns the vids still running then and the line that says why a node was
    given up (None if none was). Woken when a start may be due, a
    CAV has left or a node's token went, with the supervisor's own poll interval as a safety
    net."""
    deadline = time.monotonic() + timeout_s
    seen = 0
    while True:
        for node in nodes:
            node.poll()
            if node.gave_up:
                return sorted(supervisor.running()), node.reason
        if failure() is not None:
            return sorted(supervisor.running()), failure()
        supervisor.start_due()
        supervisor.reap()
        if observer is not None:
            observer(supervisor)
        if progress is not None:
            with watch.cond:
                plans = watch.plans
            if plans != seen:
                progress.update(plans - seen)
                progress.set_postfix_str(_progress_note(supervisor), refresh=False)
                seen = plans
        if supervisor.finished:
            return [], None
        if time.monotonic() >= deadline:
            return sorted(supervisor.running()), None
        wake = supervisor.wake_in_s()
        supervisor.wait(min(wake, max(0.0, deadline - time.monotonic())))


TOKEN_GONE_TIMEOUT_S = 10.0  # [s wall] a crashed node's token, then it is restarted anyway
NODE_READY_TIMEOUT_S = 30.0  # [s wall] a (re)started node's token


def _node_supervisor(name: str, ctx, target, procs: dict, watch: _Watch, key: str, start_lock,
                     config_of, *, restart: bool = True, may_finish: bool = False):
    """The :class:`NodeSupervisor` of one node process (the recorder, the coordinator): each
    start forks ``target(config_of(attempt))`` (``procs[name]`` is the current process), not
    while a router is down (``start_lock``, ``Mesh.lock``); a restart first waits for the
    crashed process's token ``key`` to go, so the new one's is not mistaken for it (and an
    agent sees the coordinator's token change); ready when the token (re)appears."""
    from signalfree.launch.node_supervisor import NodeSupervisor

    appeared = {}

    def start(attempt: int):
        if attempt and not watch.wait(lambda: key not in watch.alive, TOKEN_GONE_TIMEOUT_S):
            log.warning("the crashed %s's token is still there after %g s", name,
                        TOKEN_GONE_TIMEOUT_S)
        cfg = config_of(attempt)
        with watch.cond:
            appeared["n"] = watch.appeared.get(key, 0)
        proc = ctx.Process(target=target, args=(cfg,), name=name)
        with start_lock:
            proc.start()
        procs[name] = proc
        return proc

    def ready(proc) -> bool:
        return watch.wait(lambda: watch.appeared.get(key, 0) > appeared["n"]
                          or not proc.is_alive(), NODE_READY_TIMEOUT_S) and proc.is_alive()

    return NodeSupervisor(name, start, ready=ready, restart=restart, may_finish=may_finish)


def _recorder_config(rec_cfg, watch: _Watch, attempt: int):
    """The recorder's configuration for start ``attempt``: a restart continues the log as a
    new part (``resume``) and does not wait for the exits the launcher has already seen."""
    import dataclasses

    if not attempt:
        return rec_cfg
    with watch.cond:
        ended = frozenset(watch.exited)
    return dataclasses.replace(rec_cfg, resume=True, ended=ended, overwrite=False)


def _coordinator_config(coord_cfg, agents, attempt: int):
    """The coordinator's configuration for start ``attempt``: a restart adds ``restarted`` and
    the CAVs ``agents`` (the AgentSupervisor, once there) has seen finish."""
    import dataclasses

    if not attempt:
        return coord_cfg
    return dataclasses.replace(coord_cfg, restarted=True,
                               finished=() if agents is None else agents.finished_vids())


def _start_lead_s(config: RunConfig) -> float:
    """The agents' start lead [s sim]. A reordering crossing-order policy may give a CAV a
    predecessor that arrives after it, and its coordinator waits for later announcements
    before an order is final: every agent is then started at once (an infinite lead), as
    the start trigger assumes the crossing order is the admission order."""
    return config.start_lead_s if config.order == "fifo" else math.inf


def _progress_note(supervisor) -> str:
    rate = supervisor.served_rate_veh_h()
    return (f"live {supervisor.live}, served {supervisor.served}"
            + ("" if rate is None else f" ({rate:.0f} veh/h)"))


def _progress_bar(total: int):
    from tqdm import tqdm

    return tqdm(total=total, unit="step", desc="signalfree run", file=sys.stderr, leave=False,
                disable=None)  # None: off when stderr is not a terminal


def _in_thread(fn) -> threading.Thread:
    thread = threading.Thread(target=fn, daemon=True)
    thread.start()
    return thread


def summarise_log(path: Path, price_point) -> dict:
    """The run summary from the log alone: its assessment (the same verdict ``audit`` gives,
    ``launch/logs.assess_log``, which holds only the CAVs whose plans are still being read,
    so an hour's log is judged in flat memory) and the dropped-message counts of its events."""
    from signalfree.common.errors import LogError
    from signalfree.launch.analysis.summary import summarise
    from signalfree.launch.logs import assess_log

    run = assess_log(path, price_point)
    if run.scenario is None or run.params is None:
        raise LogError(f"{path}: {run.metadata_note}")
    return summarise(run.assessment, dropped=run.dropped, log_truncated=run.truncated,
                     log_lacks=run.lacks, log_parts=run.parts)


def _kill_recorder_once_logged(watch: _Watch, recorder, path: Path, n_cavs: int, n_plans: int,
                               timeout_s: float) -> dict:
    """Fault injection (tests): kill -9 the recorder (its ``NodeSupervisor``'s first process,
    so the crash counts as a fault) once its log on disk holds ``n_plans`` plans. Checked
    whenever a plan arrives and the file has grown (a flush), with the truncated-log reader
    every log tool uses (``launch/logs.open_log``). Returns what happened: ``killed`` (the
    recorder died of this SIGKILL), ``exitcode``, ``plans_on_disk`` (the (vid, k) of every
    plan in the log just before the kill) and a ``note`` when it did not happen."""
    from signalfree.common.errors import ConfigError, LogError
    from signalfree.launch.logs import open_log

    proc = recorder.proc
    deadline = time.monotonic() + timeout_s
    seen, size, on_disk = 0, -1, []
    while True:
        with watch.cond:
            # a new plan, or none will come any more (every exit seen), or the safety timeout
            watch.cond.wait_for(lambda: watch.plans > seen or watch.exits >= n_cavs,
                                timeout=max(0.0, deadline - time.monotonic()))
            seen, finished = watch.plans, watch.exits >= n_cavs
        try:
            now_size = path.stat().st_size
        except FileNotFoundError:
            now_size = size
        if now_size != size:  # the recorder flushed: read what is on disk now
            size, on_disk = now_size, []
            try:
                with open_log(path) as run:
                    on_disk = [(vid, m.k) for vid, ms in run.plans.items() for m in ms]
            except (ConfigError, LogError) as exc:
                log.warning("reading %s while it is written: %s", path, exc)
        if len(on_disk) >= n_plans:
            break
        if finished or time.monotonic() >= deadline or not proc.is_alive():
            return {"killed": False, "exitcode": proc.exitcode,
                    "plans_on_disk": sorted(on_disk),
                    "note": f"the log never held {n_plans} plans while the recorder ran "
                            f"({len(on_disk)} on disk)"}
    report = _kill_process(recorder, proc, "recorder")
    return {**report, "plans_on_disk": sorted(on_disk)}


def _kill_process(node, proc, name: str) -> dict:
    """SIGKILL ``proc``, the current process of the NodeSupervisor ``node``, as a fault,
    unless it has already exited (never raises); wait for it and report: ``killed`` is True
    only if it died of the signal."""
    import signal

    note = None
    if proc.exitcode is None:
        if node.proc is proc:
            node.kill(injected=True)
        proc.join(10.0)
    else:
        note = f"the {name} had already exited"
    killed = proc.exitcode == -signal.SIGKILL
    if not killed and note is None:
        note = f"the {name} exited by itself (exit code {proc.exitcode}) before the kill"
    if note is not None:
        log.warning("kill -9 %s: %s", name, note)
    return {"killed": killed, "exitcode": proc.exitcode, "note": note}


def _start_foxglove(bus, keys, config: RunConfig):
    """Serve the run live on ws://127.0.0.1:<port> (launch/foxglove_live.py)."""
    try:
        from signalfree.launch.foxglove_live import serve_live
    except ImportError as exc:  # pragma: no cover - optional piece
        log.warning("Foxglove live view not available: %s", exc)
        return None
    from signalfree.common.errors import ConfigError, SignalfreeError

    stop, ready = threading.Event(), threading.Event()
    failed: list[SignalfreeError] = []

    def serve() -> None:
        try:
            serve_live(bus, keys, port=config.foxglove_port, params=config.params,
                       stop_event=stop, ready=ready)
        except SignalfreeError as exc:  # the port is taken: said once, before any agent starts
            failed.append(exc)
            ready.set()

    thread = threading.Thread(target=serve, name="foxglove-live", daemon=True)
    thread.start()
    if not ready.wait(30.0):
        stop.set()
        raise SignalfreeError("the Foxglove live view did not start within 30 s")
    if failed:
        raise ConfigError(f"--foxglove {config.foxglove_port}: {failed[0]}")
    print(f"foxglove: ws://127.0.0.1:{config.foxglove_port}", file=sys.stderr)
    return stop, thread
