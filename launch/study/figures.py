"""The figures: :func:`plot_tradeoff` (Fig. 3 analogue) and :func:`plot_prices` (Fig. 4).

Each writes ``<stem>.png`` and ``<stem>.svg`` into ``out`` and returns their paths. matplotlib
is imported when a figure is drawn (Agg backend, reproducible SVG ids, no dates in the files).

Use::

    plot_tradeoff(setup, trade, Path("study-out"))    # tradeoff.png, tradeoff.svg
    plot_prices(setup, prices, Path("study-out"))     # prices.png, prices.svg
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from signalfree.launch.study.aggregate import OUR_TIME, PAPER_TIME, TIME_LABELS, trade_curve
from signalfree.launch.study.design import CLAIM_TIME_S, FLEET_LABELS, FLEETS, TARGET_TIME_S, Setup

COLOURS = {"cv": "tab:red", "shev": "tab:green", "bev": "tab:blue"}


def _save(fig: Any, out: Path, stem: str) -> list[Path]:
    paths = [out / f"{stem}.png", out / f"{stem}.svg"]
    fig.savefig(paths[0], dpi=150, metadata={"Software": None})
    fig.savefig(paths[1], metadata={"Date": None})
    return paths


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.hashsalt"] = "signalfree"  # reproducible SVG ids
    import matplotlib.pyplot as plt

    return plt


def plot_tradeoff(setup: Setup, trade: Mapping[str, Any], out: Path) -> list[Path]:
    """One row per panel period; left against the paper's control-zone time, right against our
    travel time (entry delays included), on the same cost axis."""
    plt = _pyplot()
    panels = trade["panels"]
    fig, axes = plt.subplots(len(panels), 2, figsize=(12, 3.6 * len(panels)), sharey="row",
                             squeeze=False)
    for row, period in enumerate(panels):
        point = setup.period(period)
        for col, time in enumerate((PAPER_TIME, OUR_TIME)):
            ax = axes[row, col]
            for fleet in FLEETS:
                pts = sorted(trade_curve(trade, fleet, period, "plain", time))
                if not pts:
                    continue
                ax.plot([x for x, _ in pts], [y for _, y in pts], "o-", color=COLOURS[fleet],
                        label=f"all {FLEET_LABELS[fleet]}")
                if fleet == "shev":
                    soc = sorted(trade_curve(trade, fleet, period, "soc", time))
                    ax.plot([x for x, _ in soc], [y for _, y in soc], "s--",
                            color=COLOURS[fleet], mfc="none", label="all sHEV, SOC-corrected")
            for t in (CLAIM_TIME_S, TARGET_TIME_S):
                ax.axvline(t, color="0.7", lw=0.8, ls=":")
            ax.set_title(f"{point.label} ({point.kind}): petrol {point.petrol_p_per_l:g} p/L, "
                         f"electricity {point.electricity_gbp_per_mwh:g} GBP/MWh", fontsize=9)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel("mean cost [p per CAV]")
                ax.legend(fontsize=8)
            ax.set_xlabel(f"mean {TIME_LABELS[time]} [s]", fontsize=8)
    fig.suptitle(f"Cost against time, W1 sweep ({len(setup.seeds)} seed(s), {setup.n} CAVs, "
                 f"{setup.rate:g} veh/h per lane)", fontsize=10)
    fig.tight_layout()
    paths = _save(fig, out, "tradeoff")
    plt.close(fig)
    return paths


KIND_MARKERS = {"paper": ("o", "full"), "derived": ("s", "full"), "approximation": ("^", "none")}


def plot_prices(setup: Setup, prices: Mapping[str, Any], out: Path) -> list[Path]:
    plt = _pyplot()
    series = prices["series"]
    xs = list(range(len(series)))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True,
                                      gridspec_kw={"height_ratios": [1, 1.4]})
    right = top.twinx()
    for ax, key, colour, label in ((top, "petrol_p_per_l", "tab:orange", "petrol [p/L]"),
                                   (right, "electricity_gbp_per_mwh", "tab:purple",
                                    "electricity [GBP/MWh]")):
        pts = [(x, s[key], s["kind"]) for x, s in zip(xs, series) if s[key] is not None]
        for (x0, y0, _), (x1, y1, _) in zip(pts, pts[1:]):
            if x1 == x0 + 1:  # no line across a period without a price
                ax.plot([x0, x1], [y0, y1], "-", color=colour, alpha=0.5)
        for x, y, kind in pts:
            marker, fill = KIND_MARKERS.get(kind, ("x", "full"))
            ax.plot([x], [y], marker=marker, fillstyle=fill, color=colour, ms=8, ls="none")
        ax.set_ylabel(label, color=colour)
    for kind, (marker, fill) in KIND_MARKERS.items():
        top.plot([], [], marker=marker, fillstyle=fill, color="0.3", ls="none", label=kind)
    top.legend(fontsize=8, loc="upper left", title="kind", title_fontsize=8)
    top.set_title("Price series (markers: where each number comes from)", fontsize=9)
    top.grid(alpha=0.3)

    bars = [("cv", "plain", "CV", {}), ("shev", "plain", "sHEV", {}),
            ("shev", "soc", "sHEV, SOC-corrected", {"hatch": "//", "alpha": 0.6}),
            ("bev", "plain", "BEV", {})]
    width = 0.8 / len(bars)
    for i, (fleet, kind, label, style) in enumerate(bars):
        pt = prices["points"][fleet]
        labelled = False
        for x, s in zip(xs, series):
            c = pt["cost"].get(s["period"])
            bx = x - 0.4 + width * (i + 0.5)
            if c is None:
                bottom.text(bx, 0, "n/a", rotation=90, ha="center", va="bottom", fontsize=7,
                            color=COLOURS[fleet])
                continue
            approx = s["kind"] == "approximation"
            bar_style = dict(style, alpha=style.get("alpha", 1.0) * (0.35 if approx else 1.0))
            bottom.bar(bx, c[kind], width, color=COLOURS[fleet], edgecolor=COLOURS[fleet],
                       label=None if labelled else label, **bar_style)
            if approx:  # an approximated price: the bar is pale and marked
                bottom.text(bx, c[kind], "≈", ha="center", va="bottom", fontsize=8)
            labelled = True
    lo, hi = bottom.get_ylim()
    bottom.set_ylim(lo, hi + 0.2 * (hi - lo))  # room for the legend above the bars
    bottom.legend(fontsize=8, ncol=len(bars), loc="upper center")
    search = prices["search"]
    bottom.set_title("Mean cost per CAV at ≈12 s mean control-zone time (control zone / with "
                     "entry delay: "
                     + ", ".join(f"{FLEET_LABELS[f]} W1={search[f]['w1']:g}: "
                                 f"{search[f][PAPER_TIME]:.2f} / {search[f][OUR_TIME]:.2f} s"
                                 for f in FLEETS)
                     + "; pale, ≈: approximated price)", fontsize=8)
    bottom.set_ylabel("mean cost [p per CAV]")
    bottom.axhline(0, color="0.3", lw=0.6)
    bottom.grid(alpha=0.3, axis="y")
    bottom.set_xticks(xs, [f"{s['label']}\n({s['kind']})" for s in series], fontsize=8)
    fig.tight_layout()
    paths = _save(fig, out, "prices")
    plt.close(fig)
    return paths


