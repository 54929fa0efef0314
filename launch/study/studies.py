"""The two studies over the cached runs: :func:`tradeoff` (Fig. 3) and :func:`prices_study`
(Fig. 4).

Each says which runs it needs, has the :class:`~.cache.RunStore` read or compute them (a failed
run raises ``SignalfreeError`` after the others are done), and aggregates them
(``aggregate.py``) into a JSON-ready dict, the ``tradeoff`` and ``prices`` sections of the
output JSON.

Use::

    trade = tradeoff(setup, store)               # every fleet over its W1 grid, every seed
    prices = prices_study(setup, store, trade)   # each fleet at ≈12 s (control-zone time),
                                                 # in every price period
"""

from __future__ import annotations

from typing import Any, Mapping

from signalfree.launch.analysis.cost import fleet_mean_cost, mean_cost_gap
from signalfree.launch.study.aggregate import (TIME_FIELDS, cost_rows, find_w1, point_summary,
                                               priceable, run_stats, vehicle_rows)
from signalfree.launch.study.cache import RunStore
from signalfree.launch.study.design import FLEETS, TARGET_TIME_S, Setup


def tradeoff(setup: Setup, store: RunStore) -> dict[str, Any]:
    """Fig. 3: one point per (fleet, W1 of its grid), priced in every period of the series (the
    figure draws the panel periods)."""
    tasks = [t for f in FLEETS for w in setup.grids[f] for t in setup.tasks(f, w)]
    store.run(tasks, desc="tradeoff")
    store.check_failures()
    periods = list(setup.prices)  # every period: the claims read the curves in each
    curves: dict[str, list[dict[str, Any]]] = {}
    entries_all = []
    for fleet in FLEETS:
        curves[fleet] = []
        for w in setup.grids[fleet]:
            entries = [store.entries[t.key] for t in setup.tasks(fleet, w)]
            entries_all += entries
            curves[fleet].append(point_summary(fleet, w, entries, setup, periods))
    return {"curves": curves, "panels": list(setup.panels), "stats": run_stats(entries_all)}


def prices_study(setup: Setup, store: RunStore, trade: Mapping[str, Any]) -> dict[str, Any]:
    """Fig. 4: per fleet the W1 of a 12 s mean control-zone time (the paper's measure) on
    ``trade``, run and priced in every
    period of the series, with the sHEV–BEV gap wherever both are priced."""
    search = {f: find_w1(trade["curves"][f], TARGET_TIME_S) for f in FLEETS}
    store.run([t for f in FLEETS for t in setup.tasks(f, search[f]["w1"])], desc="prices")
    store.check_failures()
    points: dict[str, dict[str, Any]] = {}
    entries_all: list[Mapping[str, Any]] = []
    by_fleet: dict[str, list[Mapping[str, Any]]] = {}
    for f in FLEETS:
        entries = [store.entries[t.key] for t in setup.tasks(f, search[f]["w1"])]
        by_fleet[f] = entries
        entries_all += entries
        points[f] = point_summary(f, search[f]["w1"], entries, setup, setup.prices)
        for key in TIME_FIELDS:
            search[f][key] = points[f][key]
    skipped = {f: points[f]["skipped_periods"] for f in FLEETS if points[f]["skipped_periods"]}
    gaps: dict[str, dict[str, float]] = {}
    for point in setup.prices:
        if not (priceable("shev", point) and priceable("bev", point)):
            continue
        rows = cost_rows(vehicle_rows(by_fleet["shev"] + by_fleet["bev"]), point,
                         setup.cost_model, setup.base)
        gaps[point.period] = {
            "plain": mean_cost_gap(fleet_mean_cost(rows)),
            "soc": mean_cost_gap(fleet_mean_cost(rows, "pence_total_soc_corrected"))}
    series = [{"period": p.period, "label": p.label, "petrol_p_per_l": p.petrol_p_per_l,
               "electricity_gbp_per_mwh": p.electricity_gbp_per_mwh, "kind": p.kind}
              for p in setup.prices]
    return {"target_time_s": TARGET_TIME_S, "search": search, "points": points,
            "skipped": skipped, "gaps": gaps, "series": series, "stats": run_stats(entries_all)}
