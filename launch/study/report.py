"""The text outputs: the tables on stdout and ``report.md``.

:func:`format_tradeoff` and :func:`format_prices` are the tables ``signalfree study`` prints;
:func:`write_report` writes ``out/report.md``: the setup, the figures, the claims table
(``claims.py``), the 12 s operating point, safety, and where we agree with the paper and why
(``docs/study.md``, "report").

Use::

    print(format_tradeoff(trade))
    print(format_prices(prices))
    write_report(setup, store, trade, prices, stats, claim_rows(...), Path("study-out"))
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from signalfree.launch.analysis.cost import shev_bev_ratio_factor
from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, Q4_2021
from signalfree.common.version import __version__
from signalfree.launch.study.aggregate import needs, x_span
from signalfree.launch.study.cache import RunStore
from signalfree.launch.study.claims import GAP_TOLERANCE, pct
from signalfree.launch.study.design import (CLAIM_TIME_S, FLEET_LABELS, FLEETS, TARGET_TIME_S,
                                            Setup)


def format_tradeoff(trade: Mapping[str, Any]) -> str:
    lines = ["trade-off (mean over all CAVs of all seeds):",
             "  fleet    W1  travel [s]  " + "  ".join(
                 f"{p} plain / SOC [p]" for p in trade["panels"]) + "  violations"]
    for fleet in FLEETS:
        for p in trade["curves"][fleet]:
            costs = "  ".join(
                f"{p['cost'][per]['plain']:7.3f} / {p['cost'][per]['soc']:7.3f}    "
                if per in p["cost"] else f"{'n/a':>21}    " for per in trade["panels"])
            lines.append(f"  {fleet:4} {p['w1']:6g}  {p['mean_travel_time_s']:10.2f}  {costs}"
                         f"  {p['violations']}")
    return "\n".join(lines)


def format_prices(prices: Mapping[str, Any]) -> str:
    lines = [f"W1 for a {prices['target_time_s']:g} s mean travel time:"]
    for f in FLEETS:
        s = prices["search"][f]
        lines.append(f"  {f:4}  W1={s['w1']:g} -> {s['mean_travel_time_s']:.2f} s ({s['note']})")
    lines.append("mean cost per CAV [p] (sHEV: plain / SOC-corrected):")
    for s in prices["series"]:
        per = s["period"]
        cells = []
        for f in FLEETS:
            c = prices["points"][f]["cost"].get(per)
            if c is None:
                cells.append(f"{f} n/a")
            elif f == "shev":
                cells.append(f"{f} {c['plain']:.3f} / {c['soc']:.3f}")
            else:
                cells.append(f"{f} {c['plain']:.3f}")
        gap = prices["gaps"].get(per)
        g = f"  gap {pct(gap['plain'])} / {pct(gap['soc'])}" if gap else ""
        lines.append(f"  {per:8} ({s['kind']:13}) " + ", ".join(cells) + g)
    for f, periods in prices["skipped"].items():
        lines.append(f"  skipped for {f}: {', '.join(periods)} (no {needs(f).split('_')[0]} "
                     "price in the series)")
    return "\n".join(lines)


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def write_report(setup: Setup, store: RunStore, trade: Mapping[str, Any],
                 prices: Mapping[str, Any], stats: Mapping[str, Any],
                 rows: Sequence[Mapping[str, str]], out: Path) -> Path:
    """``out/report.md``: setup, figures, the claims table, the 12 s point, safety, discussion."""
    w = setup.base.weights
    lines = [
        "# signalfree study report",
        "",
        "Reproduction of Tang et al., IFAC 2023, §4 (Figs. 3–4): the travelling cost of sHEV "
        "fleets against CV and BEV fleets as UK electricity prices rose from 2021 to 2022. "
        "Written by `signalfree study report`; `docs/study.md` explains every step.",
        "",
        "## Setup",
        "",
        f"- Software version {__version__}; "
        + ("**quick mode** (a smoke test, not the study); " if setup.quick else "")
        + f"{len(setup.seeds)} seed(s) ({', '.join(map(str, setup.seeds))}), {setup.n} CAVs "
        f"per run, {setup.rate:g} veh/h per lane, single-type fleets (the same seed gives the "
        "same traffic for every fleet).",
        "- W1 (`weights.time_per_s`) grids: " + "; ".join(
            f"{FLEET_LABELS[f]} {', '.join(f'{x:g}' for x in setup.grids[f])}" for f in FLEETS)
        + ".",
        f"- Other weights fixed: W2 brake {w.brake_per_kj:g} per kJ, W3 fuel {w.fuel_per_g:g} "
        f"per g, W4 SOC {w.soc_dev:g} per SOC², BEV energy {w.elec_per_kj:g} per kJ.",
        f"- Prices: {setup.prices_path}; trade-off panels {', '.join(setup.panels)}. Cost model: "
        "`launch/analysis/cost.py` defaults (`docs/costs.md`).",
        f"- Runs: {stats['runs']} ({store.cached} read from the cache, {store.computed} computed "
        f"now); {stats['cav_steps']} CAV-steps, {stats['cpu_ms_per_cav_step']:.1f} ms of CPU per "
        "CAV-step (measured in the runs themselves).",
        "",
        "## Figures",
        "",
        "![Trade-off](tradeoff.png)",
        "",
        "Fig. 3 analogue: mean cost per CAV against mean travel time, one curve per fleet "
        "(sHEV dashed: SOC-corrected). Dotted lines at 11.5 s and 12 s. "
        "[SVG](tradeoff.svg)",
        "",
        "![Prices](prices.png)",
        "",
        "Fig. 4 analogue: top, the price series by kind; bottom, the mean cost per CAV at "
        "≈12 s mean travel time in every period. [SVG](prices.svg)",
        "",
        "## The paper's claims beside ours",
        "",
        "A cost gap is (cost_sHEV − cost_BEV) / cost_BEV, with the plain sHEV fuel cost and "
        "with the SOC-corrected one (`launch/analysis/cost.mean_cost_gap`). A gap agrees within "
        f"{100 * GAP_TOLERANCE:.0f} percentage points.",
        "",
        "| Claim | Paper | Measured here | Verdict | Note |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append("| " + " | ".join(_md_escape(r[k]) for k in
                                        ("claim", "paper", "measured", "verdict", "note")) + " |")
    lines += ["", "## The 12 s operating point (Fig. 4)", "",
              "| Fleet | W1 | Mean travel time | How W1 was found |", "|---|---|---|---|"]
    for f in FLEETS:
        s = prices["search"][f]
        lines.append(f"| {FLEET_LABELS[f]} | {s['w1']:g} | {s['mean_travel_time_s']:.2f} s | "
                     f"{_md_escape(s['note'])} |")
    lines += ["", "| Period | Kind | Petrol p/L | Electricity GBP/MWh | CV p | sHEV p | "
              "sHEV SOC-corr. p | BEV p | Gap plain | Gap SOC-corr. |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for s in prices["series"]:
        per = s["period"]
        c = {f: prices["points"][f]["cost"].get(per) for f in FLEETS}
        gap = prices["gaps"].get(per)

        def cell(f: str, kind: str = "plain") -> str:
            return "skipped" if c[f] is None else f"{c[f][kind]:.3f}"

        def num(x: float | None) -> str:
            return "—" if x is None else f"{x:g}"

        lines.append(f"| {s['label']} ({per}) | {s['kind']} | {num(s['petrol_p_per_l'])} | "
                     f"{num(s['electricity_gbp_per_mwh'])} | {cell('cv')} | {cell('shev')} | "
                     f"{cell('shev', 'soc')} | {cell('bev')} | "
                     f"{pct(gap['plain']) if gap else '—'} | {pct(gap['soc']) if gap else '—'} |")
    if prices["skipped"]:
        lines += ["", "Skipped (the series has no price the type needs): " + "; ".join(
            f"{FLEET_LABELS[f]}: {', '.join(p)}" for f, p in prices["skipped"].items()) + "."]
    lines += ["", "## Safety", "",
              f"{stats['violations']} violation(s) over {stats['runs']} runs "
              f"({stats['unsafe_runs']} unsafe run(s); by kind: "
              f"{stats['violation_counts'] or 'none'}); {stats['warnings']} warning(s); "
              f"max relaxation gap ζ·v − 1 over every plan {stats['max_relax_gap']:.2e}; "
              f"solver statuses {stats['status_counts']}; incomplete trips "
              f"{stats['incomplete']}."]
    if stats["unsafe"]:
        lines += [""] + [f"- {_md_escape(u)}" for u in stats["unsafe"][:20]]
    lines += ["", "## Where we agree, where not, and why", ""] + _discussion(setup, trade, prices)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _discussion(setup: Setup, trade: Mapping[str, Any], prices: Mapping[str, Any]) -> list[str]:
    out = []
    have = all(setup.has_period(p) for p in (OCT_2021, OCT_2022, Q4_2021))
    if have:
        f1 = shev_bev_ratio_factor(setup.period(OCT_2021), setup.period(OCT_2022))
        f2 = shev_bev_ratio_factor(setup.period(Q4_2021), setup.period(OCT_2022))
        out.append(
            f"- **The two gap claims cannot both hold.** For fixed runs, every cost is linear in "
            f"its own price, so (1 + gap) scales by (petrol/electricity) between periods: "
            f"×{f1:.3f} from Oct 2021 to Oct 2022 and ×{f2:.3f} from 2021 Q4 "
            "(`launch/analysis/cost.shev_bev_ratio_factor`, MODEL-NOTES). The paper's 0 % (Oct 2022) "
            f"implies {pct(1 / f1 - 1)} in Oct 2021, not 53 %; its 30 % (Oct 2022) implies "
            f"{pct(1.30 / f2 - 1)} in 2021 Q4, not 83 %; and 0 % and 30 % at nearly the same "
            "operating point contradict each other. Our gaps obey these factors exactly, so at "
            "most the ratio between periods can agree.")
        g = prices["gaps"].get(OCT_2022)
        if g:
            for kind, name in (("plain", "plain"), ("soc", "SOC-corrected")):
                near = ("the 11.5 s claim (0 %)" if abs(g[kind]) < abs(g[kind] - 0.30)
                        else "the 12 s claim (30 %)")
                out.append(f"- At ≈12 s our Oct 2022 gap, {name}, is {pct(g[kind])}: nearer "
                           f"{near} of the two Oct 2022 claims.")
    span = {f: x_span([(p["mean_travel_time_s"], 0.0) for p in trade["curves"][f]])
            for f in FLEETS}
    fastest = max(lo for lo, _ in span.values())  # the fastest time every fleet reaches
    text = ("- **Travel-time ranges.** Mean travel times the W1 sweep reaches: "
            + "; ".join(f"{FLEET_LABELS[f]} {lo:.2f}–{hi:.2f} s" for f, (lo, hi) in span.items())
            + f". The traction limit a_max = {setup.base.road.a_max_mps2:g} m/s² (the paper "
            "states none) and the traffic's own delays bound how fast a fleet can go.")
    if fastest > CLAIM_TIME_S:
        text += (f" Not every fleet reaches the paper's {CLAIM_TIME_S:g} s (one fleet's fastest "
                 f"mean is {fastest:.2f} s), so the {CLAIM_TIME_S:g} s rows are compared at the "
                 "nearest time both the sHEV and the BEV reach.")
    for f in FLEETS:
        lo, hi = span[f]
        if not lo <= TARGET_TIME_S <= hi:
            text += (f" The {FLEET_LABELS[f]} never reaches {TARGET_TIME_S:g} s "
                     f"({lo:.2f}–{hi:.2f} s): its ≈12 s point is its nearest grid point.")
    out.append(text)
    g = prices["gaps"].get(OCT_2022)
    shev_span = span["shev"][1] - span["shev"][0]
    others = min(span[f][1] - span[f][0] for f in ("cv", "bev"))
    if g and g["soc"] > g["plain"] + 0.2:
        out.append(
            "- **The sHEV's battery.** Its objective counts the SOC deviation from the trip's "
            "initial SOC (`weights.soc_reference = \"trip\"`, `docs/models.md` §8), yet its "
            "trips still end below that SOC (a receding horizon keeps planning to win the "
            "charge back at its end), so the plain fuel cost counts that energy as free: at "
            "≈12 s the Oct 2022 gap is "
            f"{pct(g['plain'])} plain against {pct(g['soc'])} SOC-corrected. "
            "The SOC-corrected cost charges the fuel that puts the charge back and is the "
            "fairer comparison with the BEV. With eq. 27 as printed (`soc_reference = "
            "\"horizon\"`) the drain is about four times larger."
            + (f" The sHEV also slows down less than the others when W1 falls (its curve spans "
               f"{shev_span:.2f} s against at least {others:.2f} s for CV and BEV)."
               if shev_span < 0.5 * others else ""))
    out.append("- **Coefficients.** The CV (Willans line) and BEV (P_b = P_m + β P_m²) "
               "coefficients and the BEV charging efficiency are our documented choices "
               "(`docs/costs.md`, `common/params.py`), not the paper's, which it does not "
               "print; the level of every CV and BEV cost, and so every gap, depends on them.")
    out.append("- **Prices.** Only the two October rows are printed in the paper and 2021 Q4 "
               "is derived from its percentages; any other period is a press approximation "
               "from a different series (`docs/costs.md`).")
    return out

