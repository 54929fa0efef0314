"""``signalfree run``: the distributed run — router, recorder, coordinator and N agent processes.

With no arguments it runs the paper's scenario (20 CAVs, 700 veh/h per lane, seed 1, mixed
fleet) deterministically and writes one MCAP log. The pieces:

1. The BLAS thread count is set to one and a multiprocessing *fork server* is started with
   ``signalfree.vehicle_agent.prewarm`` preloaded (cvxpy imported, one MPC per type built),
   before this process opens any Zenoh session. Every node is forked from it, so an agent is
   ready to solve within milliseconds of being started.
2. This process opens the router (a Python Zenoh session in router mode on a free
   ``tcp/127.0.0.1`` port, multicast scouting off) and a client session for progress. With
   ``--routers N`` it opens N linked routers instead (``launch/mesh.py``: a star on loopback,
   standing in for N hosts) and waits until every router sees every other one (liveliness
   tokens and data probes; after 30 s: one line, exit code 3); the recorder, the coordinator
   and this process use router 0, the agents the others, round-robin.
3. The recorder, then the agents, then the coordinator are started (in real-time mode the
   coordinator before the agents); each waits for readiness through liveliness tokens, never
   a sleep (agents announce themselves only once the coordinator's token is there, so none of
   them solves while the others are still starting).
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

log = logging.getLogger(__name__)

RECORDER_END_TIMEOUT_S = 60.0  # [s wall] safety net for the recorder's own stop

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
    p.add_argument("--no-progress", action="store_true")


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
    # and the scenario's faults (launch.faults.Fault: kill a CAV at its own sim time).
    network: object | None = None
    faults: tuple = ()
    recorder_flush_interval_s: float = 1.0  # [s wall] RecorderConfig.flush_interval_s
    measure_relay: bool = False  # benchmarks: receipt time of every plan and of its relays
    routers: int = 1  # linked routers on loopback (launch/mesh.py), 1..8
    mesh_timeout_s: float = MESH_TIMEOUT_S  # [s wall] wait for the mesh, then exit code 3
    sources: dict = field(default_factory=dict)  # configuration.Configuration.sources
    max_log_duration_s: float | None = None  # [s of log time] RecorderConfig's, splits the log
    max_log_size_mb: float | None = None  # [MB] RecorderConfig's
    order: str = "fifo"  # crossing-order policy (coordinator/ordering.py, ORDER_POLICIES)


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
    run_id = new_run_id()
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

    if args.order != "fifo" and args.realtime is not None:
        raise ConfigError(f"--order {args.order} reorders CAVs: it needs the deterministic "
                          "mode (no --realtime)")
    return RunConfig(configuration.scenario, configuration.params, out, run_id, args.realtime,
                     args.price, args.timeout, not args.no_progress and not args.json,
                     args.foxglove, args.overwrite, sources=dict(configuration.sources),
                     routers=check_router_count(args.routers), order=args.order,
                     network=configuration.network, faults=configuration.faults,
                     **split_limits(args))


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
        print(f"log: {config.out}")
    return code


# -- process targets (run in children forked by the fork server) -------------------------
CPU_REPORT_ENV = "SIGNALFREE_CPU_REPORT"  # benchmarks: a folder each node writes its CPU time to


def _exit(name: str, code: int) -> None:
    folder = os.environ.get(CPU_REPORT_ENV)
    if folder:
        Path(folder, f"{name}.json").write_text(json.dumps(
            {"name": name, "cpu_s": time.process_time(), "pid": os.getpid()}))
    sys.exit(code)


def _agent_target(cfg) -> None:
    from signalfree.vehicle_agent.agent import main as agent_main

    _exit(cfg.spec.vid, agent_main(cfg))


def _coordinator_target(cfg) -> None:
    from signalfree.coordinator.node import main as coordinator_main

    _exit("coordinator", coordinator_main(cfg))


def _recorder_target(cfg) -> None:
    from signalfree.launch.recorder import main as recorder_main

    sys.stdout = open(os.devnull, "w")  # its status lines would mix with the run's output
    _exit("recorder", recorder_main(cfg))


# -- the launcher --------------------------------------------------------------------------
class _Watch:
    """What the launcher sees on the bus: readiness tokens and progress."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.alive: set[str] = set()
        self.plans = 0
        self.exits: set[str] = set()
        self.on_plan = None
        self.seen_at: dict[tuple[str, int], float] = {}  # (vid, k) -> wall time a plan arrived
        self.relay_latency_s: list[float] = []

    def token(self, key: str) -> None:
        with self.cond:
            self.alive.add(key)
            self.cond.notify_all()

    def gone(self, key: str) -> None:
        with self.cond:
            self.alive.discard(key)
            self.cond.notify_all()

    def plan(self, key: str, payload: bytes) -> None:
        from signalfree.common.messages import STATUS_EXIT, MessageError, PlanMessage

        try:
            msg = PlanMessage.decode(payload)
        except MessageError:
            return
        with self.cond:
            self.plans += 1
            self.seen_at[(msg.vid, msg.k)] = time.perf_counter()
            if msg.status == STATUS_EXIT:
                self.exits.add(msg.vid)
            self.cond.notify_all()
        if self.on_plan is not None:
            self.on_plan(msg)

    def relay(self, key: str, payload: bytes) -> None:
        """A relayed copy: its delay after the original plan arrived here (benchmarks)."""
        from signalfree.common.messages import MessageError, PlanMessage

        now = time.perf_counter()
        try:
            msg = PlanMessage.decode(payload)
        except MessageError:
            return
        with self.cond:
            t0 = self.seen_at.get((msg.vid, msg.k))
            if t0 is not None:
                self.relay_latency_s.append(now - t0)

    def wait(self, predicate, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout=timeout)


def main(config: RunConfig) -> tuple[dict, int]:
    """Run the scenario as separate processes; return (summary, exit code)."""
    import multiprocessing as mp

    for name in BLAS_ENV:  # before numpy is imported by the fork server
        os.environ[name] = "1"
    os.environ["SIGNALFREE_PREWARM_PARAMS"] = json.dumps(config.params.to_dict())
    ctx = mp.get_context("forkserver")
    # preloaded in the server: cvxpy and the built MPCs, and the zenoh module (imported only:
    # no session exists in the server, each child opens its own after the fork)
    ctx.set_forkserver_preload(["signalfree.vehicle_agent.prewarm",
                                "signalfree.vehicle_agent.agent", "signalfree.common.zenoh_bus",
                                "signalfree.coordinator.node", "signalfree.launch.recorder"])
    from multiprocessing import forkserver

    t_launch = time.perf_counter()
    forkserver.ensure_running()  # before any Zenoh session exists here
    t_forkserver = time.perf_counter() - t_launch

    from signalfree.common.errors import SignalfreeError
    from signalfree.common.keys import RunKeys
    from signalfree.common.zenoh_bus import ZenohBus
    from signalfree.common.zenoh_config import client_config
    from signalfree.coordinator.node import CoordinatorConfig
    from signalfree.launch.analysis.prices import price
    from signalfree.launch.analysis.run_metadata import params_record, scenario_record
    from signalfree.launch.recorder import RecorderConfig
    from signalfree.vehicle_agent.agent import AgentConfig, AgentSpec

    sc, params = config.scenario, config.params
    keys = RunKeys(config.run_id)
    mode = "wall" if config.realtime else "sim"
    n = len(sc.vehicles)
    stats: dict = {"forkserver_s": t_forkserver}
    procs: dict[str, mp.process.BaseProcess] = {}
    watch = _Watch()
    progress = None
    code = 0
    with _open_mesh(config, stats) as mesh, \
            ZenohBus.open(client_config(mesh.hub.endpoint)) as bus:
        router = mesh.hub  # the coordinator's, the recorder's and this process's router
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
                max_log_size_mb=config.max_log_size_mb)
            procs["recorder"] = ctx.Process(target=_recorder_target, args=(rec_cfg,),
                                            name="recorder")
            procs["recorder"].start()
            if not watch.wait(lambda: keys.recorder_alive() in watch.alive, 30.0):
                raise SignalfreeError("the recorder did not become ready")
            if config.progress:
                from tqdm import tqdm

                progress = tqdm(total=n * (params.road.exit_step + 1), unit="step",
                                desc="signalfree run", file=sys.stderr, leave=False,
                                disable=None)  # None: off when stderr is not a terminal
                watch.on_plan = lambda msg: progress.update(1)
            roster = None if config.realtime else tuple(sc.roster())
            coord_cfg = CoordinatorConfig(endpoint=router.endpoint, run_id=config.run_id,
                                          roster=roster, log_level="WARNING",
                                          order=config.order,
                                          road=params.to_dict()["road"])
            if config.realtime:
                # Real time: the coordinator first, so that each agent announces at its own
                # admission time (or, when the machine is too slow for the pace, as soon as it
                # is ready: agents start one by one in admission order, so announcements still
                # arrive in that order and the crossing order stays the admission order).
                _start_coordinator(ctx, procs, coord_cfg, watch, keys)
            # real time: sim time 0 is once every agent is likely up (they start one by one)
            epoch = time.time() + 1.0 + 0.3 * n if config.realtime else 0.0
            params_dict = params.to_dict()
            network = (None if config.network is None or config.network.perfect
                       else config.network.to_dict())
            crash_at_s = {f.target: f.at_s for f in config.faults if f.kind == "kill"}
            ready_s = []
            # one after the other, each once the previous one is ready: twenty sessions
            # opening at once on two cores would only slow every one of them down
            for v in sc.vehicles:
                spec = AgentSpec.of(sc, v.vid)
                cfg = AgentConfig(agent_endpoints[v.vid], config.run_id, spec, params_dict,
                                  config.realtime, epoch,
                                  crash_at_k=config.kill_after.get(v.vid),
                                  crash_at_s=crash_at_s.get(v.vid), network=network)
                p = ctx.Process(target=_agent_target, args=(cfg,), name=f"agent-{v.vid}")
                t0 = time.perf_counter()
                p.start()
                procs[v.vid] = p
                key = keys.alive(v.vid)
                if watch.wait(lambda: key in watch.alive or v.vid in watch.exits
                              or not p.is_alive(), 30.0):
                    ready_s.append(time.perf_counter() - t0)
            stats["agent_ready_s"] = ready_s
            if not config.realtime:
                # deterministic: agents announce themselves once the coordinator's token is
                # there, so none of them solves while the others are still starting
                _start_coordinator(ctx, procs, coord_cfg, watch, keys)
            if config.kill_recorder_at_plans is not None:
                stats["killed_recorder"] = _kill_recorder_once_logged(
                    watch, procs["recorder"], config.out, n, config.kill_recorder_at_plans,
                    config.timeout_s)
            deadline = time.monotonic() + config.timeout_s
            for vid in [v.vid for v in sc.vehicles]:
                procs[vid].join(max(0.0, deadline - time.monotonic()))
            hung = [v for v in procs if v not in ("recorder", "coordinator")
                    and procs[v].is_alive()]
            if hung:
                code = 3
                log.error("agents still running at the timeout: %s", hung)
            failed = {v: procs[v].exitcode for v in procs
                      if v not in ("recorder", "coordinator") and procs[v].exitcode not in (0,)}
            stats["agent_exitcodes"] = failed
            # the recorder stops by itself once every CAV's end is recorded: its exit plan, or
            # the coordinator's "vanished" event; the wait is only a safety net
            if config.kill_recorder_at_plans is None:
                procs["recorder"].join(0.0 if hung else RECORDER_END_TIMEOUT_S)
                stats["recorder_terminated"] = procs["recorder"].is_alive()
                if procs["recorder"].is_alive():
                    log.error("the recorder had not recorded every CAV's end; stopping it")
                    procs["recorder"].terminate()
                    procs["recorder"].join(10.0)
        finally:
            if progress is not None:
                progress.close()
            for name, p in procs.items():
                if p.is_alive() and name != "recorder":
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
    summary = summarise_log(config.out, price(config.price_period))
    summary["run"] = {"run_id": config.run_id, "mode": mode, "log": str(config.out),
                      "wall_s": stats["wall_s"], "agent_exitcodes": stats.get("agent_exitcodes"),
                      "agent_ready_s_max": max(stats.get("agent_ready_s") or [0.0])}
    summary["_stats"] = stats
    if code == 0:
        if not summary["safety"]["ok"]:
            code = 1
        elif stats.get("agent_exitcodes") and not (config.kill_after or config.faults):
            code = 3
    return summary, code


def _open_mesh(config: RunConfig, stats: dict):
    """The run's routers (``launch/mesh.py``), open and connected: one, or ``config.routers``
    linked on loopback. Raises MeshError (exit code 3) if they do not connect in time."""
    from signalfree.launch.mesh import open_mesh

    mesh = open_mesh(config.routers, config.run_id, timeout_s=config.mesh_timeout_s)
    stats["routers"] = mesh.endpoints
    stats["mesh_ready_s"] = mesh.ready_s
    return mesh


def _agent_endpoints(mesh, scenario) -> dict[str, str]:
    """{vid: the endpoint of the router its agent connects to}: round-robin in scenario
    order over the routers other than the hub (``mesh.agent_router``)."""
    return {v.vid: mesh.agent_endpoint(i) for i, v in enumerate(scenario.vehicles)}


def summarise_log(path: Path, price_point) -> dict:
    """The run summary from the log alone (``launch/logs.open_log``): its assessment (the
    same verdict ``audit`` gives) and the dropped-message counts of its events."""
    from signalfree.common.errors import LogError
    from signalfree.launch.analysis.summary import summarise
    from signalfree.launch.logs import open_log

    with open_log(path) as run:
        if run.scenario is None or run.params is None:
            raise LogError(f"{path}: {run.metadata_note}")
        return summarise(run.assessment(price_point), dropped=run.dropped_counts(),
                         log_truncated=run.truncated)


def _kill_recorder_once_logged(watch: _Watch, recorder, path: Path, n_cavs: int, n_plans: int,
                               timeout_s: float) -> dict:
    """Fault injection (tests): kill -9 the recorder once its log on disk holds ``n_plans``
    plans. Checked whenever a plan arrives and the file has grown (a flush), with the
    truncated-log reader every log tool uses (``launch/logs.open_log``). Returns what
    happened: ``killed`` (the recorder died of this SIGKILL), ``exitcode``, ``plans_on_disk``
    (the (vid, k) of every plan in the log just before the kill) and a ``note`` when it did
    not happen."""
    from signalfree.common.errors import ConfigError, LogError
    from signalfree.launch.logs import open_log

    deadline = time.monotonic() + timeout_s
    seen, size, on_disk = 0, -1, []
    while True:
        with watch.cond:
            # a new plan, or none will come any more (every exit seen), or the safety timeout
            watch.cond.wait_for(lambda: watch.plans > seen or len(watch.exits) >= n_cavs,
                                timeout=max(0.0, deadline - time.monotonic()))
            seen, finished = watch.plans, len(watch.exits) >= n_cavs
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
        if finished or time.monotonic() >= deadline or not recorder.is_alive():
            return {"killed": False, "exitcode": recorder.exitcode,
                    "plans_on_disk": sorted(on_disk),
                    "note": f"the log never held {n_plans} plans while the recorder ran "
                            f"({len(on_disk)} on disk)"}
    report = _kill_process(recorder, "recorder")
    return {**report, "plans_on_disk": sorted(on_disk)}


def _kill_process(proc, name: str) -> dict:
    """SIGKILL ``proc`` unless it has already exited (never raises); wait for it and report:
    ``killed`` is True only if it died of the signal."""
    import signal

    note = None
    if proc.exitcode is None:
        try:
            proc.kill()
        except ProcessLookupError:  # exited between the check and the kill
            pass
        proc.join(10.0)
    else:
        note = f"the {name} had already exited"
    killed = proc.exitcode == -signal.SIGKILL
    if not killed and note is None:
        note = f"the {name} exited by itself (exit code {proc.exitcode}) before the kill"
    if note is not None:
        log.warning("kill -9 %s: %s", name, note)
    return {"killed": killed, "exitcode": proc.exitcode, "note": note}


def _start_coordinator(ctx, procs: dict, coord_cfg, watch: _Watch, keys) -> None:
    """Fork the coordinator and wait for its liveliness token (readiness)."""
    from signalfree.common.errors import SignalfreeError

    procs["coordinator"] = ctx.Process(target=_coordinator_target, args=(coord_cfg,),
                                       name="coordinator")
    procs["coordinator"].start()
    if not watch.wait(lambda: keys.coordinator_alive() in watch.alive, 30.0):
        raise SignalfreeError("the coordinator did not become ready")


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
