"""The paper's claims beside the values measured here: :func:`claim_rows`, the claims table.

Each row is ``{"claim", "paper", "measured", "verdict", "note"}`` (strings) and ``data`` (the
numbers they are formatted from), from the claims in docs/model-notes.md ("Claims"): CV always
the most expensive (:func:`cv_most_expensive`), the sHEV–BEV cost gaps at ≈11.5 s and ≈12 s,
each read at its own time on the trade-off curves (:func:`gap_at_time`, the paper's
control-zone time, with the seeds' spread), and FIFO with no conflict. One measure reaches a
verdict: the SOC-corrected sHEV cost (:data:`MEASURE`); a gap "agrees" within
:data:`GAP_TOLERANCE` of the paper's, and every verdict says how far it is, in percentage
points. :func:`pct` formats a fraction for every table.

Use::

    rows = claim_rows(setup, trade, prices, run_stats(records))
    gap_at_time(trade, "2022-10", 11.5)   # {"plain", "soc", "t_used", "note", ...}
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from signalfree.launch.analysis.cost import shev_bev_ratio_factor
from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, Q4_2021
from signalfree.launch.study.aggregate import (PAPER_TIME, interp, seed_curves, trade_curve,
                                               x_span)
from signalfree.launch.study.design import CLAIM_TIME_S, FLEETS, TARGET_TIME_S, Setup

GAP_TOLERANCE = 0.10  # a measured gap "agrees" within 10 percentage points of the paper's
# The one measure a verdict is reached on: the SOC-corrected sHEV cost (docs/costs.md), which
# charges the fuel that puts back the charge a trip borrowed. The plain cost is shown beside
# it, never used for a verdict.
MEASURE = "soc"
MEASURE_LABEL = "SOC-corrected"


def pct(x: float | None) -> str:
    """A fraction as whole percent ("53 %"); "n/a" for None or a non-finite value."""
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.0f} %"


def _std(xs: list[float]) -> float:
    if len(xs) < 2:
        return math.nan
    m = math.fsum(xs) / len(xs)
    return math.sqrt(math.fsum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def gap_at_time(trade: Mapping[str, Any], period: str, t_s: float,
                time: str = PAPER_TIME) -> dict[str, Any]:
    """sHEV–BEV cost gap at mean ``time`` ``t_s`` on the two trade-off curves, with the seeds'
    spread.

    The pooled curves (every CAV of every seed) give ``plain`` and ``soc``; each seed's own
    two curves, interpolated at the same time, give ``seed_soc`` (the seeds whose curves
    reach it) and ``soc_sd``, their standard deviation. Where ``t_s`` lies outside the times
    both pooled curves reach, the nearest time both reach (or, with no overlap, each curve's
    nearest point) is used: ``reached`` is false and ``t_used`` / ``note`` say so.
    """
    shev = trade_curve(trade, "shev", period, "plain", time)
    bev = trade_curve(trade, "bev", period, "plain", time)
    lo = max(x_span(shev)[0], x_span(bev)[0])
    hi = min(x_span(shev)[1], x_span(bev)[1])
    note = ""
    t_used = t_s
    if lo <= hi:
        if not lo <= t_s <= hi:
            t_used = min(max(t_s, lo), hi)
            note = (f"{t_s:g} s is outside the times both fleets reach ({lo:.2f}–{hi:.2f} s); "
                    f"compared at {t_used:.2f} s")
    else:
        note = "the sHEV and BEV curves do not overlap in time; each at its nearest point"
    cost_bev, _, _ = interp(bev, t_used)  # with no overlap, interp clamps each curve
    out: dict[str, Any] = {"t_target": t_s, "t_used": t_used if lo <= hi else math.nan,
                           "reached": lo <= t_s <= hi,
                           "span": [lo, hi], "note": note, "bev": cost_bev, "time": time}
    for kind in ("plain", "soc"):
        c, _, _ = interp(trade_curve(trade, "shev", period, kind, time), t_used)
        out[f"shev_{kind}"] = c
        out[kind] = c / cost_bev - 1 if cost_bev > 0 else math.nan
    s_shev = seed_curves(trade, "shev", period, MEASURE, time)  # (no spread without overlap)
    s_bev = seed_curves(trade, "bev", period, "plain", time)
    seed_gaps: list[float] = []
    for seed in sorted(set(s_shev) & set(s_bev)):
        a, b = s_shev[seed], s_bev[seed]
        if not all(x_span(c)[0] <= t_used <= x_span(c)[1] for c in (a, b)):
            continue
        ca, _, _ = interp(a, t_used)
        cb, _, _ = interp(b, t_used)
        if cb > 0:
            seed_gaps.append(ca / cb - 1)
    out["seed_soc"] = seed_gaps
    out["soc_sd"] = _std(seed_gaps)
    out["seeds"] = len(set(s_shev) & set(s_bev))
    return out


def cv_most_expensive(trade: Mapping[str, Any], prices: Mapping[str, Any]) -> dict[str, Any]:
    """Compare the CV with the sHEV (SOC-corrected, the one measure) and the BEV.

    On the trade-off: at every CV point whose control-zone time the other curve reaches (both
    panels); at 12 s: in every period where all three are priced.
    """
    n = fails = 0
    worst = math.inf
    failures: list[str] = []
    others_of = {"sHEV (SOC-corrected)": ("shev", MEASURE), "BEV": ("bev", "plain")}
    for period in trade["panels"]:
        others = {k: trade_curve(trade, f, period, kind) for k, (f, kind) in others_of.items()}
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
        for name, c in (("sHEV (SOC-corrected)", cost["shev"][MEASURE]),
                        ("BEV", cost["bev"]["plain"])):
            n += 1
            worst = min(worst, c_cv / c - 1 if c > 0 else math.inf)
            if c_cv <= c:
                fails += 1
                failures.append(f"{period} at ≈12 s: CV {c_cv:.3f} p ≤ {name} {c:.3f} p")
    return {"comparisons": n, "failures": fails, "min_margin": worst, "examples": failures[:5]}


def pp(x: float) -> str:
    """A difference of two fractions in signed percentage points ("+34 pp")."""
    return "n/a" if not math.isfinite(x) else f"{100 * x:+.0f} pp"


def gap_verdict(gap: Mapping[str, Any], paper: float) -> tuple[str, float]:
    """(verdict, distance): the SOC-corrected gap against the paper's, within
    :data:`GAP_TOLERANCE`, and how far from it in percentage points."""
    d = gap[MEASURE] - paper
    if not math.isfinite(d):
        return "not measured", d
    text = f"{'agrees' if abs(d) <= GAP_TOLERANCE else 'differs'}: {pp(d)} from the paper"
    if not gap["reached"]:
        text += f", {at(gap)} (not reached)"
    return text, d


def at(gap: Mapping[str, Any]) -> str:
    """Where a gap was read: "at 12.48 s", or at each fleet's nearest point."""
    t = gap["t_used"]
    if t is None or not math.isfinite(t):
        return "at each fleet's nearest point"
    return f"at {t:.2f} s"


def _measured(gap: Mapping[str, Any]) -> str:
    sd = gap["soc_sd"]
    spread = (f" ± {100 * sd:.0f} pp (s.d. over {len(gap['seed_soc'])} of {gap['seeds']} "
              "seeds)" if math.isfinite(sd) else "")
    return (f"gap {pct(gap[MEASURE])}{spread} {MEASURE_LABEL}, {at(gap)} "
            f"(plain {pct(gap['plain'])}, not used)")


def _gap_row(claim: str, paper: float, gap: Mapping[str, Any], note: str) -> dict[str, Any]:
    verdict, d = gap_verdict(gap, paper)
    if not gap["reached"]:
        note = (gap["note"] + "; " + note) if note else gap["note"]
    return {"claim": claim, "paper": f"gap {pct(paper)}", "measured": _measured(gap),
            "verdict": verdict, "note": note,
            "data": {"paper": paper, "measured": gap[MEASURE], "plain": gap["plain"],
                     "distance": d, "soc_sd": gap["soc_sd"], "t_target": gap["t_target"],
                     "t_used": gap["t_used"], "reached": gap["reached"]}}


def claim_rows(setup: Setup, trade: Mapping[str, Any], prices: Mapping[str, Any],
               stats: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's claims (docs/model-notes.md "Claims") beside the values measured here.

    Every gap claim is read at the control-zone time it names (the paper's measure) on the
    trade-off curves, with the seeds' spread, and judged on the SOC-corrected cost only. Each
    row carries its numbers in ``data`` (what the table prints is formatted from them).
    """
    rows: list[dict[str, Any]] = []
    cv = cv_most_expensive(trade, prices)
    if cv["comparisons"] == 0:
        rows.append({"claim": "CV is always the most expensive", "paper": "always",
                     "measured": "no comparable points", "verdict": "not measured", "note": "",
                     "data": {}})
    else:
        rows.append({
            "claim": "CV is always the most expensive (Fig. 3, Fig. 4)",
            "paper": "always",
            "measured": (f"CV dearest in {cv['comparisons'] - cv['failures']} of "
                         f"{cv['comparisons']} comparisons; smallest margin "
                         f"{pct(cv['min_margin'])}"),
            "verdict": "agrees" if cv["failures"] == 0 else "differs",
            "note": ("compared with the sHEV (SOC-corrected) and the BEV at equal control-zone "
                     "time on the trade-off curves, and at ≈12 s in every priced period"
                     + ("; fails: " + "; ".join(cv["examples"]) if cv["failures"] else "")),
            "data": {"comparisons": cv["comparisons"], "failures": cv["failures"],
                     "min_margin": cv["min_margin"]}})

    def priced(period: str) -> bool:
        return setup.has_period(period) and all(
            period in p["cost"] for f in ("shev", "bev") for p in trade["curves"][f])

    # At ≈ 11.5 s, Oct 2022 vs Oct 2021 (Fig. 3)
    if priced(OCT_2021) and priced(OCT_2022):
        f_oct = shev_bev_ratio_factor(setup.period(OCT_2021), setup.period(OCT_2022))
        rows.append(_gap_row("At ≈11.5 s the sHEV's cost reaches the BEV's, Oct 2022 prices", 0.0,
                             gap_at_time(trade, OCT_2022, CLAIM_TIME_S), ""))
        rows.append(_gap_row(
            "… while the gap is 53 % with Oct 2021 prices", 0.53,
            gap_at_time(trade, OCT_2021, CLAIM_TIME_S),
            f"the same runs priced twice: (1+gap) scales by {f_oct:.3f} from Oct 2021 to "
            f"Oct 2022, so 0 % and 53 % cannot both hold (0 % in Oct 2022 implies "
            f"{pct(1 / f_oct - 1)} in Oct 2021)"))
    else:
        rows.append({"claim": "At ≈11.5 s: sHEV = BEV in Oct 2022, 53 % gap in Oct 2021",
                     "paper": "0 % / 53 %", "measured": "not measured",
                     "verdict": "not measured", "note": "needs the periods 2021-10 and 2022-10",
                     "data": {}})

    # 2021 Q4 → Oct 2022 at ≈ 12 s (Fig. 4)
    if priced(Q4_2021) and priced(OCT_2022):
        f = shev_bev_ratio_factor(setup.period(Q4_2021), setup.period(OCT_2022))
        fig4 = prices["gaps"]
        t = {k: prices["points"][k][PAPER_TIME] for k in ("shev", "bev")}

        def runs_note(period: str) -> str:
            g = fig4.get(period)
            return ("" if g is None else
                    f"the ≈12 s runs of Fig. 4 (sHEV {t['shev']:.2f} s, BEV {t['bev']:.2f} s): "
                    f"{pct(g[MEASURE])}")

        rows.append(_gap_row("At ≈12 s the sHEV–BEV gap is 83 % with 2021 Q4 prices", 0.83,
                             gap_at_time(trade, Q4_2021, TARGET_TIME_S), runs_note(Q4_2021)))
        rows.append(_gap_row(
            "… and falls to 30 % with Oct 2022 prices", 0.30,
            gap_at_time(trade, OCT_2022, TARGET_TIME_S),
            "; ".join(x for x in (runs_note(OCT_2022),
                                  f"(1+gap) scales by {f:.3f} from 2021 Q4 to Oct 2022, so 83 % "
                                  f"and 30 % cannot both hold (30 % implies {pct(1.30 / f - 1)} "
                                  "in 2021 Q4)") if x)))
    else:
        rows.append({"claim": "At ≈12 s the gap falls from 83 % (2021 Q4) to 30 % (Oct 2022)",
                     "paper": "83 % → 30 %", "measured": "not measured",
                     "verdict": "not measured",
                     "note": "needs the periods 2021-Q4 and 2022-10 with both prices",
                     "data": {}})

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
                            if stats["unsafe"] else ""),
                 "data": {"violations": stats["violations"], "runs": stats["runs"],
                          "max_relax_gap": stats["max_relax_gap"]}})
    return rows
