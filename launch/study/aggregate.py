"""Aggregation of run records: costs per period, (fleet, W1) points, curves, the W1 search.

Plain Python (no numpy). A *point* (:func:`point_summary`) is one fleet at one W1 over every
seed: mean travel time (ours, entry delay included), mean control-zone time (the paper's),
mean entry delay and mean cost per CAV in each price period (plain and SOC-corrected,
``launch/analysis/cost.py``), pooled and per seed, with the periods that lack a price the fleet
needs. A *trade-off* is ``{"curves": {fleet: [point, ...]}, "panels": [...], ...}``
(``studies.py``); :func:`trade_curve` reads one (time, cost) curve out of it, on the paper's
control-zone time unless ``time`` says otherwise, and :func:`seed_curves` one per seed.

Use::

    point = point_summary("bev", 4.0, records, setup, [setup.period("2022-10")])
    run_stats(records)                        # safety and solver statistics over runs
    find_w1(trade["curves"]["bev"], 12.0)     # the W1 for a 12 s mean control-zone time
    interp(trade_curve(trade, "bev", "2022-10", "plain"), 12.0)   # (cost, time used, clamped)
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

from signalfree.launch.analysis.cost import CostModel, fleet_mean_cost, shev_energy_per_soc_j, trip_cost
from signalfree.common.params import Params
from signalfree.launch.analysis.prices import PricePoint
from signalfree.launch.study.design import Setup


def _mean(xs: Sequence[float]) -> float:
    return math.fsum(xs) / len(xs) if xs else math.nan


def vehicle_rows(entries: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [v for e in entries for v in e["vehicles"]]


def cost_rows(vehicles: Iterable[Mapping[str, Any]], point: PricePoint, model: CostModel,
              base: Params) -> list[dict[str, Any]]:
    e_soc = shev_energy_per_soc_j(base.shev)
    rows = []
    for v in vehicles:
        c = trip_cost(v["vtype"], v["fuel_g"], v["elec_J"], v["soc_start"], v["soc_end"], point,
                      model, shev_battery_energy_per_soc_j=e_soc)
        rows.append({"vtype": v["vtype"], "period": point.period, "pence_total": c.pence_total,
                     "pence_total_soc_corrected": c.pence_total_soc_corrected})
    return rows


def needs(vtype: str) -> str:
    return "electricity_gbp_per_mwh" if vtype == "bev" else "petrol_p_per_l"


def priceable(vtype: str, point: PricePoint) -> bool:
    return getattr(point, needs(vtype)) is not None


def run_stats(entries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Safety and solver statistics over ``entries``."""
    kinds: dict[str, int] = {}
    warning_kinds: dict[str, int] = {}
    statuses: dict[str, int] = {}
    for e in entries:
        for k, n in e["stats"]["violation_counts"].items():
            kinds[k] = kinds.get(k, 0) + n
        for k, n in e["stats"]["warning_counts"].items():
            warning_kinds[k] = warning_kinds.get(k, 0) + n
        for k, n in e["stats"]["status_counts"].items():
            statuses[k] = statuses.get(k, 0) + n
    unsafe = [e for e in entries if not e["stats"]["safety_ok"]]
    steps = sum(e["stats"]["steps"] for e in entries)
    cpu = math.fsum(e["stats"]["cpu_s"] for e in entries)
    return {
        "runs": len(entries), "unsafe_runs": len(unsafe),
        "unsafe": [f"{e['task']['fleet']} seed {e['task']['seed']} "
                   f"W1={e['task']['params']['weights']['time_per_s']:g}: "
                   + "; ".join(e["stats"].get("violation_messages", [])[:2]) for e in unsafe],
        "violations": sum(e["stats"]["violations"] for e in entries),
        "violation_counts": dict(sorted(kinds.items())),
        "warnings": sum(e["stats"]["warnings"] for e in entries),
        "warning_counts": dict(sorted(warning_kinds.items())),
        "max_relax_gap": max((e["stats"]["max_relax_gap"] for e in entries), default=0.0),
        "status_counts": dict(sorted(statuses.items())),
        "incomplete": sum(len(e["stats"].get("incomplete", [])) for e in entries),
        "cav_steps": steps, "cpu_s": cpu,
        "cpu_ms_per_cav_step": 1e3 * cpu / steps if steps else math.nan,
    }


def _seed_cost(vehicles: Sequence[Mapping[str, Any]], point: PricePoint, setup: Setup,
               fleet: str) -> tuple[float, float]:
    rows = cost_rows(vehicles, point, setup.cost_model, setup.base)
    return (fleet_mean_cost(rows)[fleet].mean_pence,
            fleet_mean_cost(rows, "pence_total_soc_corrected")[fleet].mean_pence)


def point_summary(fleet: str, w1: float, entries: Sequence[Mapping[str, Any]], setup: Setup,
                  periods: Iterable[PricePoint]) -> dict[str, Any]:
    """One (fleet, W1) point: mean travel times and mean cost per CAV in each period, pooled
    over every CAV of every seed and, for the seeds' spread, per seed (``seed_*``)."""
    vehicles = vehicle_rows(entries)
    cost: dict[str, Any] = {}
    seed_cost: dict[str, Any] = {}
    skipped: list[str] = []
    for point in periods:
        if not priceable(fleet, point):
            skipped.append(point.period)
            continue
        rows = cost_rows(vehicles, point, setup.cost_model, setup.base)
        plain = fleet_mean_cost(rows)[fleet]
        soc = fleet_mean_cost(rows, "pence_total_soc_corrected")[fleet]
        cost[point.period] = {"plain": plain.mean_pence, "soc": soc.mean_pence,
                              "plain_std": plain.std_pence, "n_negative": plain.n_negative}
        per_seed = [_seed_cost(e["vehicles"], point, setup, fleet) for e in entries]
        seed_cost[point.period] = {"plain": [c for c, _ in per_seed],
                                   "soc": [c for _, c in per_seed]}
    stats = run_stats(entries)
    out = {"fleet": fleet, "w1": w1, "seeds": [e["task"]["seed"] for e in entries],
           "n_cavs": len(vehicles)}
    for key, field in TIME_FIELDS.items():
        out[key] = _mean([v[field] for v in vehicles])
        out[f"seed_{key}"] = [_mean([v[field] for v in e["vehicles"]]) for e in entries]
    shev = [v for v in vehicles if v.get("soc_start") is not None]
    out.update(mean_delta_soc=_mean([v["soc_end"] - v["soc_start"] for v in shev]),
               cost=cost, seed_cost=seed_cost, skipped_periods=skipped,
               violations=stats["violations"], max_relax_gap=stats["max_relax_gap"])
    return out


# The travel-time measures of a point: its key -> the vehicle record's field. Travel time is
# ours (arrival to exit, entry delays included); control-zone time is the paper's (entry of the
# control zone to exit, no entry delay); the paper's claims are judged on the paper's.
TIME_FIELDS = {"mean_travel_time_s": "travel_time_s",
               "mean_control_zone_s": "control_zone_s", "mean_delay_s": "delay_s"}
PAPER_TIME = "mean_control_zone_s"  # what a claim's "≈ 11.5 s" and "≈ 12 s" are measured on
OUR_TIME = "mean_travel_time_s"
TIME_LABELS = {PAPER_TIME: "control-zone time (the paper's; no entry delay)",
               OUR_TIME: "travel time (ours: arrival to exit, entry delay included)"}


def trade_curve(trade: Mapping[str, Any], fleet: str, period: str, kind: str,
                time: str = PAPER_TIME) -> list[tuple[float, float]]:
    """(mean ``time``, mean cost of ``kind``) of each trade-off point priced in ``period``."""
    return [(p[time], p["cost"][period][kind]) for p in trade["curves"][fleet]
            if period in p["cost"]]


def seed_curves(trade: Mapping[str, Any], fleet: str, period: str, kind: str,
                time: str = PAPER_TIME) -> dict[int, list[tuple[float, float]]]:
    """Per seed, (its mean ``time``, its mean cost of ``kind``) of each trade-off point."""
    out: dict[int, list[tuple[float, float]]] = {}
    for p in trade["curves"][fleet]:
        if period not in p.get("seed_cost", {}):
            continue
        for seed, t, c in zip(p["seeds"], p[f"seed_{time}"], p["seed_cost"][period][kind]):
            out.setdefault(seed, []).append((t, c))
    return out


def x_span(curve: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """(smallest x, largest x) of ``curve``; (nan, nan) for an empty one."""
    xs = [x for x, _ in curve]
    return (min(xs), max(xs)) if xs else (math.nan, math.nan)


def interp(points: Sequence[tuple[float, float]], x: float) -> tuple[float, float, bool]:
    """Piecewise-linear y(x) through ``points`` (x sorted), clamped at the ends.

    Returns (y, x_used, clamped).
    """
    pts = sorted(points)
    if not pts:
        return math.nan, math.nan, True
    if x <= pts[0][0]:
        return pts[0][1], pts[0][0], x < pts[0][0]
    if x >= pts[-1][0]:
        return pts[-1][1], pts[-1][0], x > pts[-1][0]
    for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
        if x0 <= x <= x1:
            f = 0.0 if x1 == x0 else (x - x0) / (x1 - x0)
            return y0 + f * (y1 - y0), x, False
    return pts[-1][1], pts[-1][0], True  # not reached


def round_sig(x: float, digits: int = 3) -> float:
    return float(f"{x:.{digits}g}")


def find_w1(curve: Sequence[Mapping[str, Any]], target_s: float,
            time: str = PAPER_TIME) -> dict[str, Any]:
    """The W1 whose mean ``time`` is ``target_s``, interpolated in log W1 on ``curve``.

    Scans consecutive grid points (by W1) for the first pair that brackets the target. If none
    does, the grid point nearest to it, and the note says so.
    """
    pts = sorted((p["w1"], p[time]) for p in curve)
    for (wa, ta), (wb, tb) in zip(pts, pts[1:]):
        if (ta - target_s) * (tb - target_s) <= 0 and ta != tb:
            f = (target_s - ta) / (tb - ta)
            w = round_sig(math.exp(math.log(wa) + f * (math.log(wb) - math.log(wa))))
            return {"w1": w, "bracketed": True,
                    "note": f"interpolated (log W1) between W1={wa:g} ({ta:.2f} s) and "
                            f"W1={wb:g} ({tb:.2f} s)"}
    w, t = min(pts, key=lambda p: abs(p[1] - target_s))
    lo, hi = min(p[1] for p in pts), max(p[1] for p in pts)
    return {"w1": w, "bracketed": False,
            "note": f"{target_s:g} s lies outside the swept range {lo:.2f}–{hi:.2f} s; "
                    f"took the nearest grid point W1={w:g} ({t:.2f} s)"}
