"""The CV's Willans line fitted to SUMO's HBEFA model over the CV trips of a run.

The CV's fuel model is fuel = α0 · time + α1 · (positive traction work) (``CvParams``; chosen
values α0 = 0.17 g/s, α1 = 0.0713 g/kJ, ``docs/costs.md``). This script runs a deterministic
in-process CV fleet (by default 40 CVs, seed 1, 700 veh/h/lane, the default parameters), scores
every trip with SUMO's HBEFA class (``launch/hbefa.py``, needs ``pip install 'signalfree[sumo]'``)
and prints the non-negative least-squares fit of α0, α1 to HBEFA's fuel per trip, with R² per
trip and per step, and each trip's fuel under the run's model against HBEFA's.

Run: ``python benchmarks/cv_fit.py [--vehicles 40] [--seed 1] [--class HBEFA4/PC_petrol_Euro-6ab]
[--json OUT]``. Deterministic: the same figures on any machine.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from signalfree.common.params import Params
from signalfree.common.scenario import generate
from signalfree.launch.hbefa import DEFAULT_CLASS, fit_willans, score_plans
from signalfree.launch.inprocess import run_inprocess


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=700.0)
    ap.add_argument("--class", dest="emission_class", default=DEFAULT_CLASS)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    params = Params()
    scenario = generate(args.vehicles, args.rate, args.seed, fleet="cv", road=params.road,
                        body=params.body)
    result = run_inprocess(scenario, params)
    scores = score_plans(result.plans, params, args.emission_class)
    fit = fit_willans(scores, args.emission_class)
    model = np.array([s.model_fuel_g for s in scores])
    hbefa = np.array([s.hbefa_fuel_g for s in scores])
    refit = np.array([fit.idle_fuel_g_per_s * s.duration_s + fit.fuel_g_per_kj * s.traction_work_kj
                      for s in scores])
    print(f"{len(scores)} CV trips, {fit.steps} steps; SUMO class {fit.emission_class}")
    print(f"chosen line: α0 = {params.cv.idle_fuel_g_per_s:.4f} g/s, "
          f"α1 = {params.cv.fuel_g_per_kj:.4f} g/kJ")
    print(f"HBEFA fit:   α0 = {fit.idle_fuel_g_per_s:.4f} g/s, α1 = {fit.fuel_g_per_kj:.4f} g/kJ"
          f"  (R² {fit.r2_trips:.3f} per trip, {fit.r2_steps:.3f} per step)")
    print(f"mean trip fuel: chosen line {model.mean():.2f} g, HBEFA {hbefa.mean():.2f} g "
          f"(× {hbefa.mean() / model.mean():.3f}), fitted line {refit.mean():.2f} g")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"fit": fit.__dict__, "model_mean_g": model.mean(),
                       "hbefa_mean_g": hbefa.mean()}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
