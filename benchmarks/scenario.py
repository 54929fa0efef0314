"""The paper's 20-CAV run as separate processes: wall and CPU time, start-up, relay latency.

Measures, for the deterministic run of the default scenario (seed 1, 700 veh/h per lane):

- wall time from launch to the closed log, and the fork server's start (import + build);
- CPU time of every node (agents, coordinator, recorder; each reports ``process_time`` at exit)
  and of the launcher itself;
- agent processes: the most alive at once and their mean over the wall time (each is started
  shortly before its CAV is admitted, ``launch/supervisor.py``);
- relay latency: the delay between a plan arriving at the launcher's own subscriber and the
  coordinator's relayed copy of it arriving there (both over the same router), p50/p99;
- per-step solve time reported by the agents (wall time, so it includes waiting for a core
  when more agents than cores are busy).

With ``--routers N`` the run uses N linked routers on loopback (``run --routers``). With
``--compare-routers A B`` it instead measures the wall time of A-router against B-router runs
in this one process, alternating (after one warm-up run that starts the fork server), and
prints each run's wall and CPU time (every process, the launcher's routers included), the
medians of each and their ratios B/A, and whether every run's applied
states are bit-identical to the first one's (issue 13's target: 3 routers at most 20 %
slower than one).

Run: ``python benchmarks/scenario.py [--seed S] [--vehicles N] [--routers N]``
     ``python benchmarks/scenario.py --compare-routers 1 3 [--repeats 4]``
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--routers", type=int, default=1, help="linked routers (1..8)")
    ap.add_argument("--compare-routers", type=int, nargs=2, metavar=("A", "B"),
                    help="alternate A-router and B-router runs; report the wall-time ratio")
    ap.add_argument("--repeats", type=int, default=4, help="runs of each, with --compare-routers")
    args = ap.parse_args()
    if args.compare_routers:
        compare_routers(args.vehicles, args.seed, *args.compare_routers, args.repeats)
        return
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate
    from signalfree.launch.run import CPU_REPORT_ENV, RunConfig
    from signalfree.launch.run import main as run_main

    params = Params()
    sc = generate(args.vehicles, 700, args.seed, "mixed", params.road, params.body)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ[CPU_REPORT_ENV] = tmp
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        summary, code = run_main(RunConfig(sc, params, Path(tmp) / "bench.mcap", "bench",
                                           progress=False, measure_relay=True,
                                           routers=args.routers))
        wall = time.perf_counter() - t0
        cpu_launcher = time.process_time() - cpu0
        reports = [json.loads(p.read_text()) for p in Path(tmp).glob("*.json")]
    stats = summary["_stats"]
    cpu_nodes = sum(r["cpu_s"] for r in reports)
    agents = [r for r in reports if r["name"].startswith("v")]
    agents_alive = summary["run"]["agent_processes"]
    relay = np.array(stats["relay_latency_s"]) * 1e3
    print(f"run: {args.vehicles} CAVs, seed {args.seed}, {args.routers} router(s) "
          f"(mesh ready in {stats['mesh_ready_s']:.2f} s), exit code {code}, "
          f"safety {'ok' if summary['safety']['ok'] else 'VIOLATION'}")
    print(f"wall time, launch to closed log: {wall:8.2f} s  (fork server launched in "
          f"{stats['forkserver_s']:.2f} s; its preload overlaps the recorder's start)")
    print(f"CPU time: nodes {cpu_nodes:8.2f} s (agents {sum(r['cpu_s'] for r in agents):.2f} s, "
          f"{len(agents)} reports), launcher {cpu_launcher:.2f} s")
    print(f"agent processes alive: peak {agents_alive['live_peak']}, "
          f"mean {agents_alive['live_mean']:.1f}")
    if relay.size:
        print(f"relay latency: p50 {np.percentile(relay, 50):7.2f} ms, "
              f"p99 {np.percentile(relay, 99):7.2f} ms  ({relay.size} relayed plans)")
    print(f"solve per step (agent wall): p50 {summary['solve_ms_p50']:.2f} ms, "
          f"p99 {summary['solve_ms_p99']:.2f} ms")


def applied_states(path: Path) -> dict:
    """Every CAV's plans, without what differs between runs (solve_ms, pid)."""
    from signalfree.common.messages import PlanMessage, decode_message
    from signalfree.launch.recording import LogReader

    out: dict = {}
    with LogReader(path) as reader:
        for rec in reader.messages():
            if rec.topic.endswith("/plan"):
                m = decode_message(rec.payload)
                if isinstance(m, PlanMessage):
                    out.setdefault(m.vid, []).append(
                        (m.k, m.t, m.v, m.fuel_g, m.elec_J, m.soc, m.pred_t, m.pred_E,
                         m.status, m.used, m.order, m.direction, m.vtype))
    return {vid: sorted(ms) for vid, ms in out.items()}


def compare_routers(n: int, seed: int, a: int, b: int, repeats: int) -> None:
    """Alternate ``a``- and ``b``-router runs (a b a b ..., after a warm-up); print the ratio."""
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate
    from signalfree.launch.run import CPU_REPORT_ENV, RunConfig
    from signalfree.launch.run import main as run_main

    params = Params()
    sc = generate(n, 700, seed, "mixed", params.road, params.body)
    walls: dict[int, list[float]] = {a: [], b: []}
    cpus: dict[int, list[float]] = {a: [], b: []}  # [s] all processes; the routers are threads
    #                                                 of this one, so its CPU time counts them
    reference = None
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        # the nodes are forked by the fork server, which keeps the environment it started with
        reports = Path(tmp) / "cpu"
        reports.mkdir()
        os.environ[CPU_REPORT_ENV] = str(reports)
        order = [a] + [r for _ in range(repeats) for r in (a, b)]  # the first: warm-up
        for i, routers in enumerate(order):
            out = Path(tmp) / f"run{i}.mcap"
            t0, cpu0 = time.perf_counter(), time.process_time()
            summary, code = run_main(RunConfig(sc, params, out, f"cmp{i}", progress=False,
                                               routers=routers))
            wall = time.perf_counter() - t0
            cpu = time.process_time() - cpu0
            for report in reports.glob("*.json"):  # this run's nodes; gone for the next one
                cpu += json.loads(report.read_text())["cpu_s"]
                report.unlink()
            states = applied_states(out)
            reference = states if reference is None else reference
            same = states == reference
            identical &= same
            label = "warm-up" if i == 0 else f"run {i}"
            print(f"{label:8s} routers {routers}: wall {wall:6.2f} s, CPU {cpu:6.2f} s, "
                  f"exit code {code}, "
                  f"mesh ready {summary['_stats']['mesh_ready_s']:.2f} s, "
                  f"{'identical' if same else 'DIFFERENT'} applied states", flush=True)
            if i:
                walls[routers].append(wall)
                cpus[routers].append(cpu)
    med_a, med_b = float(np.median(walls[a])), float(np.median(walls[b]))
    pairs = [wb / wa for wa, wb in zip(walls[a], walls[b])]
    print(f"{n} CAVs, seed {seed}: median wall {a} router(s) {med_a:.2f} s, "
          f"{b} router(s) {med_b:.2f} s; ratio {b}/{a} = {med_b / med_a:.3f} "
          f"(per pair {', '.join(f'{r:.3f}' for r in pairs)}); applied states "
          f"{'bit-identical in every run' if identical else 'DIFFER between runs'}")
    cpu_a, cpu_b = float(np.median(cpus[a])), float(np.median(cpus[b]))
    print(f"median CPU time of all processes: {a} router(s) {cpu_a:.2f} s, {b} router(s) "
          f"{cpu_b:.2f} s; ratio {b}/{a} = {cpu_b / cpu_a:.3f}")


if __name__ == "__main__":
    main()
