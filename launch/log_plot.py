"""``signalfree plot LOG -o DIR``: the figures of a recorded run, as PNG and SVG.

Four figures, each written as ``DIR/<name>.png`` and ``DIR/<name>.svg`` (``--format`` picks)::

    fig2_distance_time   travelled distance s against time t of every CAV (the paper's Fig. 2):
                         colour = direction of travel, line style = vehicle type, the merging
                         zone [L, L+S] as a band, each line labelled with its vid
    speed                speed profiles v(s) and v(t)
    soc                  state of charge against s, sHEVs and BEVs
    energy_cost          per vehicle: fuel [g], electric energy [kJ] and trip cost [p] at the
                         ``--price`` period (the run's assessment, launch/analysis/assessment.py)

Use::

    signalfree plot run.mcap -o figs/                     # every figure, PNG and SVG
    signalfree plot run.mcap -o figs/ --format svg --price 2021-10
    paths = plot_run(read_run("run.mcap"), "figs", formats=("png",))   # from Python

Only the plan messages on each CAV's own ``cav/<vid>/plan`` key are read (relayed copies are
skipped). A truncated log is plotted from its complete part; the figures and stderr say so,
and a CAV without an exit message is drawn up to its last recorded step, marked ``x``.

Exit codes (``launch/cli.py``): 0 written; 2 unusable input (not an MCAP file, no plan
messages, unknown price period or format); 3 anything else.

Nothing heavy is imported at module level: matplotlib (Agg, through ``matplotlib.figure``,
never pyplot, so no global state and no display) is imported when a figure is drawn.
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from signalfree.common.errors import ConfigError, LogError
from signalfree.common.keys import parse_key
from signalfree.common.messages import PlanMessage
from signalfree.common.params import Params
from signalfree.launch.analysis.assessment import Assessment, assess
from signalfree.launch.analysis.prices import OCT_2022, PricePoint, price
from signalfree.launch.analysis.trips import Trip

FORMATS = ("png", "svg")
FIGURES = ("fig2_distance_time", "speed", "soc", "energy_cost")
# Direction of travel → colour (matplotlib's tab10, shared with the Foxglove scene).
DIRECTION_COLOURS = {"N": "#1f77b4", "S": "#ff7f0e", "E": "#2ca02c", "W": "#d62728"}
DIRECTION_NAMES = {"N": "northbound", "S": "southbound", "E": "eastbound", "W": "westbound"}
VTYPE_STYLES = {"cv": "-", "shev": "--", "bev": "-."}
VTYPE_NAMES = {"cv": "CV", "shev": "sHEV", "bev": "BEV"}
VTYPE_COLOURS = {"cv": "#7f7f7f", "shev": "#9467bd", "bev": "#17becf"}


# -- reading a run -------------------------------------------------------------------------
@dataclass(frozen=True)
class RunData:
    """One run log as the plot and foxglove commands use it (read by :func:`read_run`)."""

    path: Path
    run_id: str | None
    plans: dict[str, list[PlanMessage]]  # per vid, own plan key only, sorted by k, one per k
    trips: dict[str, Trip]
    scenario: Any  # common.scenario.Scenario, or None when the log has no scenario record
    params: Params  # from the log's params record, else the defaults (params_from_log False)
    params_from_log: bool
    truncated: bool
    undecodable: int = 0  # plan payloads the reader skipped
    duplicates: int = 0  # repeated (vid, k) plans the reader skipped
    _assessed: dict = field(default_factory=dict, compare=False, repr=False)  # period -> one

    def assessment(self, point: PricePoint | None = None) -> Assessment:
        """The run's assessment (``launch/analysis/assessment.py``), costs at ``point``; made
        once per price period (the note, the figures and the summary all ask for it)."""
        point = point or price(OCT_2022)
        cached = self._assessed.get(point.period)
        if cached is None or cached.price != point:
            cached = assess(self.plans, self.params, scenario=self.scenario, price=point,
                            undecodable=self.undecodable, duplicate_plans=self.duplicates)
            self._assessed[point.period] = cached
        return cached

    @property
    def incomplete(self) -> list[str]:
        return sorted(v for v, t in self.trips.items() if not t.complete)

    def by_order(self) -> list[Trip]:
        """Trips in crossing order (ties by vid)."""
        return sorted(self.trips.values(), key=lambda t: (t.order, t.vid))

    def note(self) -> str:
        """One line on what is missing from the log ('' for a complete one)."""
        parts = []
        if self.truncated:
            parts.append("truncated log: only its complete part is shown")
        if self.incomplete:
            shown = self.incomplete[:6] + (["..."] if len(self.incomplete) > 6 else [])
            parts.append(f"{len(self.incomplete)} of {len(self.trips)} CAVs have no exit "
                         f"message ({', '.join(shown)})")
        if not self.params_from_log:
            parts.append("no params record: default parameters assumed")
        verdict = self.assessment().verdict
        if not verdict.ok:
            parts.append(f"the run is UNSAFE: {len(verdict.violations)} violation(s) "
                         "(signalfree audit lists them)")
        return "; ".join(parts)


def read_run(path: str | os.PathLike[str]) -> RunData:
    """Read the plans, scenario and parameters of a log (complete or truncated).

    Through ``launch/logs.open_log``: raises ConfigError (no such file), NotALogError (not
    MCAP) or SchemaVersionError; and LogError here if the log holds no plan message.
    """
    from signalfree.launch.logs import open_log

    with open_log(path) as run:
        if not run.plans:
            raise LogError(f"{run.path} holds no plan messages "
                           "(no sf/<run>/cav/<vid>/plan topic)")
        run_ids = {parse_key(topic).run_id for topic in run.plan_topics.values()}
        return RunData(path=run.path, run_id=min(run_ids) if len(run_ids) == 1 else None,
                       plans={v: list(p) for v, p in sorted(run.plans.items())},
                       trips=dict(run.trips), scenario=run.scenario,
                       params=run.params or Params(), params_from_log=run.params is not None,
                       truncated=run.truncated, undecodable=run.undecodable,
                       duplicates=run.duplicates,
                       # the reader's own assessment (its trips are the ones above): not again
                       _assessed={OCT_2022: run.assessment()})


def positions_m(trip: Trip, params: Params) -> Any:
    """Travelled distance s = k·Δs of every recorded step [m]."""
    return trip.k * params.road.ds_m


def trip_costs_pence(run: RunData, point: PricePoint) -> dict[str, dict[str, float]]:
    """Per vid: ``pence`` (fuel + electricity) and ``pence_soc_corrected`` at ``point``, the
    assessment's costs (NaN for a trip that cannot be priced)."""
    costs = run.assessment(point).costs
    nan = float("nan")
    return {vid: {"pence": costs[vid].pence_total if vid in costs else nan,
                  "pence_soc_corrected":
                      costs[vid].pence_total_soc_corrected if vid in costs else nan}
            for vid in run.trips}


# -- figures -------------------------------------------------------------------------------
def _figure(width_in: float, height_in: float, ncols: int = 1, nrows: int = 1):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, list(axes.flat)


def _title(fig, text: str, run: RunData) -> None:
    note = run.note()
    if note:
        text += "\n" + textwrap.fill(f"({note})", 95)
    fig.suptitle(text, fontsize=11 if not note else 10)


def _direction_type_legends(ax, trips: Iterable[Trip], below: float = 1.0) -> None:
    """Colour = direction (upper left, under ``below`` in axes units), style = type."""
    from matplotlib.lines import Line2D

    trips = list(trips)
    dirs = [d for d in DIRECTION_COLOURS if any(t.direction == d for t in trips)]
    types = [v for v in VTYPE_STYLES if any(t.vtype == v for t in trips)]
    first = ax.legend(handles=[Line2D([], [], color=DIRECTION_COLOURS[d], lw=2,
                                      label=f"{d} ({DIRECTION_NAMES[d]})") for d in dirs],
                      loc="upper left", bbox_to_anchor=(0.0, below), fontsize=8,
                      title="direction", title_fontsize=8)
    ax.add_artist(first)
    handles = [Line2D([], [], color="k", ls=VTYPE_STYLES[v], label=VTYPE_NAMES[v])
               for v in types]
    if any(not t.complete for t in trips):
        handles.append(_incomplete_handle())
    ax.legend(handles=handles, loc="lower right", fontsize=8, title="type", title_fontsize=8)


def _incomplete_handle():
    from matplotlib.lines import Line2D

    return Line2D([], [], color="k", ls="none", marker="x", mew=2, label="last step, no exit")


def _outside_legend(fig, trips: Iterable[Trip]) -> None:
    """One legend under the axes: colour = direction, line style = type."""
    from matplotlib.lines import Line2D

    trips = list(trips)
    handles = [Line2D([], [], color=DIRECTION_COLOURS[d], lw=2,
                      label=f"{d} ({DIRECTION_NAMES[d]})")
               for d in DIRECTION_COLOURS if any(t.direction == d for t in trips)]
    handles += [Line2D([], [], color="k", ls=VTYPE_STYLES[v], label=VTYPE_NAMES[v])
                for v in VTYPE_STYLES if any(t.vtype == v for t in trips)]
    if any(not t.complete for t in trips):
        handles.append(_incomplete_handle())
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8,
               frameon=False)


def _mark_end(ax, x: float, y: float, trip: Trip) -> None:
    if not trip.complete:
        ax.plot([x], [y], marker="x", color=DIRECTION_COLOURS[trip.direction], ms=7, mew=2)


def _label_shifts(xs: Sequence[float], min_gap: float, step_pt: float = 7.0) -> list[float]:
    """Horizontal label offsets [pt] so that labels of nearly equal x do not overprint."""
    shifts = [0.0] * len(xs)
    last, level = None, 0
    for i in sorted(range(len(xs)), key=lambda j: xs[j]):
        level = level + 1 if last is not None and xs[i] - last < min_gap else 0
        shifts[i] = level * step_pt
        last = xs[i]
    return shifts


def figure_distance_time(run: RunData):
    """The paper's Fig. 2: travelled distance against time of every CAV."""
    road = run.params.road
    L, S = road.control_zone_m, road.merging_zone_m
    fig, (ax,) = _figure(9.0, 5.5)
    ax.axhspan(L, L + S, color="0.6", alpha=0.35, lw=0, zorder=0)
    # Before the first CAV reaches it, the band's left end is empty: the label goes there.
    ax.text(0.01, L + S / 2, f"merging zone [L, L+S] = [{L:g}, {L + S:g}] m",
            transform=ax.get_yaxis_transform(), ha="left", va="center", fontsize=8,
            color="0.25")
    trips = run.by_order()
    span = max(float(t.t_s[-1]) for t in trips) - min(float(t.t_s[0]) for t in trips)
    starts = _label_shifts([float(t.t_s[0]) for t in trips], 0.015 * span)
    ends = _label_shifts([float(t.t_s[-1]) for t in trips], 0.015 * span)
    for trip, shift0, shift1 in zip(trips, starts, ends):
        s = positions_m(trip, run.params)
        colour = DIRECTION_COLOURS[trip.direction]
        ax.plot(trip.t_s, s, color=colour, ls=VTYPE_STYLES[trip.vtype], lw=1.4)
        ax.annotate(trip.vid, (trip.t_s[0], s[0]), xytext=(2 + shift0, 4),
                    textcoords="offset points", fontsize=7, color=colour, rotation=60,
                    ha="left", va="bottom")
        if trip.complete:
            ax.annotate(trip.vid, (trip.t_s[-1], s[-1]), xytext=(shift1, 3),
                        textcoords="offset points", fontsize=7, color=colour, rotation=60,
                        ha="left", va="bottom")
        _mark_end(ax, trip.t_s[-1], s[-1], trip)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("travelled distance s [m]")
    ax.set_ylim(0, (L + S) * 1.1)
    ax.grid(True, alpha=0.3)
    _direction_type_legends(ax, run.trips.values(), below=L / ((L + S) * 1.1))
    _title(fig, f"Travelled distance of {len(run.trips)} CAVs (Fig. 2)", run)
    return fig


def figure_speed(run: RunData):
    """Speed against travelled distance and against time."""
    road = run.params.road
    L, S = road.control_zone_m, road.merging_zone_m
    fig, (ax_s, ax_t) = _figure(12.0, 4.8, ncols=2)
    ax_s.axvspan(L, L + S, color="0.6", alpha=0.35, lw=0, zorder=0)
    for trip in run.by_order():
        s = positions_m(trip, run.params)
        style = {"color": DIRECTION_COLOURS[trip.direction], "ls": VTYPE_STYLES[trip.vtype],
                 "lw": 1.2}
        ax_s.plot(s, trip.v_mps, **style)
        ax_t.plot(trip.t_s, trip.v_mps, **style)
        ax_t.annotate(trip.vid, (trip.t_s[0], trip.v_mps[0]), xytext=(-2, 3),
                      textcoords="offset points", fontsize=7, ha="right",
                      color=style["color"])
        _mark_end(ax_s, s[-1], trip.v_mps[-1], trip)
        _mark_end(ax_t, trip.t_s[-1], trip.v_mps[-1], trip)
    for ax in (ax_s, ax_t):
        ax.axhline(road.v_exit_mps, color="k", lw=0.8, ls=":")
        ax.set_ylabel("speed v [m/s]")
        ax.set_ylim(0, road.v_max_mps * 1.05)
        ax.grid(True, alpha=0.3)
    ax_s.set_xlabel("travelled distance s [m]  (band: merging zone)")
    ax_t.set_xlabel("time t [s]")
    ax_s.set_title("v(s)", fontsize=10)
    ax_t.set_title("v(t)", fontsize=10)
    _outside_legend(fig, run.trips.values())
    _title(fig, "Speed profiles", run)
    return fig


def figure_soc(run: RunData):
    """Battery state of charge against travelled distance: sHEVs and BEVs."""
    road = run.params.road
    L, S = road.control_zone_m, road.merging_zone_m
    fig, axes = _figure(12.0, 4.5, ncols=2)
    for ax, vtype in zip(axes, ("shev", "bev")):
        ax.axvspan(L, L + S, color="0.6", alpha=0.35, lw=0, zorder=0)
        mine = [t for t in run.by_order() if t.vtype == vtype and t.soc is not None]
        for trip in mine:
            s = positions_m(trip, run.params)
            colour = DIRECTION_COLOURS[trip.direction]
            ax.plot(s, trip.soc * 100.0, color=colour, lw=1.2, label=trip.vid)
            ax.annotate(trip.vid, (s[-1], trip.soc[-1] * 100.0), xytext=(3, 0),
                        textcoords="offset points", fontsize=7, va="center", color=colour)
            _mark_end(ax, s[-1], trip.soc[-1] * 100.0, trip)
        if not mine:
            ax.text(0.5, 0.5, f"no {VTYPE_NAMES[vtype]} in this run", transform=ax.transAxes,
                    ha="center", va="center", color="0.4")
        ax.set_title(f"{VTYPE_NAMES[vtype]} (colour = direction)", fontsize=10)
        ax.set_xlabel("travelled distance s [m]  (band: merging zone)")
        ax.set_ylabel("state of charge [%]")
        ax.set_xlim(0, (L + S) * 1.06)
        ax.grid(True, alpha=0.3)
    _title(fig, "Battery state of charge", run)
    return fig


def figure_energy_cost(run: RunData, point: PricePoint):
    """Per-vehicle fuel, electric energy and trip cost, as bars in crossing order."""
    from matplotlib.patches import Patch

    trips = run.by_order()
    costs = trip_costs_pence(run, point)
    labels = [t.vid for t in trips]
    x = list(range(len(trips)))
    colours = [VTYPE_COLOURS[t.vtype] for t in trips]
    hatches = ["" if t.complete else "//" for t in trips]
    fig, axes = _figure(max(7.0, 0.35 * len(trips) + 1.5), 9.0, nrows=3)
    series = [
        ("fuel [g]", [t.fuel_g for t in trips]),
        ("electric energy at the battery [kJ]", [t.elec_J / 1e3 for t in trips]),
        (f"trip cost [p], {point.label} prices", [costs[t.vid]["pence"] for t in trips]),
    ]
    for ax, (ylabel, values) in zip(axes, series):
        bars = ax.bar(x, values, color=colours, edgecolor="k", linewidth=0.5)
        for bar, hatch in zip(bars, hatches):
            bar.set_hatch(hatch)
        ax.set_xticks(x, labels, rotation=0 if len(trips) <= 24 else 90, fontsize=7)
        ax.set_ylabel(ylabel)
        ax.axhline(0, color="k", lw=0.6)
        ax.grid(True, axis="y", alpha=0.3)
    cost_ax = axes[2]
    shev = [(i, t) for i, t in enumerate(trips) if t.vtype == "shev"]
    if shev:
        cost_ax.plot([i for i, _ in shev], [costs[t.vid]["pence_soc_corrected"] for _, t in shev],
                     ls="none", marker="_", ms=12, mew=2, color="k",
                     label="sHEV, SOC-corrected")
    handles = [Patch(color=VTYPE_COLOURS[v], label=VTYPE_NAMES[v])
               for v in VTYPE_COLOURS if any(t.vtype == v for t in trips)]
    if any(not t.complete for t in trips):
        handles.append(Patch(facecolor="white", edgecolor="k", hatch="//", label="incomplete"))
    axes[0].legend(handles=handles, fontsize=8)
    if shev:
        cost_ax.legend(fontsize=8)
    _title(fig, f"Energy and cost per CAV (crossing order; prices {point.period}, "
                f"{point.kind})", run)
    return fig


def plot_run(run: RunData, out_dir: str | os.PathLike[str], *,
             formats: Sequence[str] = FORMATS, point: PricePoint | None = None,
             dpi: int = 150) -> list[Path]:
    """Draw every figure of :data:`FIGURES` into ``out_dir``; the paths written, in order."""
    point = point or price(OCT_2022)
    for fmt in formats:
        if fmt not in FORMATS:
            raise ConfigError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the output directory {out}: {exc}") from exc
    builders = {
        "fig2_distance_time": lambda: figure_distance_time(run),
        "speed": lambda: figure_speed(run),
        "soc": lambda: figure_soc(run),
        "energy_cost": lambda: figure_energy_cost(run, point),
    }
    import matplotlib

    written: list[Path] = []
    # SVG text stays text (searchable, editable); no date in the metadata, so the same log
    # gives the same files.
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "signalfree"}):
        for name in FIGURES:
            fig = builders[name]()
            for fmt in formats:
                path = out / f"{name}.{fmt}"
                meta: Mapping[str, Any] = {"Date": None} if fmt == "svg" else {"Software": None}
                fig.savefig(path, format=fmt, dpi=dpi, metadata=dict(meta))
                written.append(path)
    return written


# -- command -------------------------------------------------------------------------------
def _formats(text: str) -> tuple[str, ...]:
    items = tuple(dict.fromkeys(f.strip().lower() for f in text.split(",") if f.strip()))
    bad = [f for f in items if f not in FORMATS]
    if not items or bad:
        raise ConfigError(f"--format: expected a comma-separated subset of "
                          f"{','.join(FORMATS)}, got {text!r}")
    return items


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP run log (a truncated one too)")
    parser.add_argument("-o", "--out", metavar="DIR", required=True,
                        help="directory for the figures (created if missing)")
    parser.add_argument("--format", default=",".join(FORMATS), metavar="LIST",
                        help="comma-separated file formats (default: png,svg)")
    parser.add_argument("--price", default=OCT_2022, metavar="PERIOD",
                        help=f"price period of the trip costs (default: {OCT_2022}; "
                             "see launch/analysis/data/prices.csv)")
    parser.add_argument("--dpi", type=int, default=150, help="PNG resolution (default: 150)")


def command(args: argparse.Namespace) -> int:
    formats = _formats(args.format)
    point = price(args.price)
    if args.dpi < 10:
        raise ConfigError(f"--dpi must be at least 10, got {args.dpi}")
    run = read_run(args.log)
    note = run.note()
    if note:
        print(f"signalfree plot: {note}", file=sys.stderr)
    for path in plot_run(run, args.out, formats=formats, point=point, dpi=args.dpi):
        print(path)
    return 0
