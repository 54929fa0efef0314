"""The optimality gap of the crossing-order policies: mean travel time per policy vs the floor.

For the paper's 20-CAV scenario (mixed, seed 1, 700 veh/h/lane) and a 100-CAV mixed scenario
at 700 veh/h/lane (seed 5): every policy of ``ORDER_POLICIES`` on the same arrivals, and the
conflict-free floor (each axis alone, ``launch/compare.py``). Deterministic in-process runs,
so the numbers are the same on any machine; only the CPU column depends on the load.

Run: ``python benchmarks/ordering.py [--json]``
"""

from __future__ import annotations

import argparse
import json

from signalfree.common.params import Params
from signalfree.common.scenario import generate, paper_default
from signalfree.launch.compare import compare, format_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", choices=("20", "100"), help="one scenario only")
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
        rows = compare(sc, params)
        out[title] = [r.to_dict() for r in rows]
        if not args.json:
            print(title)
            print(format_table(rows))
            print(flush=True)
    if args.json:
        print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
