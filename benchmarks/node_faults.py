"""Node faults in multi-process runs (issue 11, item 5): the figures the tests do not time.

- ``orphans``: ``signalfree run`` started as a command, killed -9 once the fork server, the
  recorder, the coordinator and some agents are up; the wall time until the last process of
  the run is gone (the bound is 2 s), per repetition, and which one it was (multiprocessing's
  resource tracker exits on the end of its pipe, the others on their parent-death signal).
- ``coordinator, deterministic``: the scenario with and without a coordinator kill (and
  restart) at ``--at`` s of the run's sim time: the outage (crash seen → the restarted one
  ready), whether the applied states are bit-identical, the largest extra exit time of a CAV
  [s sim] (the wait beyond the outage), violations and CAVs completed.
- ``coordinator, real time``: the same at ``--realtime 1``: the largest extra exit time
  against a fault-free real-time run [s, which is wall time at 1x], violations, CAVs
  completed, the ``safe_state`` and ``coordinator_lost`` events.

Run: ``python benchmarks/node_faults.py [--vehicles 8] [--seed 1] [--at 6] [--orphan-runs 3]
[--orphan-min 5] [--only-orphans] [--skip-realtime]``
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from signalfree.common.processes import descendants, process_running


def orphans(vehicles: int, folder: Path, min_processes: int = 5, delay_s: float = 0.0) -> dict:
    """Kill -9 the launcher ``delay_s`` [s wall] after its run has ``min_processes``
    processes; the wall time until each process of the run (those alive at the kill) is gone."""
    launcher = subprocess.Popen(
        [sys.executable, "-m", "signalfree.launch.cli", "run", "--vehicles", str(vehicles),
         "--realtime", "1", "--out", str(folder / "orphans.mcap"), "--overwrite",
         "--no-progress"], start_new_session=True, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    cap = time.monotonic() + 120
    while len(descendants(launcher.pid)) < min_processes and time.monotonic() < cap:
        time.sleep(0.02)
    time.sleep(delay_s)  # a random moment of the run
    if launcher.poll() is not None:
        return {"processes": 0, "gone_s": 0.0, "left": [], "slowest": None,
                "nodes_gone_s": 0.0, "ended_first": True}
    nodes = descendants(launcher.pid)
    roles = {p: _role(p, launcher.pid) for p in nodes}
    server = [p for p, r in roles.items() if r == "fork server"]
    children = sorted(p for p in nodes if server and _ppid(p) == server[0])
    if children and roles.get(children[0], "").startswith("node"):
        roles[children[0]] = f"recorder? (the first node, pid {children[0]})"
    os.kill(launcher.pid, signal.SIGKILL)
    t0 = time.monotonic()
    launcher.wait()
    last = {}
    while time.monotonic() - t0 < 30:
        for p in nodes:
            if p not in last and not process_running(p):
                last[p] = time.monotonic() - t0
        if len(last) == len(nodes):
            break
        time.sleep(0.005)
    left = [p for p in nodes if p not in last]
    for p in left:
        os.kill(p, signal.SIGKILL)
    slowest = max(last, key=last.get) if last else None
    nodes_s = max((t for p, t in last.items() if roles[p] != "resource tracker"), default=0.0)
    return {"processes": len(nodes), "gone_s": max(last.values(), default=0.0), "left": left,
            "slowest": roles.get(slowest), "nodes_gone_s": nodes_s, "ended_first": False}


def _ppid(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError):
        return None


def _role(pid: int, launcher: int) -> str:
    """What a process of the run is: the fork server, multiprocessing's resource tracker, or
    a node (the recorder is the first node the fork server forks)."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError):
        return "?"
    if "resource_tracker" in cmd:
        return "resource tracker"
    if ppid == launcher:
        return "fork server"
    return f"node (pid {pid})"


def _run(sc, params, out: Path, faults=(), realtime=None) -> tuple[dict, int]:
    from signalfree.launch.run import RunConfig, main

    return main(RunConfig(sc, params, out, "nf" + out.stem.replace("-", "")[:20],
                          progress=False, timeout_s=600, faults=tuple(faults),
                          realtime=realtime, overwrite=True))


def _log(path: Path) -> tuple[dict, dict]:
    """(applied states by vid, event counts) of a log."""
    from signalfree.common.messages import EventMessage, PlanMessage, decode_message
    from signalfree.launch.recording import LogReader

    plans: dict = {}
    events: dict = {}
    with LogReader(path) as reader:
        for rec in reader.messages():
            if rec.topic.endswith("/plan"):
                m = decode_message(rec.payload)
                assert isinstance(m, PlanMessage)
                plans.setdefault(m.vid, []).append(
                    (m.k, m.t, m.v, m.fuel_g, m.elec_J, m.soc, m.pred_t, m.pred_E, m.status,
                     m.used, m.order))
            elif rec.topic.endswith("/event"):
                m = decode_message(rec.payload)
                if isinstance(m, EventMessage):
                    events[m.event] = events.get(m.event, 0) + 1
    return {v: sorted(x) for v, x in plans.items()}, events


def coordinator(sc, params, at_s: float, folder: Path, realtime=None) -> dict:
    from signalfree.launch.faults import Fault

    tag = "rt" if realtime else "det"
    free_summary, _ = _run(sc, params, folder / f"free-{tag}.mcap", realtime=realtime)
    summary, code = _run(sc, params, folder / f"kill-{tag}.mcap",
                         [Fault("kill", "coordinator", at_s, True)], realtime)
    free, _ = _log(folder / f"free-{tag}.mcap")
    hit, events = _log(folder / f"kill-{tag}.mcap")
    exit_t = {v: ps[-1][1] for v, ps in hit.items() if ps[-1][8] == "exit"}
    free_t = {v: ps[-1][1] for v, ps in free.items() if ps[-1][8] == "exit"}
    extra = [exit_t[v] - free_t[v] for v in exit_t if v in free_t]
    restarts = summary["run"]["restarts"]
    return {"mode": "real time" if realtime else "deterministic", "code": code,
            "outage_s": [round(r["restarted_wall_s"] - r["crash_wall_s"], 3) for r in restarts],
            "identical": hit == free, "max_extra_exit_s": max(extra, default=None),
            "violations": len(summary["safety"]["violations"]),
            "completed": summary["completed"], "vehicles": len(sc.vehicles),
            "free_violations": len(free_summary["safety"]["violations"]),
            "safe_state": events.get("safe_state", 0),
            "coordinator_lost": events.get("coordinator_lost", 0),
            "rejoined": events.get("rejoined", 0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--at", type=float, default=6.0, help="the kill's run sim time [s]")
    ap.add_argument("--orphan-runs", type=int, default=3)
    ap.add_argument("--orphan-min", type=int, default=5,
                    help="kill the launcher once its run has this many processes")
    ap.add_argument("--orphan-delay-max", type=float, default=0.0,
                    help="kill the launcher a seeded random 0..S s [wall] after that (default 0)")
    ap.add_argument("--only-orphans", action="store_true")
    ap.add_argument("--skip-realtime", action="store_true")
    args = ap.parse_args()
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate

    params = Params()
    sc = generate(args.vehicles, 700, args.seed, "mixed", params.road, params.body)
    with tempfile.TemporaryDirectory(prefix="signalfree-node-faults-") as tmp:
        folder = Path(tmp)
        rng = random.Random(args.seed * 31 + 7)
        gone = []
        for i in range(args.orphan_runs):
            delay = rng.uniform(0.0, args.orphan_delay_max)
            r = orphans(args.vehicles, folder, args.orphan_min, delay)
            if r["ended_first"]:
                print(f"orphans #{i + 1}: the run ended before the kill at +{delay:.2f} s")
                continue
            gone.append(r["gone_s"])
            print(f"(+{delay:.2f} s) "f"orphans #{i + 1}: {r['processes']} processes of the run, the last gone "
                  f"{r['gone_s']:.3f} s after kill -9 of the launcher (the last: {r['slowest']}; "
                  f"the nodes and the fork server: {r['nodes_gone_s']:.3f} s); left: "
                  f"{r['left']}", flush=True)
        if gone:
            print(f"orphans: {len(gone)} launcher kills, the last process of the run gone after "
                  f"{min(gone):.3f}–{max(gone):.3f} s (median "
                  f"{statistics.median(gone):.3f} s); {sum(g > 2.0 for g in gone)} above 2 s")
        modes = [] if args.only_orphans else [None] if args.skip_realtime else [None, 1.0]
        for realtime in modes:
            r = coordinator(sc, params, args.at, folder, realtime)
            print(f"coordinator kill at {args.at:g} s, {r['mode']}: exit code {r['code']}, "
                  f"outage {r['outage_s']} s wall, bit-identical {r['identical']}, largest "
                  f"extra exit time {r['max_extra_exit_s']} s, violations {r['violations']} "
                  f"(fault-free {r['free_violations']}), completed "
                  f"{r['completed']}/{r['vehicles']}, events: coordinator_lost "
                  f"{r['coordinator_lost']}, rejoined {r['rejoined']}, safe_state "
                  f"{r['safe_state']}")


if __name__ == "__main__":
    main()
