"""The cost of ``signalfree run --secure``: the 20-CAV run, plain and secure, alternated.

Each round runs the deterministic default scenario twice in this one process, once plain
(``--no-secure``) and once secure (per-run credentials, the router's access control, mutual
TLS), in alternating order so that load on the machine falls on both alike. Prints the wall
time of every run, the median ratio secure/plain, and whether the applied states of the two
modes are identical (they must be: security changes who may say what, not what is said).

Run: ``python benchmarks/secure.py [--rounds R] [--vehicles N]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def applied(path: Path) -> dict:
    from signalfree.launch.logs import open_log

    with open_log(path) as run:
        return {vid: [(m.k, m.t, m.v, m.fuel_g, m.elec_J, m.soc) for m in ms]
                for vid, ms in run.plans.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    from signalfree.common.params import Params
    from signalfree.common.scenario import generate
    from signalfree.launch.run import RunConfig
    from signalfree.launch.run import main as run_main

    params = Params()
    sc = generate(args.vehicles, 700, args.seed, "mixed", params.road, params.body)
    walls: dict[bool, list[float]] = {False: [], True: []}
    states: dict[bool, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for secure in ((False, True) if r % 2 == 0 else (True, False)):
                out = Path(tmp) / f"r{r}-{'secure' if secure else 'plain'}.mcap"
                t0 = time.perf_counter()
                summary, code = run_main(RunConfig(sc, params, out, f"b{r}{int(secure)}",
                                                   progress=False, secure=secure))
                wall = time.perf_counter() - t0
                walls[secure].append(wall)
                states.setdefault(secure, applied(out))
                print(f"round {r} {'secure' if secure else 'plain '}: {wall:6.1f} s wall, "
                      f"exit {code}, safe {summary['safety']['ok']}", flush=True)
    ratios = [s / p for s, p in zip(walls[True], walls[False])]
    print(f"plain  median {statistics.median(walls[False]):.1f} s; "
          f"secure median {statistics.median(walls[True]):.1f} s")
    print(f"secure/plain per round: {', '.join(f'{x:.3f}' for x in ratios)}; "
          f"median {statistics.median(ratios):.3f}")
    print(f"applied states identical: {states[False] == states[True]}")


if __name__ == "__main__":
    main()
