"""A seeded fault campaign: random CAV kills and a loss × delay grid, one table.

Every run is deterministic and in-process (``launch/inprocess.py``: the real coordinator and
agents over the in-memory bus), so a row is reproducible from its seeds:

- ``fault-free``: the scenario as is (the reference of the travel-time cost);
- ``kills``: ``--kill-runs`` runs, each killing 1–3 CAVs chosen at random at random steps
  (k uniform in [0, α−1], inside and outside the merging zone): the agent stops publishing and
  its liveliness token goes, as a ``kill -9`` would;
- ``loss × delay``: a grid of the channel model (bursty loss, mean burst 3 messages; delay
  with a jitter of a fifth of it) on every CAV's relayed plans.

Columns: runs, faults injected (kills; for the grid, messages lost), violations among the
survivors (rear-end, lateral, order: the one assessment), CAVs completed / surviving, mean
travel time over completed trips and its cost against the fault-free run, and the steps the
CAVs planned on a stale predecessor's braking envelope (the safe state).

Run: ``python benchmarks/faults.py [--vehicles 20] [--seed 1] [--kill-runs 10]
[--loss 0,0.1,0.3] [--delay-ms 0,100,300] [--jobs 1] [--json]``
"""

from __future__ import annotations

import argparse
import json
import random
import time
from concurrent.futures import ProcessPoolExecutor


def _one(job: dict) -> dict:
    from signalfree.common.channel import ChannelParams
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate
    from signalfree.launch.analysis.assessment import assess
    from signalfree.launch.inprocess import run_inprocess

    params = Params()
    sc = generate(job["vehicles"], 700, job["seed"], "mixed", params.road, params.body)
    network = ChannelParams(**job["network"]) if job.get("network") else None
    t0 = time.perf_counter()
    result = run_inprocess(sc, params, network=network, kills=job.get("kills") or {})
    wall = time.perf_counter() - t0
    a = assess(result.plans, params, scenario=sc)
    killed = set(result.killed)
    violations = a.verdict.violations  # all of them: a killed CAV's record counts too
    lost = sum(d.get("lost", 0) for d in result.channel_counts.values())
    return {"label": job["label"], "kills": len(killed), "lost": lost,
            "violations": len(violations), "kinds": sorted({f.kind for f in violations}),
            "completed": len(a.travel), "survivors": len(sc.vehicles) - len(killed),
            "mean_tt_s": a.mean_travel_time_s,
            "safe_state_steps": sum(result.safe_state_steps.values()), "wall_s": wall}


def jobs_of(args) -> list[dict]:
    base = {"vehicles": args.vehicles, "seed": args.seed}
    jobs = [{**base, "label": "fault-free"}]
    rng = random.Random(args.seed * 7919 + 1)
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate

    p = Params()
    vids = [v.vid for v in generate(args.vehicles, 700, args.seed, "mixed", p.road,
                                    p.body).vehicles]
    for _ in range(args.kill_runs):
        victims = rng.sample(vids, rng.randint(1, min(3, len(vids))))
        kills = {v: rng.randint(0, p.road.exit_step - 1) for v in victims}
        jobs.append({**base, "label": "kills", "kills": kills})
    for loss in args.loss:
        for delay in args.delay_ms:
            if loss == 0 and delay == 0:
                continue
            jobs.append({**base, "label": f"loss {loss:.0%} × delay {delay:g} ms",
                         "network": {"loss": loss, "burst_len_msgs": 3.0, "delay_ms": delay,
                                     "jitter_ms": delay / 5, "seed": args.seed}})
    return jobs


def table(rows: list[dict]) -> str:
    ref = next(r["mean_tt_s"] for r in rows if r["label"] == "fault-free")
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["label"], []).append(r)
    head = (f"{'campaign':<26} {'runs':>4} {'faults':>7} {'violations':>10} "
            f"{'completed':>11} {'mean tt [s]':>11} {'cost [s]':>9} {'safe steps':>10}")
    lines = [head, "-" * len(head)]
    for label, rs in groups.items():
        faults = sum(r["kills"] for r in rs) if label == "kills" else sum(r["lost"] for r in rs)
        unit = "kills" if label in ("kills", "fault-free") else "lost"
        tts = [r["mean_tt_s"] for r in rs if r["mean_tt_s"] is not None]
        tt = sum(tts) / len(tts) if tts else float("nan")
        lines.append(
            f"{label:<26} {len(rs):>4} {faults:>5} {unit[0]} {sum(r['violations'] for r in rs):>10} "
            f"{sum(r['completed'] for r in rs):>5}/{sum(r['survivors'] for r in rs):<5} "
            f"{tt:>11.2f} {tt - ref:>+9.2f} {sum(r['safe_state_steps'] for r in rs):>10}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--kill-runs", type=int, default=10)
    ap.add_argument("--loss", type=lambda s: [float(x) for x in s.split(",")],
                    default=[0.0, 0.1, 0.3])
    ap.add_argument("--delay-ms", type=lambda s: [float(x) for x in s.split(",")],
                    default=[0.0, 100.0, 300.0])
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="also print every run as JSON")
    args = ap.parse_args()
    jobs = jobs_of(args)
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(_one, jobs))
    else:
        rows = [_one(j) for j in jobs]
    if args.json:
        for r, j in zip(rows, jobs):
            print(json.dumps({**r, "kills_at": j.get("kills"), "network": j.get("network")}))
    print(table(rows))
    print(f"{len(rows)} runs, {time.perf_counter() - t0:.0f} s wall")


if __name__ == "__main__":
    main()
