"""The paper's claims beside the values measured here: :func:`claim_rows`, the claims table.

Each row is ``{"claim", "paper", "measured", "verdict", "note"}`` (strings), from the claims in
MODEL-NOTES ("Claims"): CV always the most expensive (:func:`cv_most_expensive`), the sHEV–BEV
cost gaps at ≈11.5 s on the trade-off curves (:func:`gap_at_time`) and at ≈12 s in the price
study, and FIFO with no conflict. A gap "agrees" within :data:`GAP_TOLERANCE` of the paper's,
with the plain or the SOC-corrected sHEV cost. :func:`pct` formats a fraction for every table.

Use::

    rows = claim_rows(setup, trade, prices, run_stats(records))
    gap_at_time(trade, "2022-10", 11.5)   # {"plain", "soc", "t_used", "note", ...}
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from signalfree.launch.analysis.cost import shev_bev_ratio_factor
from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, Q4_2021
from signalfree.launch.study.aggregate import interp, trade_curve, x_span
from signalfree.launch.study.design import CLAIM_TIME_S, FLEETS, Setup

GAP_TOLERANCE = 0.10  # a measured gap "agrees" within 10 percentage points of the paper's


def pct(x: float | None) -> str:
    """A fraction as whole percent ("53 %"); "n/a" for None or a non-finite value."""
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.0f} %"


def gap_at_time(trade: Mapping[str, Any], period: str, t_s: float) -> dict[str, Any]:
    """sHEV–BEV cost gap at mean travel time ``t_s`` on the two trade-off curves.

    Where ``t_s`` lies outside the times both curves reach, the nearest time both reach (or,
    with no overlap, each curve's nearest point) is used, and ``t_used`` / ``note`` say so.
    """
    bev = trade_curve(trade, "bev", period, "plain")
    lo = max(x_span(trade_curve(trade, "shev", period, "plain"))[0], x_span(bev)[0])
    hi = min(x_span(trade_curve(trade, "shev", period, "plain"))[1], x_span(bev)[1])
    note = ""
    t_used = t_s
    if lo <= hi:
        if not lo <= t_s <= hi:
            t_used = min(max(t_s, lo), hi)
            note = (f"{t_s:g} s is outside the times both fleets reach ({lo:.2f}–{hi:.2f} s); "
                    f"compared at {t_used:.2f} s")
    else:
        note = "the sHEV and BEV curves do not overlap in travel time; each at its nearest point"
    cost_bev, _, _ = interp(bev, t_used)
    out: dict[str, Any] = {"t_target": t_s, "t_used": t_used, "note": note,
                           "bev": cost_bev}
    for kind in ("plain", "soc"):
        c, _, _ = interp(trade_curve(trade, "shev", period, kind), t_used)
        out[f"shev_{kind}"] = c
        out[kind] = c / cost_bev - 1 if cost_bev > 0 else math.nan
    return out


def cv_most_expensive(trade: Mapping[str, Any], prices: Mapping[str, Any]) -> dict[str, Any]:
    """Compare the CV with the dearest other cost (sHEV plain, sHEV SOC-corrected, BEV).

    On the trade-off: at every CV point whose travel time the other curve reaches (both
    panels); at 12 s: in every period where all three are priced.
    """
    n = fails = 0
    worst = math.inf
    failures: list[str] = []
    for period in trade["panels"]:
        others = {k: trade_curve(trade, f, period, kind) for k, (f, kind) in
                  {"sHEV": ("shev", "plain"), "sHEV (SOC-corrected)": ("shev", "soc"),
                   "BEV": ("bev", "plain")}.items()}
        for t, c_cv in trade_curve(trade, "cv", period, "plain"):
            for name, curve in others.items():
                lo, hi = x_span(curve)
                if not lo <= t <= hi:
                    continue
                c, _, _ = interp(curve, t)
                n += 1
                margin = c_cv / c - 1 if c > 0 else math.inf
                worst = min(worst, margin)
                if c_cv <= c:
                    fails += 1
                    failures.append(f"{period} at {t:.2f} s: CV {c_cv:.3f} p ≤ {name} {c:.3f} p")
    for period in [s["period"] for s in prices["series"]]:
        cost = {f: prices["points"][f]["cost"].get(period) for f in FLEETS}
        if any(c is None for c in cost.values()):
            continue
        c_cv = cost["cv"]["plain"]
        for name, c in (("sHEV", cost["shev"]["plain"]), ("sHEV (SOC-corrected)",
                                                          cost["shev"]["soc"]),
                        ("BEV", cost["bev"]["plain"])):
            n += 1
            worst = min(worst, c_cv / c - 1 if c > 0 else math.inf)
            if c_cv <= c:
                fails += 1
                failures.append(f"{period} at ≈12 s: CV {c_cv:.3f} p ≤ {name} {c:.3f} p")
    return {"comparisons": n, "failures": fails, "min_margin": worst, "examples": failures[:5]}


def _agrees(measured: float, paper: float) -> bool:
    return math.isfinite(measured) and abs(measured - paper) <= GAP_TOLERANCE


def _gap_verdict(m: Mapping[str, float], paper: float) -> str:
    ok = [name for name, key in (("plain", "plain"), ("SOC-corrected", "soc"))
          if _agrees(m[key], paper)]
    return f"agrees ({', '.join(ok)})" if ok else "differs"


def claim_rows(setup: Setup, trade: Mapping[str, Any], prices: Mapping[str, Any],
           stats: Mapping[str, Any]) -> list[dict[str, str]]:
    """The paper's claims (MODEL-NOTES "Claims") beside the values measured here."""
    rows: list[dict[str, str]] = []
    cv = cv_most_expensive(trade, prices)
    if cv["comparisons"] == 0:
        rows.append({"claim": "CV is always the most expensive", "paper": "always",
                     "measured": "no comparable points", "verdict": "not measured", "note": ""})
    else:
        rows.append({
            "claim": "CV is always the most expensive (Fig. 3, Fig. 4)",
            "paper": "always",
            "measured": (f"CV dearest in {cv['comparisons'] - cv['failures']} of "
                         f"{cv['comparisons']} comparisons; smallest margin "
                         f"{pct(cv['min_margin'])}"),
            "verdict": "agrees" if cv["failures"] == 0 else "differs",
            "note": ("compared with sHEV (plain and SOC-corrected) and BEV at equal mean travel "
                     "time on the trade-off curves, and at ≈12 s in every priced period"
                     + ("; fails: " + "; ".join(cv["examples"]) if cv["failures"] else ""))})

    # At ≈ 11.5 s, Oct 2022 vs Oct 2021 (Fig. 3)
    have_oct = all(p in trade["panels"] for p in (OCT_2021, OCT_2022))
    if have_oct:
        f_oct = shev_bev_ratio_factor(setup.period(OCT_2021), setup.period(OCT_2022))
        g21 = gap_at_time(trade, OCT_2021, CLAIM_TIME_S)
        g22 = gap_at_time(trade, OCT_2022, CLAIM_TIME_S)
        where = f"at {g22['t_used']:.2f} s" + (f" ({g22['note']})" if g22["note"] else "")
        rows.append({"claim": "At ≈11.5 s the sHEV's cost reaches the BEV's, Oct 2022 prices",
                     "paper": "gap 0 %",
                     "measured": f"gap {pct(g22['plain'])} plain, {pct(g22['soc'])} "
                                 f"SOC-corrected, {where}",
                     "verdict": _gap_verdict(g22, 0.0), "note": ""})
        rows.append({"claim": "… while the gap is 53 % with Oct 2021 prices",
                     "paper": "gap 53 %",
                     "measured": f"gap {pct(g21['plain'])} plain, {pct(g21['soc'])} "
                                 f"SOC-corrected, {where}",
                     "verdict": _gap_verdict(g21, 0.53),
                     "note": f"the same runs priced twice: (1+gap) scales by {f_oct:.3f} from "
                             "Oct 2021 to Oct 2022, so 0 % and 53 % cannot both hold (0 % in "
                             f"Oct 2022 implies {pct(1 / f_oct - 1)} in Oct 2021)"})
    else:
        rows.append({"claim": "At ≈11.5 s: sHEV = BEV in Oct 2022, 53 % gap in Oct 2021",
                     "paper": "0 % / 53 %", "measured": "not measured",
                     "verdict": "not measured",
                     "note": "needs the panels 2021-10 and 2022-10"})

    # 2021 Q4 → Oct 2022 at ≈ 12 s (Fig. 4)
    gaps = prices["gaps"]
    if Q4_2021 in gaps and OCT_2022 in gaps:
        f = shev_bev_ratio_factor(setup.period(Q4_2021), setup.period(OCT_2022))
        q4, o22 = gaps[Q4_2021], gaps[OCT_2022]
        t = {k: prices["points"][k]["mean_travel_time_s"] for k in ("shev", "bev")}
        at = f"sHEV {t['shev']:.2f} s, BEV {t['bev']:.2f} s"
        rows.append({"claim": "At ≈12 s the sHEV–BEV gap is 83 % with 2021 Q4 prices",
                     "paper": "gap 83 %",
                     "measured": f"gap {pct(q4['plain'])} plain, {pct(q4['soc'])} "
                                 f"SOC-corrected ({at})",
                     "verdict": _gap_verdict(q4, 0.83), "note": ""})
        rows.append({"claim": "… and falls to 30 % with Oct 2022 prices",
                     "paper": "gap 30 %",
                     "measured": f"gap {pct(o22['plain'])} plain, {pct(o22['soc'])} "
                                 f"SOC-corrected ({at})",
                     "verdict": _gap_verdict(o22, 0.30),
                     "note": f"(1+gap) scales by {f:.3f} from 2021 Q4 to Oct 2022, so 83 % and "
                             f"30 % cannot both hold (30 % implies {pct(1.30 / f - 1)} in "
                             "2021 Q4)"})
    else:
        rows.append({"claim": "At ≈12 s the gap falls from 83 % (2021 Q4) to 30 % (Oct 2022)",
                     "paper": "83 % → 30 %", "measured": "not measured",
                     "verdict": "not measured",
                     "note": "needs the periods 2021-Q4 and 2022-10 with both prices"})

    kinds = stats["violation_counts"]
    conflicts = {k: kinds.get(k, 0) for k in ("order", "rear_end", "lateral", "non_finite")}
    rows.append({"claim": "All CAVs cross in FIFO order with no rear-end or lateral conflict",
                 "paper": "no conflict",
                 "measured": (f"{stats['violations']} violation(s) in {stats['runs']} runs "
                              f"({', '.join(f'{k} {n}' for k, n in conflicts.items())}); "
                              f"max ζ·v − 1 = {stats['max_relax_gap']:.1e}"),
                 "verdict": "agrees" if stats["violations"] == 0 else "differs",
                 "note": "audited on the applied trajectories (launch/analysis/safety.py)"
                         + ("; unsafe: " + "; ".join(stats["unsafe"][:3])
                            if stats["unsafe"] else "")})
    return rows
