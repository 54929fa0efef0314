"""Does the sHEV's charge-sustaining term make the plain and the SOC-corrected costs agree?

For each W1 of the study's sHEV grid and each seed (default 1–3; 20 sHEVs, 700 veh/h/lane,
the study's runs, read from or written to its cache), this prints, with the printed W4 form
alone (``weights.soc_terminal = 0``) and with the charge-sustaining terminal term
(``weights.soc_terminal = W_T``), the mean ΔSOC per trip, the largest deficit of a trip, and
how far the plain sHEV cost is below the SOC-corrected one (mean cost per CAV, the study's
aggregation, ``launch/study/aggregate.point_summary``; the ratio does not depend on the petrol
price). The last line gives the worst (W1, seed) of each form against the 2 % of issue 10.

Run: ``python benchmarks/charge_sustaining.py [--seeds 1 2 3] [--terminal 3000] [--w1 ...]
[--jobs 2] [--cache .signalfree-cache/study]``. Deterministic: the same figures on any machine.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from signalfree.common.params import Params
from signalfree.launch.analysis.prices import OCT_2022, load_prices
from signalfree.launch.study.aggregate import point_summary
from signalfree.launch.study.cache import RunStore
from signalfree.launch.study.design import GRIDS, N_CAVS, PANELS, RATE_VEH_H_LANE, Setup
from signalfree.launch.study.tasks import make_task

AGREEMENT = 0.02  # issue 10: the plain and the SOC-corrected sHEV costs within 2 %


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--terminal", type=float, default=3000.0, help="W_T [per unit SOC]")
    ap.add_argument("--w1", type=float, nargs="+", default=list(GRIDS["shev"]),
                    help="W1 values (default the study's sHEV grid)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path(".signalfree-cache") / "study")
    args = ap.parse_args()
    forms = {"W4 only": Params(), f"W_T = {args.terminal:g}":
             Params().replace(weights={"soc_terminal": args.terminal})}
    prices = tuple(load_prices(None))
    period = next(p for p in prices if p.period == OCT_2022)
    store = RunStore(args.cache, jobs=args.jobs, progress=False)
    grid = tuple(args.w1)
    tasks = {(name, w, s): make_task("shev", s, N_CAVS, RATE_VEH_H_LANE, base, w)
             for name, base in forms.items() for w in grid for s in args.seeds}
    store.run(tasks.values(), desc="charge-sustaining")
    store.check_failures()
    print(store.summary_line())
    print(f"{'form':>14} {'W1':>5} {'seed':>4} {'mean ΔSOC':>10} {'worst ΔSOC':>10} "
          f"{'plain vs SOC-corr.':>18}")
    worst: dict[str, tuple[float, float, int]] = {}
    for name, base in forms.items():
        setup = Setup(base=base, seeds=tuple(args.seeds), n=N_CAVS, rate=RATE_VEH_H_LANE,
                      grids=GRIDS, prices=prices, panels=PANELS,
                      prices_path="the packaged series", quick=False)
        for w in grid:
            for s in args.seeds:
                entry = store.entries[tasks[(name, w, s)].key]
                point = point_summary("shev", w, [entry], setup, [period])
                cost = point["cost"][period.period]
                off = cost["plain"] / cost["soc"] - 1
                dsoc = [v["soc_end"] - v["soc_start"] for v in entry["vehicles"]]
                print(f"{name:>14} {w:5g} {s:4d} {point['mean_delta_soc']:+10.5f} "
                      f"{min(dsoc):+10.5f} {100 * off:+17.2f} %")
                if name not in worst or abs(off) > abs(worst[name][0]):
                    worst[name] = (off, w, s)
    for name, (off, w, s) in worst.items():
        verdict = "within" if abs(off) <= AGREEMENT else "outside"
        print(f"{name}: worst {100 * off:+.2f} % at W1 = {w:g}, seed {s} ({verdict} "
              f"{100 * AGREEMENT:g} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
