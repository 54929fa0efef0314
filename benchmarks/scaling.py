"""How a run scales: wall time, CPU time, total PSS and log size from 20 CAVs to an hour.

For each case (by default N = 20, 100, 500 CAVs at 700 veh/h per lane, and ``--duration 3600``
at 700 veh/h per lane, about 2,800 CAVs) it runs ``signalfree run`` deterministically in a
fresh child process (which is then the launcher, with its own fork server) and measures:

- wall time, launch to closed log;
- CPU time of every process of the run: each node (agents, coordinator, recorder) reports its
  own ``process_time`` at exit; the launcher's is its process's; the fork server's is read
  from ``/proc`` once the run is over (it lives on until the launcher exits; its preload,
  cvxpy and the MPCs, is included); and the CPU per CAV-step (CPU / (CAVs x steps per CAV));
- the total PSS of all the run's processes (the launcher and every descendant), from
  ``/proc/<pid>/smaps_rollup``, sampled every second of wall time: peak and final. PSS splits
  shared pages between the processes that share them; RSS summed over forked processes would
  count the fork server's pages once per agent, about ten times too much;
- the log's size.

Each PSS sample is mapped to the sim time of the arrivals then being served (the least sim
time of the live CAVs, ``AgentSupervisor.frontier_s``), for the flat-memory check of a long
case: the mean over arrival minutes 50-60 within 10 % of the mean over minutes 10-20, and the
peak under 1 GB (printed for every case that lasts over an hour of arrivals, or with
``--windows``).

``--profile`` also prints, per case, each role's CPU by thread (from the nodes' exit reports:
Zenoh's ``rx``/``tx``/``net``/``app`` threads and the main thread; the Python threads that run
the bus callbacks end with the session and are missing there) and the CPU per CAV-step of each
process kind (agents, coordinator, recorder, launcher: its Python threads and the router's,
fork server) in each tenth of the CAVs served, from ``/proc`` read every second: how each
kind's cost evolves over the run (a coordinator whose books or Zenoh entities grow shows a
rising figure). ``--baseline-python`` runs every case with another checkout's interpreter
too, for a before/after in one run.

Run: ``python benchmarks/scaling.py [--cases 20,100,500,3600s] [--rate 700] [--profile]
[--json OUT]`` (a case ``Ns`` is a ``--duration`` of N sim seconds). The one-hour case takes
many minutes (40 on this machine).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

PSS_SAMPLE_S = 1.0  # [s wall]
TICKS = os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                out.extend(int(c) for c in fh.read().split())
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return out


def run_processes(root: int) -> list[int]:
    """``root`` and all its descendants now."""
    seen, todo = [], [root]
    while todo:
        pid = todo.pop()
        seen.append(pid)
        todo.extend(_children(pid))
    return seen


def pss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def thread_cpu_s(pid: int) -> dict[int, tuple[str, float]]:
    """{tid: (thread name, utime + stime [s])} of every thread of ``pid`` now."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except (FileNotFoundError, ProcessLookupError):
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                head, rest = fh.read().rsplit(")", 1)
            fields = rest.split()
            out[int(tid)] = (head.split("(", 1)[1], (int(fields[11]) + int(fields[12])) / TICKS)
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
    return out


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` [s] (0 if gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / TICKS
    except (FileNotFoundError, ProcessLookupError):
        return 0.0


@dataclass
class Sampler:
    """Total PSS of the run's processes every second, with the sim time being served."""

    root: int = field(default_factory=os.getpid)
    samples: list[tuple[float, float | None, int, int]] = field(default_factory=list)
    supervisor: object = None  # set by the run's observer
    stop: threading.Event = field(default_factory=threading.Event)
    # the launcher's threads: {tid: (name, CPU [s])}, latest seen (the router's Zenoh threads
    # and the launcher's Python threads; a thread's CPU is lost only after its last sample)
    threads: dict[int, tuple[str, float]] = field(default_factory=dict)
    # the profile: every second, (wall [s], frontier [s sim], CAVs served, {pid: CPU [s]})
    # of every process of the run, mapped to a process kind once the run's reports name them
    cpu_samples: list[tuple[float, float | None, int, dict[int, float]]] = field(
        default_factory=list)

    def observe(self, supervisor) -> None:
        self.supervisor = supervisor

    own_cpu_s: float = 0.0  # this sampler thread's CPU (/proc reads): not the run's

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            pids = run_processes(self.root)
            total = sum(pss_kb(p) for p in pids)
            sup = self.supervisor
            sim_t = sup.frontier_s() if sup is not None else None
            live = sup.live if sup is not None else 0
            self.samples.append((time.monotonic() - t0, sim_t, total, live))
            served = getattr(sup, "served", 0) if sup is not None else 0
            self.cpu_samples.append((time.monotonic() - t0, sim_t, served,
                                     {p: cpu_s(p) for p in pids}))
            self.threads.update(thread_cpu_s(self.root))
            self.own_cpu_s = time.thread_time()
            self.stop.wait(PSS_SAMPLE_S)
        self.threads.update(thread_cpu_s(self.root))
        self.own_cpu_s = time.thread_time()

    def launcher_threads_s(self) -> dict[str, float]:
        """The launcher's CPU by thread group [s]: ``python`` (threads named like the
        process: its main thread and Python threads) and every other thread name with digits
        dropped (Zenoh's runtime threads: the router's, and the launcher's client session's)."""
        main_name = self.threads.get(self.root, ("python", 0.0))[0]
        groups: dict[str, float] = {}
        for name, cpu in self.threads.values():
            group = "python" if name == main_name else name.rstrip("0123456789-_") or name
            groups[group] = groups.get(group, 0.0) + cpu
        groups["python"] = groups.get("python", 0.0) - self.own_cpu_s  # not the sampler's
        return dict(sorted(groups.items(), key=lambda kv: -kv[1]))


def run_case(label: str, *, vehicles: int | None, duration_s: float | None, rate: float,
             seed: int, keep: Path | None) -> dict:
    from signalfree.launch.configuration import load
    from signalfree.launch.run import CPU_REPORT_ENV, RunConfig
    from signalfree.launch.run import main as run_main

    config = load(vehicles=vehicles, duration=duration_s, rate=rate, seed=seed)
    sc, params = config.scenario, config.params
    n = len(sc.vehicles)
    with tempfile.TemporaryDirectory() as tmp:
        out = (keep or Path(tmp)) / f"scaling-{label}.mcap"
        reports = Path(tmp) / "cpu"
        reports.mkdir()
        os.environ[CPU_REPORT_ENV] = str(reports)
        sampler = Sampler()
        thread = threading.Thread(target=sampler.run, daemon=True)
        forkserver_before = set(run_processes(os.getpid()))
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        thread.start()
        summary, code = run_main(RunConfig(sc, params, out, f"scale{label}".replace("@", "-")[:30],
                                           progress=False, overwrite=True,
                                           timeout_s=3 * 3600.0, observer=sampler.observe))
        wall = time.perf_counter() - t0
        sampler.stop.set()
        thread.join()
        # the launcher's CPU without this benchmark's sampler thread (its /proc reads)
        cpu_launcher = time.process_time() - cpu0 - sampler.own_cpu_s
        # the fork server (a child of this process that outlives the run)
        others = [p for p in run_processes(os.getpid())[1:] if p not in forkserver_before]
        cpu_forkserver = sum(cpu_s(p) for p in others)
        node_reports = [json.loads(p.read_text()) for p in reports.glob("*.json")]
        log_bytes = out.stat().st_size
        del os.environ[CPU_REPORT_ENV]
    cpu_nodes = sum(r["cpu_s"] for r in node_reports)
    cpu_roles = {"agents": 0.0, "coordinator": 0.0, "recorder": 0.0}
    role_threads: dict[str, dict[str, float]] = {}  # role -> thread name -> CPU [s]
    for r in node_reports:
        role = r["name"] if r["name"] in ("coordinator", "recorder") else "agents"
        cpu_roles[role] += r["cpu_s"]
        threads = role_threads.setdefault(role, {})
        for name, cpu in (r.get("threads") or {}).items():
            threads[name] = threads.get(name, 0.0) + cpu
    stats = summary.get("_stats") or {}
    profile = cpu_profile(sampler.cpu_samples, node_reports, params.road.exit_step + 1)
    cpu_total = cpu_nodes + cpu_launcher + cpu_forkserver
    steps = n * (params.road.exit_step + 1)
    pss = [s[2] for s in sampler.samples] or [0]
    agents = summary["run"].get("agent_processes") or {}
    return {
        "case": label, "cavs": n, "exit_code": code, "completed": summary["completed"],
        "violations": len(summary["safety"].get("violations", [])),
        "wall_s": wall, "cpu_s": cpu_total, "cpu_nodes_s": cpu_nodes,
        "cpu_launcher_s": cpu_launcher, "cpu_forkserver_s": cpu_forkserver,
        "cpu_agents_s": cpu_roles["agents"], "cpu_coordinator_s": cpu_roles["coordinator"],
        "cpu_recorder_s": cpu_roles["recorder"],
        "cpu_summary_s": stats.get("summary_cpu_s"), "cpu_compact_s": stats.get("compact_cpu_s"),
        "log_recorded_mb": (stats.get("log_bytes_recorded") or log_bytes) / 1e6, "wall_summary_s": stats.get("summary_wall_s"),
        "cpu_launcher_threads_s": sampler.launcher_threads_s(),
        "load_avg": os.getloadavg(), "cpu_sampler_s": sampler.own_cpu_s,
        "cpu_ms_per_cav_step": 1e3 * cpu_total / steps, "cav_steps": steps,
        "pss_peak_mb": max(pss) / 1024, "pss_final_mb": pss[-1] / 1024,
        "log_mb": log_bytes / 1e6, "live_agents_peak": agents.get("live_peak"),
        "live_agents_mean": agents.get("live_mean"), "traffic": summary.get("traffic"),
        "samples": sampler.samples, "profile": profile, "cpu_role_threads_s": role_threads,
    }


PROFILE_SLICES = 10


def cpu_profile(cpu_samples, node_reports, steps_per_cav: int,
                slices: int = PROFILE_SLICES) -> list[dict]:
    """CPU per CAV-step [ms] by process kind in ``slices`` consecutive stretches of the run,
    each holding an equal share of the CAVs served (exit plans seen): how each kind's cost
    evolves over the run (a coordinator whose books or Zenoh entities grow shows a rising
    figure). A process's CPU after its last sample (an agent that ended between two samples)
    is taken from its exit report and counted in the slice after that sample."""
    if len(cpu_samples) < 2:
        return []
    kind = {}
    final = {}
    for r in node_reports:
        kind[r["pid"]] = r["name"] if r["name"] in ("coordinator", "recorder") else "agents"
        final[r["pid"]] = r["cpu_s"]
    launcher = os.getpid()
    served_end = cpu_samples[-1][2] or 1
    bounds = [served_end * (i + 1) / slices for i in range(slices)]

    def slice_of(served: int) -> int:
        for i, b in enumerate(bounds):
            if served <= b:
                return i
        return slices - 1

    rows = [{"kinds": {}, "served": 0, "wall_s": 0.0, "frontier_s": None}
            for _ in range(slices)]
    last: dict[int, float] = {}
    last_seen: dict[int, int] = {}
    prev = cpu_samples[0]
    for pid, c in prev[3].items():
        last[pid] = c
    for idx, sample in enumerate(cpu_samples[1:], start=1):
        wall, frontier, served, cpus = sample
        i = slice_of(served)
        row = rows[i]
        row["served"] += served - prev[2]
        row["wall_s"] += wall - prev[0]
        row["frontier_s"] = frontier if frontier is not None else row["frontier_s"]
        for pid, c in cpus.items():
            if c <= 0.0:  # gone between the listing and the read
                continue
            k = kind.get(pid, "launcher" if pid == launcher else "forkserver")
            row["kinds"][k] = row["kinds"].get(k, 0.0) + c - last.get(pid, 0.0)
            last[pid] = c
            last_seen[pid] = idx
        prev = sample
    for pid, total in final.items():  # CPU after a process's last sample
        if pid in last:
            idx = min(last_seen[pid] + 1, len(cpu_samples) - 1)
            row = rows[slice_of(cpu_samples[idx][2])]
            row["kinds"][kind[pid]] = row["kinds"].get(kind[pid], 0.0) + total - last[pid]
    out = []
    for row in rows:
        steps = row["served"] * steps_per_cav
        out.append({"served": row["served"], "wall_s": row["wall_s"],
                    "frontier_s": row["frontier_s"], "cpu_s": dict(row["kinds"]),
                    "ms_per_cav_step": {k: 1e3 * v / steps for k, v in row["kinds"].items()}
                    if steps else {}})
    return out


def print_profile(result: dict) -> None:
    """The profile of one case (:func:`cpu_profile`): CPU per CAV-step [ms] by kind in each
    tenth of the CAVs served, with the wall time and the sim time then being served."""
    per = 1e3 / result["cav_steps"]
    for role, threads in sorted((result.get("cpu_role_threads_s") or {}).items()):
        top = sorted(threads.items(), key=lambda kv: -kv[1])[:6]
        print(f"{result['case']}: {role} by thread [ms per CAV-step]: "
              + ", ".join(f"{name} {cpu * per:.2f}" for name, cpu in top))
    rows = result.get("profile") or []
    kinds = ["agents", "coordinator", "recorder", "launcher", "forkserver"]
    print(f"{result['case']}: CPU per CAV-step [ms] by process kind over the run "
          f"(launcher = the router's and the launcher's threads)")
    head = (f"{'slice':>5} {'sim t':>7} {'served':>6} {'wall s':>7} "
            + " ".join(f"{k[:8]:>8}" for k in kinds) + f" {'total':>7}")
    print(head)
    print("-" * len(head))
    for i, row in enumerate(rows):
        ms = row["ms_per_cav_step"]
        front = f"{row['frontier_s']:.0f}" if row["frontier_s"] is not None else "-"
        print(f"{i + 1:>5} {front:>7} {row['served']:>6} {row['wall_s']:>7.1f} "
              + " ".join(f"{ms.get(k, 0.0):>8.2f}" for k in kinds)
              + f" {sum(ms.values()):>7.2f}")


def window_mean_mb(samples, lo_s: float, hi_s: float) -> float | None:
    values = [s[2] for s in samples if s[1] is not None and lo_s <= s[1] < hi_s]
    return sum(values) / len(values) / 1024 if values else None


def flat_memory(result: dict) -> dict:
    """The flat-memory check on arrival minutes 10-20 and 50-60 (scaled to the run's length
    when shorter than an hour: the second and the last sixth of it)."""
    span = max((s[1] for s in result["samples"] if s[1] is not None), default=0.0)
    sixth = max(span, 1.0) / 6.0 if span < 3600 else 600.0
    early = window_mean_mb(result["samples"], sixth, 2 * sixth)
    late = window_mean_mb(result["samples"], 5 * sixth, 6 * sixth)
    ratio = late / early if early and late else None
    return {"early_window_s": [sixth, 2 * sixth], "late_window_s": [5 * sixth, 6 * sixth],
            "early_mean_mb": early, "late_mean_mb": late, "late_over_early": ratio,
            "flat": ratio is not None and abs(ratio - 1.0) <= 0.10,
            "peak_under_1gb": result["pss_peak_mb"] < 1024}


def print_table(results: list[dict]) -> None:
    head = (f"{'case':>8} {'CAVs':>5} {'wall s':>8} {'CPU s':>8} {'CPU/step ms':>11} "
            f"{'PSS peak MB':>11} {'PSS end MB':>10} {'log MB':>7} {'agents pk/mean':>14} "
            f"{'code':>4} {'viol':>4}")
    print(head)
    print("-" * len(head))
    for r in results:
        agents = (f"{r['live_agents_peak']}/{r['live_agents_mean']:.1f}"
                  if r["live_agents_peak"] is not None else "-")
        print(f"{r['case']:>8} {r['cavs']:>5} {r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} "
              f"{r['cpu_ms_per_cav_step']:>11.2f} {r['pss_peak_mb']:>11.0f} "
              f"{r['pss_final_mb']:>10.0f} {r['log_mb']:>7.1f} {agents:>14} "
              f"{r['exit_code']:>4} {r['violations']:>4}")


def print_breakdown(results: list[dict]) -> None:
    """CPU per CAV-step by process [ms]: agents, coordinator, recorder, launcher (of which
    its Python threads, the end-of-run summary, and the router's and its session's Zenoh
    threads), fork server; and the machine's load average when the case ended."""
    head = (f"{'case':>8} {'agents':>7} {'coord':>6} {'rec':>6} {'launch':>7} {'(py':>6} "
            f"{'summ':>6} {'zenoh)':>7} {'fork':>6}  {'load 1/5/15 min':>16}")
    print(head)
    print("-" * len(head))
    for r in results:
        per = 1e3 / r["cav_steps"]
        threads = r.get("cpu_launcher_threads_s") or {}
        py = threads.get("python", 0.0)
        zen = sum(v for k, v in threads.items() if k != "python")
        load = "/".join(f"{x:.1f}" for x in r.get("load_avg") or ())
        print(f"{r['case']:>8} {r['cpu_agents_s'] * per:>7.2f} "
              f"{r['cpu_coordinator_s'] * per:>6.2f} {r['cpu_recorder_s'] * per:>6.2f} "
              f"{r['cpu_launcher_s'] * per:>7.2f} {py * per:>6.2f} "
              f"{(r.get('cpu_summary_s') or 0.0) * per:>6.2f} {zen * per:>7.2f} "
              f"{r['cpu_forkserver_s'] * per:>6.2f}  {load:>16}")


def _run_in_child(case: str, args: argparse.Namespace, python: str | None = None) -> dict:
    """One case in a fresh interpreter: its own fork server, nothing left from another case.
    ``python``: another interpreter (a baseline's venv, with its own signalfree installed)."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        argv = [python or sys.executable, __file__, "--one", case, "--rate", str(args.rate),
                "--seed", str(args.seed), "--json", str(out)]
        if args.keep_logs:
            argv += ["--keep-logs", str(args.keep_logs)]
        if python:
            argv += ["--label", f"{case}@base"]
        subprocess.run(argv, check=True)
        return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="20,100,500,3600s",
                    help="comma-separated: N (CAVs) or Ns (a --duration of N sim seconds)")
    ap.add_argument("--rate", type=float, default=700.0, help="veh/h per lane")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--windows", action="store_true",
                    help="the flat-memory check for every case, not only the long ones")
    ap.add_argument("--profile", action="store_true",
                    help="also print each case's CPU per CAV-step by process kind in each "
                         "tenth of the run (how the coordinator's cost evolves)")
    ap.add_argument("--json", type=Path, help="also write every result (and PSS samples)")
    ap.add_argument("--keep-logs", type=Path, help="keep the logs in this folder")
    ap.add_argument("--baseline-python", metavar="PYTHON",
                    help="also run every case, just before, with this interpreter (a venv "
                         "with another signalfree installed, e.g. main's): a baseline "
                         "measured in the same run, labelled CASE@base")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one case, JSON to --json
    ap.add_argument("--label", help=argparse.SUPPRESS)  # internal: the case's label
    args = ap.parse_args()
    if args.one:
        case = args.one
        duration = float(case[:-1]) if case.endswith("s") else None
        vehicles = None if duration is not None else int(case)
        result = run_case(args.label or case, vehicles=vehicles, duration_s=duration, rate=args.rate,
                          seed=args.seed, keep=args.keep_logs)
        args.json.write_text(json.dumps(result))
        return
    results = []
    for case in args.cases.split(","):
        case = case.strip()
        duration = float(case[:-1]) if case.endswith("s") else None
        for python in ([args.baseline_python] if args.baseline_python else []) + [None]:
            result = _run_in_child(case, args, python)
            if duration is not None and (duration >= 3600 or args.windows) or args.windows:
                result["flat_memory"] = flat_memory(result)
            results.append(result)
            print_table([result])
    print()
    print_table(results)
    print()
    print_breakdown(results)
    if args.profile:
        for r in results:
            print()
            print_profile(r)
    for r in results:
        if r.get("cpu_compact_s") is not None:
            print(f"{r['case']}: log {r['log_recorded_mb']:.1f} MB as recorded, "
                  f"{r['log_mb']:.1f} MB compacted ({r['cpu_compact_s']:.1f} s CPU)")
    for r in results:
        if "flat_memory" in r:
            f = r["flat_memory"]
            print(f"{r['case']}: PSS mean over arrivals {f['early_window_s'][0]:.0f}-"
                  f"{f['early_window_s'][1]:.0f} s = {f['early_mean_mb'] or 0:.0f} MB, "
                  f"{f['late_window_s'][0]:.0f}-{f['late_window_s'][1]:.0f} s = "
                  f"{f['late_mean_mb'] or 0:.0f} MB (ratio {f['late_over_early'] or 0:.3f}: "
                  f"{'flat' if f['flat'] else 'NOT flat'}); peak {r['pss_peak_mb']:.0f} MB "
                  f"({'under' if f['peak_under_1gb'] else 'OVER'} 1 GB)")
        if r.get("traffic"):
            t = r["traffic"]
            print(f"{r['case']}: served {t['served']} CAVs at "
                  f"{t['served_rate_veh_h'] or 0:.0f} veh/h; live CAVs peak {t['live_peak']}, "
                  f"mean {t['live_mean'] or 0:.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
