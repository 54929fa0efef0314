"""The cost of Zenoh's miss detection and recovery at the bus seam (``common/zenoh_bus.py``,
*Recovery*): the 20-CAV run with AdvancedPublisher/AdvancedSubscriber (the default) and with
plain publishers and subscribers (``SIGNALFREE_ZENOH_RECOVERY=off``), alternated.

Each run is its own Python process (the fork server keeps the environment it started with),
the deterministic default scenario. Prints per run the wall time of ``run.main`` and the CPU
time (``process_time``) of the nodes by role (``SIGNALFREE_CPU_REPORT``), then the medians
and the ratios recovery/plain; and whether the applied states are identical (they must be).

Run: ``python benchmarks/recovery.py [--rounds R] [--vehicles N]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import hashlib, json, sys, time
from pathlib import Path
from signalfree.common.params import Params
from signalfree.common.scenario import generate
from signalfree.launch.run import RunConfig, main
from signalfree.launch.logs import open_log

def run():
    n, seed, out, rid = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
    p = Params()
    sc = generate(n, 700, seed, "mixed", p.road, p.body)
    t0 = time.perf_counter()
    summary, code = main(RunConfig(sc, p, out, rid, progress=False))
    wall = time.perf_counter() - t0
    with open_log(out) as log:
        applied = {v: [(m.k, m.t, m.v) for m in ms] for v, ms in log.plans.items()}
    print(json.dumps({"wall_s": wall, "code": code, "launcher_cpu_s": time.process_time(),
                      "applied": hashlib.sha256(json.dumps(applied, sort_keys=True)
                                                .encode()).hexdigest(),
                      "lacks": summary["log_lacks"]}))

if __name__ == "__main__":
    run()
"""


def one(mode: str, n: int, seed: int, tmp: Path, tag: str) -> dict:
    cpu_dir = tmp / f"cpu-{tag}"
    cpu_dir.mkdir()
    env = {**os.environ, "SIGNALFREE_CPU_REPORT": str(cpu_dir)}
    if mode == "plain":
        env["SIGNALFREE_ZENOH_RECOVERY"] = "off"
    else:
        env.pop("SIGNALFREE_ZENOH_RECOVERY", None)
    script = tmp / "child.py"
    script.write_text(CHILD)
    done = subprocess.run([sys.executable, str(script), str(n), str(seed),
                           str(tmp / f"{tag}.mcap"), f"b{tag}"], env=env, check=True,
                          capture_output=True, text=True)
    row = json.loads(done.stdout.strip().splitlines()[-1])
    cpu = {"recorder": 0.0, "coordinator": 0.0, "agents": 0.0}
    for f in cpu_dir.glob("*.json"):
        d = json.loads(f.read_text())
        cpu[d["name"] if d["name"] in cpu else "agents"] += d["cpu_s"]
    row["cpu"] = cpu
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rows: dict[str, list[dict]] = {"plain": [], "recovery": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for mode in (("plain", "recovery") if r % 2 == 0 else ("recovery", "plain")):
                row = one(mode, args.vehicles, args.seed, Path(tmp), f"{r}{mode}")
                rows[mode].append(row)
                c = row["cpu"]
                print(f"round {r} {mode:8}: wall {row['wall_s']:6.1f} s; CPU recorder "
                      f"{c['recorder']:.2f} s, coordinator {c['coordinator']:.2f} s, agents "
                      f"{c['agents']:.2f} s, launcher {row['launcher_cpu_s']:.2f} s; exit "
                      f"{row['code']}, lacks {row['lacks']}", flush=True)

    def med(mode: str, f) -> float:
        return statistics.median(f(row) for row in rows[mode])

    for name, f in (("wall", lambda r: r["wall_s"]),
                    ("CPU recorder", lambda r: r["cpu"]["recorder"]),
                    ("CPU coordinator", lambda r: r["cpu"]["coordinator"]),
                    ("CPU agents", lambda r: r["cpu"]["agents"]),
                    ("CPU launcher", lambda r: r["launcher_cpu_s"]),
                    ("CPU all nodes", lambda r: sum(r["cpu"].values()) + r["launcher_cpu_s"])):
        p, q = med("plain", f), med("recovery", f)
        print(f"{name:16} median plain {p:7.2f} s, recovery {q:7.2f} s, ratio {q / p:.3f}")
    same = len({row["applied"] for rs in rows.values() for row in rs}) == 1
    print(f"applied states identical: {same}")


if __name__ == "__main__":
    main()
