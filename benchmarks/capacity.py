"""The capacity study: mean delay and saturation rate per crossing-order policy and for SUMO.

For each rate (veh/h/lane) the same arrivals — ``generate(duration_s=D, rate, seed)``, every
arrival in [0, D) — are run under every policy of ``coordinator/ordering.ORDER_POLICIES``
(so a policy added there appears here) as deterministic in-process runs, and by SUMO with
its actuated signal (``launch/sumo_baseline.py``; skipped when SUMO is not installed). Per
point: the mean and p95 **delay** (travel time − the same CAV alone on an empty road, the
issue's control delay; the solo time is interpolated in v0 on a grid of ``signalfree solo``
runs per type, ``--solo-points``), the safety violations (signalfree), and the saturation
verdict of ``launch/analysis/saturation.py`` (mean delay over 60 s, or N(t) growing over the
last half of the horizon). The **saturation rate** of a row is the lowest rate whose point
is saturated; "> R" when none of the swept rates is.

An hour of arrivals at 1,200 veh/h/lane is 4,800 CAVs (about 0.35 s of CPU each), so the
default horizon is 10 minutes; ``--duration 3600`` is the full study. Each point is cached
(``--cache``, one JSON per policy, rate, duration, seed and fleet), so a study can be run in
pieces (``--policies``, ``--rates``, several processes) and the table and figure rebuilt
from the cache at no cost.

Run::

    python benchmarks/capacity.py [--duration 600] [--rates 300,500,700,900,1100,1200]
        [--policies fifo,mindelay,sumo] [--seed 1] [--fleet mixed] [--cache DIR]
        [--figure docs/capacity.png [--overlay 3600]] [--out docs/capacity.json] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from signalfree.common.params import Params
from signalfree.common.scenario import VEHICLE_TYPES, Scenario, generate
from signalfree.coordinator.ordering import ORDER_POLICIES
from signalfree.launch.analysis.assessment import assess
from signalfree.launch.analysis.saturation import DELAY_LIMIT_S, judge, saturation_rate

SUMO = "sumo"  # the row of SUMO's actuated signal
RATES = (300, 500, 700, 900, 1100, 1200)  # [veh/h/lane]


def solo_table(params: Params, points: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """vtype -> (v0 grid [m/s], solo travel time [s]) of ``points`` solo runs each."""
    from signalfree.vehicle_agent.controller import run_solo

    road = params.road
    grid = np.linspace(road.v_min_mps, road.v_max_mps, points)
    return {vt: (grid, np.array([run_solo(vt, float(v), params).travel_time_s for v in grid]))
            for vt in VEHICLE_TYPES}


def solo_times(scenario: Scenario, table) -> dict[str, float]:
    return {v.vid: float(np.interp(v.v0_mps, *table[v.vtype])) for v in scenario.vehicles}


def run_point(name: str, scenario: Scenario, params: Params) -> dict:
    """Arrivals, exits (inf: never left) and figures of one run of ``name``."""
    cpu0 = time.process_time()
    extra: dict = {}
    if name == SUMO:
        from signalfree.launch.sumo_baseline import run_sumo

        res = run_sumo(scenario, params, "actuated")
        arrival = {v.vid: v.arrival_s for v in scenario.vehicles}
        exits = {vid: arrival[vid] + t for vid, t in res.travel_s.items()}
        extra["violations"] = None
    else:
        from signalfree.launch.inprocess import run_inprocess

        r = run_inprocess(scenario, params, order=name)
        a = assess(r.plans, params, scenario=scenario)
        exits = {vid: tt.exit_s for vid, tt in a.travel.items()}
        extra["violations"] = len(a.verdict.violations)
        cpu = r.ordering.get("decision_cpu_s")
        extra["decision_cpu_p99_ms"] = float(np.percentile(cpu, 99)) * 1e3 if cpu else None
    extra["cpu_s"] = time.process_time() - cpu0
    return {"arrival_s": [v.arrival_s for v in scenario.vehicles],
            "exit_s": [exits.get(v.vid, float("inf")) for v in scenario.vehicles],
            "vids": [v.vid for v in scenario.vehicles], **extra}


def figures(point: dict, solo: dict[str, float], duration_s: float) -> dict:
    travel = [e - a for a, e in zip(point["arrival_s"], point["exit_s"]) if np.isfinite(e)]
    delay = [e - a - solo[vid] for vid, a, e in
             zip(point["vids"], point["arrival_s"], point["exit_s"]) if np.isfinite(e)]
    mean_delay = float(np.mean(delay)) if delay else None
    verdict = judge(point["arrival_s"], point["exit_s"], horizon_s=duration_s,
                    mean_delay_s=mean_delay)
    return {"n": len(point["vids"]), "completed": len(travel),
            "mean_travel_s": float(np.mean(travel)) if travel else None,
            "mean_delay_s": mean_delay,
            "p95_delay_s": float(np.percentile(delay, 95)) if delay else None,
            "violations": point.get("violations"),
            "decision_cpu_p99_ms": point.get("decision_cpu_p99_ms"),
            "cpu_s": point["cpu_s"], "verdict": verdict.to_dict()}


def study(rates, names, *, duration_s: float, seed: int, fleet: str, cache: Path,
          solo_points: int, params: Params, log=print, run: bool = True) -> dict:
    """{name: {rate: figures}} (points from the cache where they are there; ``run=False``:
    only those)."""
    cache.mkdir(parents=True, exist_ok=True)
    table_path = cache / f"solo-{solo_points}.json"
    if table_path.exists():
        raw = json.loads(table_path.read_text())
        table = {vt: (np.array(g), np.array(t)) for vt, (g, t) in raw.items()}
    else:
        table = solo_table(params, solo_points)
        table_path.write_text(json.dumps({vt: (g.tolist(), t.tolist())
                                          for vt, (g, t) in table.items()}))
    out: dict = {name: {} for name in names}
    for rate in rates:
        scenario = generate(rate_veh_h_lane=float(rate), seed=seed, fleet=fleet,
                            road=params.road, body=params.body, duration_s=duration_s)
        solo = solo_times(scenario, table)
        for name in names:
            path = cache / f"{name}-r{rate}-d{duration_s:g}-s{seed}-{fleet}.json"
            if path.exists():
                point = json.loads(path.read_text())
            elif not run:
                continue
            else:
                log(f"running {name} at {rate} veh/h/lane, {len(scenario.vehicles)} arrivals",
                    flush=True)
                point = run_point(name, scenario, params)
                path.write_text(json.dumps(point))
            out[name][rate] = figures(point, solo, duration_s)
    return out


def saturation_label(pts: dict, rates) -> str:
    """The saturation rate as a sentence part: "900", "<= 900" (a lower rate of the sweep was
    not run), "> 1100" (none of the rates run is saturated), "-" (nothing run)."""
    from signalfree.launch.analysis.saturation import SaturationVerdict

    done = [r for r in rates if r in pts]
    if not done:
        return "-"
    s = saturation_rate({r: SaturationVerdict(**pts[r]["verdict"]) for r in done})
    if s is None:
        return f"> {max(done)}"
    return f"{s:g}" if all(r in pts for r in rates if r < s) else f"<= {s:g}"


def label(name: str) -> str:
    return "SUMO actuated signal" if name == SUMO else f"signalfree {name}"


def format_table(rows: dict, rates) -> str:
    def cell(f):
        if f is None or f["mean_delay_s"] is None:
            return "-"
        mark = "*" if f["verdict"]["saturated"] else ""
        return f"{f['mean_delay_s']:.1f}{mark}"

    header = f"{'mean delay [s]':24}" + "".join(f"{r:>9}" for r in rates) + f"{'saturates at':>14}"
    lines = [header]
    for name, pts in rows.items():
        lines.append(f"{label(name):24}" + "".join(f"{cell(pts.get(r)):>9}" for r in rates)
                     + f"{saturation_label(pts, rates):>14}")
    return "\n".join(lines)


def plot(rows: dict, rates, path: Path, duration_s: float, overlay: dict | None = None,
         overlay_s: float | None = None) -> None:
    """Mean delay and queue trend against the rate; ``overlay``: the rows of another horizon
    (dashed). One colour per policy; x marks a saturated point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    colours = {name: f"C{i}" for i, name in enumerate(dict.fromkeys([*rows, *(overlay or {})]))}
    for study_rows, horizon_s, style in ((rows, duration_s, "-o"),
                                         (overlay or {}, overlay_s, "--s")):
        for name, pts in study_rows.items():
            rs = [r for r in rates if r in pts and pts[r]["mean_delay_s"] is not None]
            if not rs:
                continue
            tag = f"{label(name)}, {horizon_s / 60:g} min"
            ax.plot(rs, [pts[r]["mean_delay_s"] for r in rs], style, color=colours[name],
                    label=tag)
            bx.plot(rs, [pts[r]["verdict"]["trend_veh_per_min"] for r in rs], style,
                    color=colours[name], label=tag)
            sat = [r for r in rs if pts[r]["verdict"]["saturated"]]
            ax.plot(sat, [pts[r]["mean_delay_s"] for r in sat], "kx", ms=10)
    ax.axhline(DELAY_LIMIT_S, color="grey", ls=":", lw=1)
    ax.set(xlabel="arrival rate [veh/h/lane]", ylabel="mean delay [s]", yscale="log",
           title="mean delay (x: saturated)")
    bx.set(xlabel="arrival rate [veh/h/lane]", ylabel="queue trend [veh/min]",
           title="trend of N(t) over the last half of the horizon")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="[s] of arrivals per point")
    ap.add_argument("--rates", default=",".join(map(str, RATES)))
    ap.add_argument("--policies", default=",".join((*ORDER_POLICIES, SUMO)),
                    help="crossing-order policies and 'sumo' (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fleet", default="mixed")
    ap.add_argument("--solo-points", type=int, default=15)
    ap.add_argument("--cache", type=Path, default=Path(".capacity-cache"))
    ap.add_argument("--figure", type=Path)
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    ap.add_argument("--overlay", type=float, metavar="D",
                    help="[s] also draw the cached points of this horizon (nothing is run)")
    ap.add_argument("--no-run", dest="run", action="store_false",
                    help="run nothing: the table and figure of the cached points only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rates = [int(r) for r in args.rates.split(",") if r.strip()]
    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    bad = [n for n in names if n not in (*ORDER_POLICIES, SUMO)]
    if bad:
        raise SystemExit(f"unknown policy {', '.join(bad)}; choose from "
                         f"{', '.join((*ORDER_POLICIES, SUMO))}")
    if SUMO in names:
        from signalfree.launch.sumo_baseline import available

        if not available():
            print("SUMO is not installed (pip install 'signalfree[sumo]'): no SUMO row")
            names.remove(SUMO)
    rows = study(rates, names, duration_s=args.duration, seed=args.seed, fleet=args.fleet,
                 cache=args.cache, solo_points=args.solo_points, params=Params(), run=args.run)
    result = {"duration_s": args.duration, "seed": args.seed, "fleet": args.fleet,
              "rates": rates, "rows": rows,
              "saturation_rate": {n: saturation_label(p, rates) for n, p in rows.items()}}
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.figure:
        overlay = None if args.overlay is None else study(
            rates, names, duration_s=args.overlay, seed=args.seed, fleet=args.fleet,
            cache=args.cache, solo_points=args.solo_points, params=Params(), run=False)
        plot(rows, rates, args.figure, args.duration, overlay, args.overlay)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{args.duration / 60:g} min of arrivals, seed {args.seed}, {args.fleet}; "
              f"* = saturated (mean delay > {DELAY_LIMIT_S:g} s or the queue keeps growing)")
        print(format_table(rows, rates))


if __name__ == "__main__":
    main()
