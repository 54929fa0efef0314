"""The optimality gap of the crossing-order policies: mean travel time per policy vs the floor.

For the paper's 20-CAV scenario (mixed, seed 1, 700 veh/h/lane) and a 100-CAV mixed scenario
at 700 veh/h/lane (seed 5): every policy of ``ORDER_POLICIES`` on the same arrivals, and the
conflict-free floor (each axis alone), each CAV alone (solo) and SUMO's actuated and static
signals when SUMO is installed (``launch/compare.py``). ``--seeds 1,2,3,4,5`` adds the mean
over those seeds of 20-CAV mixed scenarios. Deterministic in-process runs, so the numbers are
the same on any machine; only the CPU column depends on the load.

Each policy runs under both entry rules (``delay``, the paper's, and ``plan``,
``docs/models.md`` §5.8) on the same arrivals; ``--only cpu`` times the order decision alone at
1,200 veh/h/lane (2,000 arrivals, no MPC).

Run: ``python benchmarks/ordering.py [--only 20|100|seeds|cpu] [--seeds 1,2,3,4,5] [--json]``
"""

from __future__ import annotations

import argparse
import json

from signalfree.common.params import Params
from signalfree.common.scenario import generate, paper_default
from signalfree.coordinator.ordering import ORDER_POLICIES
from signalfree.launch.compare import Row, compare, format_table

ENTRY_RULES_COMPARED = ("delay", "plan")  # the paper's entry rule, then the plan entry rule


def mean_row(rows: list[Row]) -> Row:
    """The mean of one row over several scenarios (means of the per-scenario figures)."""
    def avg(field):
        values = [getattr(r, field) for r in rows]
        return None if any(v is None for v in values) else sum(values) / len(values)

    first = rows[0]
    return Row(first.name, sum(r.n for r in rows), avg("mean_s"), avg("p95_s"),
               None if first.violations is None else sum(r.violations for r in rows),
               None if first.reordered is None else sum(r.reordered for r in rows),
               avg("decision_cpu_p99_ms"), avg("stops_per_veh"), avg("throughput_veh_h"))


def decision_cpu_ms(order: str, rate_veh_h_lane: float, n: int = 2000, seed: int = 5,
                    entry_rule: str = "plan") -> dict:
    """CPU time of the order decision per arrival [ms] (p50, p99, max): the coordinator's
    ``CrossingOrder`` fed ``n`` arrivals at ``rate_veh_h_lane`` in admission order, as the
    roster releases them. No MPC runs: only the decision is timed (``process_time``)."""
    import numpy as np

    from signalfree.common.scenario import entry_lane_margin_s
    from signalfree.coordinator.ordering import Arrival, CrossingOrder, make_policy

    params = Params()
    sc = generate(n, rate_veh_h_lane, seed=seed, road=params.road, body=params.body,
                  entry_rule=entry_rule)
    book = CrossingOrder(make_policy(order, params.road,
                                     lane_margin_s=entry_lane_margin_s(sc, params)))
    for v in sc.vehicles:
        book.admit(Arrival(v.vid, v.direction, v.admit_s, v.v0_mps))
        book.take_frozen()
    cpu = np.asarray(book.decision_cpu_s) * 1e3
    return {"order": order, "rate_veh_h_lane": rate_veh_h_lane, "arrivals": n,
            "reordered": book.reordered, "p50_ms": float(np.percentile(cpu, 50)),
            "p99_ms": float(np.percentile(cpu, 99)), "max_ms": float(cpu.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", choices=("20", "100", "seeds", "cpu"), help="one part only")
    ap.add_argument("--seeds", default="", help="comma-separated seeds of 20-CAV scenarios")
    args = ap.parse_args()
    params = Params()
    cases = {"20": ("paper: 20 mixed, seed 1, 700 veh/h/lane", paper_default(params.road,
                                                                           params.body)),
             "100": ("100 mixed, seed 5, 700 veh/h/lane",
                     generate(100, 700.0, seed=5, fleet="mixed", road=params.road,
                              body=params.body))}
    out = {}
    for key, (title, sc) in cases.items():
        if args.only and key != args.only:
            continue
        rows = compare(sc, params, entry_rules=ENTRY_RULES_COMPARED)
        out[title] = [r.to_dict() for r in rows]
        if not args.json:
            print(title)
            print(format_table(rows))
            print(flush=True)
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    if seeds and args.only in (None, "seeds"):
        per_seed = [compare(generate(20, 700.0, seed=s, fleet="mixed", road=params.road,
                                     body=params.body), params,
                            entry_rules=ENTRY_RULES_COMPARED) for s in seeds]
        title = f"20 mixed, 700 veh/h/lane, mean over seeds {','.join(map(str, seeds))}"
        rows = [mean_row(group) for group in zip(*per_seed)]
        out[title] = [r.to_dict() for r in rows]
        if not args.json:
            print(title)
            print(format_table(rows))
    if args.only in (None, "cpu"):
        cpu = [decision_cpu_ms(o, 1200.0) for o in ORDER_POLICIES]
        out["order decision CPU per arrival, 1,200 veh/h/lane"] = cpu
        if not args.json:
            print("order decision CPU per arrival, 1,200 veh/h/lane, 2,000 arrivals")
            for c in cpu:
                print(f"  {c['order']:9} p50 {c['p50_ms']:.3f} ms  p99 {c['p99_ms']:.3f} ms  "
                      f"max {c['max_ms']:.3f} ms  ({c['reordered']} reordered)")
    if args.json:
        print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
