"""``signalfree study``: the paper's parameter studies (Tang et al. 2023, §4, Figs. 3–4).

Three subcommands, all over the same cached runs (``docs/study.md``):

- ``tradeoff`` (Fig. 3): for each single-type fleet (all CV, all sHEV, all BEV) sweep the time
  weight W1 (``weights.time_per_s``) over a per-fleet grid, the other weights at their
  defaults; 10 seeds of 20 CAVs at 700 veh/h per lane each (a seed gives the same traffic for
  every fleet). Mean cost per CAV against mean travel time, one panel per price period
  (Oct 2021, Oct 2022), the sHEV with its plain and its SOC-corrected cost.
- ``prices`` (Fig. 4): per fleet, the W1 that gives a 12 s mean travel time (interpolated on
  that fleet's trade-off, then run), priced in every period of the price series.
- ``report -o DIR``: both, and ``DIR/report.md`` with the paper's claims beside ours.

Every finished run is a JSON file in the cache directory (default ``.signalfree-cache/study``)
named by a hash of (fleet, seed, n, rate, the full Params dict, the software version), so an
interrupted study resumes and a re-run is instant. Runs go to a ``spawn`` pool of ``--jobs``
workers (default min(2, cores)), one BLAS thread each.

Use::

    signalfree study report -o study-report              # the full study (~35 min on 2 cores)
    signalfree study tradeoff --quick -o /tmp/q --jobs 1 # the whole path in seconds
    signalfree study prices --prices my_prices.csv

Exit codes: 0 ok; 1 a run had a safety violation (the outputs are still written); 2 unusable
input (a bad price CSV, an unknown period, bad arguments); 3 anything else (a run that failed).

This module imports only light things at its top; the solver, the runs and matplotlib are
imported where they are used (``tests/test_cli.py`` checks it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import statistics
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from signalfree.launch.analysis.cost import (CostModel, fleet_mean_cost, mean_cost_gap,
                                    shev_bev_ratio_factor, shev_energy_per_soc_j, trip_cost)
from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.params import Params
from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, Q4_2021, PricePoint, load_prices, price
from signalfree.common.version import __version__

log = logging.getLogger("signalfree.study")

FLEETS = ("cv", "shev", "bev")
FLEET_LABELS = {"cv": "CV", "shev": "sHEV", "bev": "BEV"}
COLOURS = {"cv": "tab:red", "shev": "tab:green", "bev": "tab:blue"}

# W1 grids [per s]. Chosen from single-seed checks (20 CAVs, seed 2; docs/study.md): the CV
# reaches 14.4 s at W1 = 2 (16.3 s at 1, 18.4 s and an unsafe run at 0.5), the BEV 14.7 s at
# 0.3; all three reach 11.7 s (the traction limit in traffic) at 32. The sHEV barely slows down
# at any W1 (11.9 s at 0.3) because its battery energy is nearly free in its objective.
GRIDS: dict[str, tuple[float, ...]] = {
    "cv": (2.0, 3.0, 4.0, 6.0, 8.0, 16.0, 32.0),
    "shev": (0.3, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
    "bev": (0.3, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
}
QUICK_GRIDS: dict[str, tuple[float, ...]] = {"cv": (2.0, 32.0), "shev": (0.5, 32.0),
                                             "bev": (0.5, 32.0)}
SEEDS = tuple(range(1, 11))
QUICK_SEEDS = (1,)
N_CAVS = 20
QUICK_N_CAVS = 4
RATE_VEH_H_LANE = 700.0
TARGET_TIME_S = 12.0  # Fig. 4: "an average time cost of approximately 12 s"
CLAIM_TIME_S = 11.5  # Fig. 3 text: "with the average travel time at 11.5 s"
PANELS = (OCT_2021, OCT_2022)
GAP_TOLERANCE = 0.10  # a measured gap "agrees" within 10 percentage points of the paper's
CACHE_SCHEMA = 2  # 2: travel_time_s is arrival to exit (entry delay included)
DEFAULT_CACHE = Path(".signalfree-cache") / "study"
DEFAULT_OUT = Path("study-out")
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "RAYON_NUM_THREADS")
MAX_TASKS_PER_CHILD = 8  # a fresh worker now and then: cvxpy caches grow with every problem

VEHICLE_FIELDS = ("vid", "vtype", "travel_time_s", "fuel_g", "elec_J", "soc_start", "soc_end",
                  "delay_s")
STATS_FIELDS = ("safety_ok", "violations", "violation_counts", "warnings", "max_relax_gap",
                "status_counts", "steps", "cpu_s", "wall_s")


# --- runs and the cache ---------------------------------------------------------------------

@dataclass(frozen=True)
class RunTask:
    """One run of the study: a single-type fleet, a seed and the full parameters."""

    fleet: str
    seed: int
    n: int
    rate: float
    params: Mapping[str, Any]  # Params.to_dict()

    def identity(self) -> dict[str, Any]:
        return {"fleet": self.fleet, "seed": self.seed, "n": self.n, "rate": float(self.rate),
                "params": self.params, "software_version": __version__}

    @property
    def key(self) -> str:
        """sha256 of the canonical JSON of :meth:`identity`: the run's cache key."""
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"),
                          allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def w1(self) -> float:
        return float(self.params["weights"]["time_per_s"])

    def filename(self) -> str:
        return f"{self.fleet}-seed{self.seed}-n{self.n}-{self.key[:24]}.json"

    def describe(self) -> str:
        return f"{self.fleet} seed {self.seed} W1={self.w1:g} n={self.n}"


def make_task(fleet: str, seed: int, n: int, rate: float, base: Params, w1: float) -> RunTask:
    params = base.replace(weights={"time_per_s": float(w1)})
    return RunTask(fleet, int(seed), int(n), float(rate), params.to_dict())


def compute_run(task: RunTask) -> dict[str, Any]:
    """Run ``task`` in this process and return its cache entry (heavy imports here)."""
    from signalfree.common.scenario import generate
    from signalfree.launch.analysis.assessment import assess, status_counts
    from signalfree.launch.inprocess import run_inprocess

    params = Params.from_dict(task.params)
    scenario = generate(task.n, task.rate, task.seed, task.fleet, params.road, params.body)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result = run_inprocess(scenario, params, run_id=f"study-{task.key[:12]}")
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    a = assess(result.plans, params, scenario=scenario, price=price(OCT_2022))
    unfinished = [v.vid for v in scenario.vehicles if v.vid not in a.travel]
    if unfinished:
        raise SignalfreeError(f"{task.describe()}: no complete trip from "
                              f"{', '.join(unfinished)}")
    vehicles = []
    for v in scenario.vehicles:
        t, tt = a.trips[v.vid], a.travel[v.vid]
        vehicles.append({
            "vid": v.vid, "vtype": t.vtype, "direction": t.direction, "order": t.order,
            "travel_time_s": tt.total_s, "control_zone_s": tt.control_zone_s,
            "fuel_g": float(t.fuel_g), "elec_J": float(t.elec_J),
            "soc_start": None if t.soc is None else float(t.soc[0]),
            "soc_end": None if t.soc is None else float(t.soc[-1]),
            "delay_s": tt.entry_delay_s, "complete": bool(t.complete)})
    violations = a.verdict.violations
    statuses = status_counts(a.trips)
    stats = {
        "safety_ok": a.ok, "violations": len(violations),
        "violation_counts": {k: n for k, n in a.verdict.counts().items()
                             if n and any(f.kind == k for f in violations)},
        "violation_messages": [f.message for f in violations[:10]],
        "warnings": len(a.verdict.warnings),
        "max_relax_gap": max(t.max_relax_gap for t in a.trips.values()),
        "max_slack_s": max(t.max_slack_s for t in a.trips.values()),
        "status_counts": statuses, "incomplete": list(a.incomplete),
        "steps": int(sum(statuses.values())), "cpu_s": cpu_s, "wall_s": wall_s,
        "solve_ms_p50": statistics.median(ms for t in a.trips.values() for ms in t.solve_ms),
    }
    return {"cache_schema": CACHE_SCHEMA, "key": task.key, "task": task.identity(),
            "vehicles": vehicles, "stats": stats}


def _valid_entry(entry: Any, task: RunTask) -> str | None:
    """Why ``entry`` is not a usable cache entry of ``task`` (None: it is)."""
    if not isinstance(entry, dict):
        return "not a JSON object"
    if entry.get("cache_schema") != CACHE_SCHEMA:
        return f"cache schema {entry.get('cache_schema')!r}, expected {CACHE_SCHEMA}"
    if entry.get("key") != task.key or entry.get("task") != json.loads(
            json.dumps(task.identity())):
        return "written for another run"
    vehicles, stats = entry.get("vehicles"), entry.get("stats")
    if not isinstance(vehicles, list) or len(vehicles) != task.n:
        return f"expected {task.n} vehicles"
    for v in vehicles:
        if not isinstance(v, dict) or any(k not in v for k in VEHICLE_FIELDS):
            return "a vehicle record lacks a field"
        if v["vtype"] != task.fleet:
            return "a vehicle of another type"
        for k in ("travel_time_s", "fuel_g", "elec_J", "delay_s"):
            if isinstance(v[k], bool) or not isinstance(v[k], (int, float)) \
                    or not math.isfinite(v[k]):
                return f"{v.get('vid')}: {k} is not a finite number"
        if task.fleet != "cv" and not all(isinstance(v[k], (int, float))
                                          for k in ("soc_start", "soc_end")):
            return f"{v.get('vid')}: no SOC"
    if not isinstance(stats, dict) or any(k not in stats for k in STATS_FIELDS):
        return "run statistics lack a field"
    return None


def _worker_init() -> None:
    # The parent sets these before it starts the pool (see _single_threaded), so they are in
    # place before numpy is first imported here; this is belt and braces for a worker that the
    # pool replaces later.
    for name in THREAD_VARS:
        os.environ[name] = "1"


def _worker(task: RunTask) -> tuple[RunTask, dict[str, Any] | None, str | None]:
    try:
        return task, compute_run(task), None
    except Exception as exc:  # noqa: BLE001 - reported by the parent, the study goes on
        return task, None, f"{type(exc).__name__}: {exc}"


@contextmanager
def _single_threaded() -> Iterator[None]:
    """One BLAS/OpenMP thread in every worker the pool starts (restored afterwards)."""
    saved = {name: os.environ.get(name) for name in THREAD_VARS}
    os.environ.update({name: "1" for name in THREAD_VARS})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@dataclass
class RunStore:
    """Runs tasks through the cache: read what is there, compute the rest, write each result."""

    cache_dir: Path
    jobs: int = 1
    progress: bool = True
    cached: int = 0
    computed: int = 0
    corrupt: int = 0
    failed: list[str] = field(default_factory=list)
    entries: dict[str, dict[str, Any]] = field(default_factory=dict)  # key -> entry

    def path(self, task: RunTask) -> Path:
        return self.cache_dir / task.filename()

    def _read(self, task: RunTask) -> dict[str, Any] | None:
        path = self.path(task)
        if not path.exists():
            return None
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            reason = f"unreadable ({exc})"
        else:
            reason = _valid_entry(entry, task)
            if reason is None:
                return entry
        self.corrupt += 1
        log.warning("cache file %s is unusable (%s); recomputing %s", path, reason,
                    task.describe())
        return None

    def _write(self, task: RunTask, entry: dict[str, Any]) -> None:
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        path = self.path(task)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(entry, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, path)  # atomic: an interrupted write never leaves half a file

    def run(self, tasks: Iterable[RunTask], desc: str = "study") -> list[dict[str, Any]]:
        """The entries of ``tasks`` (in order), computing those not in the cache."""
        tasks = list(tasks)
        pending: list[RunTask] = []
        for task in tasks:
            if task.key in self.entries:
                continue
            entry = self._read(task)
            if entry is None:
                if all(t.key != task.key for t in pending):
                    pending.append(task)
            else:
                self.entries[task.key] = entry
                self.cached += 1
        if pending:
            self._compute(pending, desc)
        return [self.entries[t.key] for t in tasks if t.key in self.entries]

    def _compute(self, pending: list[RunTask], desc: str) -> None:
        from tqdm import tqdm

        bar = tqdm(total=len(pending), desc=desc, unit="run", file=sys.stderr,
                   disable=not self.progress, dynamic_ncols=True)
        try:
            if self.jobs <= 1:
                for task in pending:
                    bar.set_postfix_str(task.describe(), refresh=False)
                    self._done(*_worker(task))
                    bar.update(1)
            else:
                import multiprocessing as mp

                ctx = mp.get_context("spawn")
                with _single_threaded(), ctx.Pool(min(self.jobs, len(pending)),
                                                  initializer=_worker_init,
                                                  maxtasksperchild=MAX_TASKS_PER_CHILD) as pool:
                    for result in pool.imap_unordered(_worker, pending):
                        self._done(*result)
                        bar.update(1)
        finally:
            bar.close()

    def _done(self, task: RunTask, entry: dict[str, Any] | None, error: str | None) -> None:
        if entry is None:
            self.failed.append(f"{task.describe()}: {error}")
            log.error("run failed: %s: %s", task.describe(), error)
            return
        self._write(task, entry)
        self.entries[task.key] = entry
        self.computed += 1

    def summary_line(self) -> str:
        n = self.cached + self.computed + len(self.failed)
        extra = f", {self.corrupt} unusable cache file(s) recomputed" if self.corrupt else ""
        extra += f", {len(self.failed)} failed" if self.failed else ""
        return (f"study: {n} runs: {self.cached} from cache, {self.computed} computed{extra} "
                f"(cache {self.cache_dir})")

    def check_failures(self) -> None:
        if self.failed:
            raise SignalfreeError(f"{len(self.failed)} run(s) failed (re-run to retry them): "
                                  + "; ".join(self.failed[:5]))


# --- aggregation (plain Python: no numpy needed) --------------------------------------------

@dataclass(frozen=True)
class Setup:
    """What a study is run with."""

    base: Params
    seeds: tuple[int, ...]
    n: int
    rate: float
    grids: Mapping[str, tuple[float, ...]]
    prices: tuple[PricePoint, ...]
    panels: tuple[str, ...]
    prices_path: str  # "packaged" or the CSV given
    quick: bool

    @property
    def cost_model(self) -> CostModel:
        return CostModel(shev_marginal_fuel_g_per_kj=self.base.shev.fuel_g_per_kj)

    def tasks(self, fleet: str, w1: float) -> list[RunTask]:
        return [make_task(fleet, s, self.n, self.rate, self.base, w1) for s in self.seeds]

    def period(self, name: str) -> PricePoint:
        return price(name, self.prices)

    def has_period(self, name: str) -> bool:
        return any(p.period == name for p in self.prices)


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
    statuses: dict[str, int] = {}
    for e in entries:
        for k, n in e["stats"]["violation_counts"].items():
            kinds[k] = kinds.get(k, 0) + n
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
        "max_relax_gap": max((e["stats"]["max_relax_gap"] for e in entries), default=0.0),
        "status_counts": dict(sorted(statuses.items())),
        "incomplete": sum(len(e["stats"].get("incomplete", [])) for e in entries),
        "cav_steps": steps, "cpu_s": cpu,
        "cpu_ms_per_cav_step": 1e3 * cpu / steps if steps else math.nan,
    }


def point_summary(fleet: str, w1: float, entries: Sequence[Mapping[str, Any]], setup: Setup,
                  periods: Iterable[PricePoint]) -> dict[str, Any]:
    """One (fleet, W1) point: mean travel time and mean cost per CAV in each period."""
    vehicles = vehicle_rows(entries)
    times = [v["travel_time_s"] for v in vehicles]
    seed_means = [_mean([v["travel_time_s"] for v in e["vehicles"]]) for e in entries]
    cost: dict[str, Any] = {}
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
    stats = run_stats(entries)
    return {"fleet": fleet, "w1": w1, "seeds": [e["task"]["seed"] for e in entries],
            "n_cavs": len(vehicles), "mean_travel_time_s": _mean(times),
            "seed_mean_travel_time_s": seed_means,
            "mean_delay_s": _mean([v["delay_s"] for v in vehicles]),
            "cost": cost, "skipped_periods": skipped,
            "violations": stats["violations"], "max_relax_gap": stats["max_relax_gap"]}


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


def find_w1(curve: Sequence[Mapping[str, Any]], target_s: float) -> dict[str, Any]:
    """The W1 whose mean travel time is ``target_s``, interpolated in log W1 on ``curve``.

    Scans consecutive grid points (by W1) for the first pair that brackets the target. If none
    does, the grid point nearest to it, and the note says so.
    """
    pts = sorted((p["w1"], p["mean_travel_time_s"]) for p in curve)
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


# --- the three studies ----------------------------------------------------------------------

def tradeoff(setup: Setup, store: RunStore) -> dict[str, Any]:
    tasks = [t for f in FLEETS for w in setup.grids[f] for t in setup.tasks(f, w)]
    store.run(tasks, desc="tradeoff")
    store.check_failures()
    periods = [setup.period(p) for p in setup.panels]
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
        search[f]["mean_travel_time_s"] = points[f]["mean_travel_time_s"]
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


# --- the paper's claims ---------------------------------------------------------------------

def _pct(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.0f} %"


def _curve(trade: Mapping[str, Any], fleet: str, period: str, kind: str
           ) -> list[tuple[float, float]]:
    return [(p["mean_travel_time_s"], p["cost"][period][kind]) for p in trade["curves"][fleet]
            if period in p["cost"]]


def _span(curve: Sequence[tuple[float, float]]) -> tuple[float, float]:
    xs = [x for x, _ in curve]
    return (min(xs), max(xs)) if xs else (math.nan, math.nan)


def gap_at_time(trade: Mapping[str, Any], period: str, t_s: float) -> dict[str, Any]:
    """sHEV–BEV cost gap at mean travel time ``t_s`` on the two trade-off curves.

    Where ``t_s`` lies outside the times both curves reach, the nearest time both reach (or,
    with no overlap, each curve's nearest point) is used, and ``t_used`` / ``note`` say so.
    """
    bev = _curve(trade, "bev", period, "plain")
    lo = max(_span(_curve(trade, "shev", period, "plain"))[0], _span(bev)[0])
    hi = min(_span(_curve(trade, "shev", period, "plain"))[1], _span(bev)[1])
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
        c, _, _ = interp(_curve(trade, "shev", period, kind), t_used)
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
        others = {k: _curve(trade, f, period, kind) for k, (f, kind) in
                  {"sHEV": ("shev", "plain"), "sHEV (SOC-corrected)": ("shev", "soc"),
                   "BEV": ("bev", "plain")}.items()}
        for t, c_cv in _curve(trade, "cv", period, "plain"):
            for name, curve in others.items():
                lo, hi = _span(curve)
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


def claims(setup: Setup, trade: Mapping[str, Any], prices: Mapping[str, Any],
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
                         f"{_pct(cv['min_margin'])}"),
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
                     "measured": f"gap {_pct(g22['plain'])} plain, {_pct(g22['soc'])} "
                                 f"SOC-corrected, {where}",
                     "verdict": _gap_verdict(g22, 0.0), "note": ""})
        rows.append({"claim": "… while the gap is 53 % with Oct 2021 prices",
                     "paper": "gap 53 %",
                     "measured": f"gap {_pct(g21['plain'])} plain, {_pct(g21['soc'])} "
                                 f"SOC-corrected, {where}",
                     "verdict": _gap_verdict(g21, 0.53),
                     "note": f"the same runs priced twice: (1+gap) scales by {f_oct:.3f} from "
                             "Oct 2021 to Oct 2022, so 0 % and 53 % cannot both hold (0 % in "
                             f"Oct 2022 implies {_pct(1 / f_oct - 1)} in Oct 2021)"})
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
                     "measured": f"gap {_pct(q4['plain'])} plain, {_pct(q4['soc'])} "
                                 f"SOC-corrected ({at})",
                     "verdict": _gap_verdict(q4, 0.83), "note": ""})
        rows.append({"claim": "… and falls to 30 % with Oct 2022 prices",
                     "paper": "gap 30 %",
                     "measured": f"gap {_pct(o22['plain'])} plain, {_pct(o22['soc'])} "
                                 f"SOC-corrected ({at})",
                     "verdict": _gap_verdict(o22, 0.30),
                     "note": f"(1+gap) scales by {f:.3f} from 2021 Q4 to Oct 2022, so 83 % and "
                             f"30 % cannot both hold (30 % implies {_pct(1.30 / f - 1)} in "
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


# --- figures --------------------------------------------------------------------------------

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
    plt = _pyplot()
    panels = trade["panels"]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 3.4 * len(panels)), sharex=True,
                             squeeze=False)
    for ax, period in zip(axes[:, 0], panels):
        for fleet in FLEETS:
            pts = sorted(_curve(trade, fleet, period, "plain"))
            if not pts:
                continue
            ax.plot([x for x, _ in pts], [y for _, y in pts], "o-", color=COLOURS[fleet],
                    label=f"all {FLEET_LABELS[fleet]}")
            if fleet == "shev":
                soc = sorted(_curve(trade, fleet, period, "soc"))
                ax.plot([x for x, _ in soc], [y for _, y in soc], "s--", color=COLOURS[fleet],
                        mfc="none", label="all sHEV, SOC-corrected")
        for t in (CLAIM_TIME_S, TARGET_TIME_S):
            ax.axvline(t, color="0.7", lw=0.8, ls=":")
        point = setup.period(period)
        ax.set_title(f"{point.label} prices: petrol {point.petrol_p_per_l:g} p/L, electricity "
                     f"{point.electricity_gbp_per_mwh:g} GBP/MWh ({point.kind})", fontsize=9)
        ax.set_ylabel("mean cost [p per CAV]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("mean travel time [s]")
    fig.suptitle(f"Cost against travel time, W1 sweep ({len(setup.seeds)} seed(s), "
                 f"{setup.n} CAVs, {setup.rate:g} veh/h per lane)", fontsize=10)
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
            bottom.bar(bx, c[kind], width, color=COLOURS[fleet],
                       label=None if labelled else label, **style)
            labelled = True
    lo, hi = bottom.get_ylim()
    bottom.set_ylim(lo, hi + 0.2 * (hi - lo))  # room for the legend above the bars
    bottom.legend(fontsize=8, ncol=len(bars), loc="upper center")
    search = prices["search"]
    bottom.set_title("Mean cost per CAV at ≈12 s mean travel time ("
                     + ", ".join(f"{FLEET_LABELS[f]} W1={search[f]['w1']:g}: "
                                 f"{search[f]['mean_travel_time_s']:.2f} s" for f in FLEETS)
                     + ")", fontsize=9)
    bottom.set_ylabel("mean cost [p per CAV]")
    bottom.axhline(0, color="0.3", lw=0.6)
    bottom.grid(alpha=0.3, axis="y")
    bottom.set_xticks(xs, [f"{s['label']}\n({s['kind']})" for s in series], fontsize=8)
    fig.tight_layout()
    paths = _save(fig, out, "prices")
    plt.close(fig)
    return paths


# --- text output ----------------------------------------------------------------------------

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
        g = f"  gap {_pct(gap['plain'])} / {_pct(gap['soc'])}" if gap else ""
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
                     f"{_pct(gap['plain']) if gap else '—'} | {_pct(gap['soc']) if gap else '—'} |")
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
            f"implies {_pct(1 / f1 - 1)} in Oct 2021, not 53 %; its 30 % (Oct 2022) implies "
            f"{_pct(1.30 / f2 - 1)} in 2021 Q4, not 83 %; and 0 % and 30 % at nearly the same "
            "operating point contradict each other. Our gaps obey these factors exactly, so at "
            "most the ratio between periods can agree.")
        g = prices["gaps"].get(OCT_2022)
        if g:
            for kind, name in (("plain", "plain"), ("soc", "SOC-corrected")):
                near = ("the 11.5 s claim (0 %)" if abs(g[kind]) < abs(g[kind] - 0.30)
                        else "the 12 s claim (30 %)")
                out.append(f"- At ≈12 s our Oct 2022 gap, {name}, is {_pct(g[kind])}: nearer "
                           f"{near} of the two Oct 2022 claims.")
    span = {f: _span([(p["mean_travel_time_s"], 0.0) for p in trade["curves"][f]])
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
            f"{_pct(g['plain'])} plain against {_pct(g['soc'])} SOC-corrected. "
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


# --- the command ----------------------------------------------------------------------------

def _parse_w1(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--w1 must be comma-separated numbers, got {text!r}") from None
    if not values or any(not (math.isfinite(v) and v > 0) for v in values):
        raise ConfigError(f"--w1 values must be positive finite numbers, got {text!r}")
    return tuple(sorted(set(values)))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=("tradeoff", "prices", "report"),
                        help="tradeoff: Fig. 3 (W1 sweep); prices: Fig. 4 (≈12 s, every "
                             "period); report: both and report.md with the paper's claims")
    parser.add_argument("--quick", action="store_true",
                        help=f"smoke test: seeds {QUICK_SEEDS}, {QUICK_N_CAVS} CAVs, W1 grids "
                             f"{QUICK_GRIDS}")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), metavar="N",
                        help="worker processes (default min(2, cores)); 1 runs in this process")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, metavar="DIR",
                        help=f"cache directory of finished runs (default {DEFAULT_CACHE})")
    parser.add_argument("-o", "--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                        help=f"output directory: figures, JSON, report (default {DEFAULT_OUT})")
    parser.add_argument("--prices", type=Path, default=None, metavar="CSV",
                        help="price series instead of the packaged one (launch/analysis/prices.py)")
    parser.add_argument("--panels", default=",".join(PANELS), metavar="P,P",
                        help=f"price periods of the trade-off panels (default {','.join(PANELS)})")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                        help=f"seeds (default {SEEDS[0]}..{SEEDS[-1]}; --quick: {QUICK_SEEDS})")
    parser.add_argument("--n-cavs", type=int, default=None, metavar="N",
                        help=f"CAVs per run (default {N_CAVS}; --quick: {QUICK_N_CAVS})")
    parser.add_argument("--rate", type=float, default=RATE_VEH_H_LANE, metavar="VEH_H",
                        help=f"arrival rate per lane [veh/h] (default {RATE_VEH_H_LANE:g})")
    parser.add_argument("--w1", default=None, metavar="W,W,...",
                        help="one W1 grid for every fleet instead of the documented grids")
    parser.add_argument("--params", type=Path, default=None, metavar="FILE.toml",
                        help="parameter overrides for every run (W1 is set by the sweep)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def build_setup(args: argparse.Namespace) -> Setup:
    from signalfree.launch.solo import load_params

    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    prices = tuple(load_prices(args.prices))
    if not prices:
        raise ConfigError(f"{args.prices}: the price series has no rows")
    panels = tuple(p.strip() for p in args.panels.split(",") if p.strip())
    if not panels:
        raise ConfigError("--panels needs at least one period")
    for p in panels:
        point = price(p, prices)  # ConfigError for an unknown period
        if point.petrol_p_per_l is None or point.electricity_gbp_per_mwh is None:
            raise ConfigError(f"--panels: period {p!r} lacks a petrol or an electricity price")
    seeds = tuple(args.seeds) if args.seeds else (QUICK_SEEDS if args.quick else SEEDS)
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds must be distinct non-negative integers, got {list(seeds)}")
    n = args.n_cavs if args.n_cavs is not None else (QUICK_N_CAVS if args.quick else N_CAVS)
    if n < 1:
        raise ConfigError(f"--n-cavs must be >= 1, got {n}")
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ConfigError(f"--rate must be a positive number, got {args.rate}")
    if args.w1:
        grid = _parse_w1(args.w1)
        grids = {f: grid for f in FLEETS}
    else:
        grids = dict(QUICK_GRIDS if args.quick else GRIDS)
    return Setup(base=load_params(args.params), seeds=seeds, n=n, rate=args.rate, grids=grids,
                 prices=prices, panels=panels,
                 prices_path=str(args.prices) if args.prices else "the packaged series",
                 quick=args.quick)


def _write_json(path: Path, data: Any) -> None:
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    path.write_text(json.dumps(clean(data), indent=1, allow_nan=False) + "\n", encoding="utf-8")


def command(args: argparse.Namespace) -> int:
    setup = build_setup(args)  # every input is checked before the first run
    store = RunStore(args.cache, jobs=args.jobs, progress=not args.no_progress)
    out: Path = args.out
    try:
        trade = tradeoff(setup, store)
        prices = prices_study(setup, store, trade) if args.what != "tradeoff" else None
    finally:
        print(store.summary_line(), file=sys.stderr)
    stats = run_stats(list(store.entries.values()))
    results: dict[str, Any] = {"setup": {
        "seeds": list(setup.seeds), "n": setup.n, "rate": setup.rate,
        "grids": {f: list(g) for f, g in setup.grids.items()}, "panels": list(setup.panels),
        "prices": setup.prices_path, "software_version": __version__, "quick": setup.quick},
        "tradeoff": trade, "stats": stats}
    out.mkdir(parents=True, exist_ok=True)
    if args.what in ("tradeoff", "report"):
        print(format_tradeoff(trade))
        plot_tradeoff(setup, trade, out)
    if prices is not None:
        results["prices"] = prices
        print(format_prices(prices))
        plot_prices(setup, prices, out)
    if args.what == "report" and prices is not None:
        rows = claims(setup, trade, prices, stats)
        results["claims"] = rows
        print(f"report: {write_report(setup, store, trade, prices, stats, rows, out)}")
    _write_json(out / f"{'study' if args.what == 'report' else args.what}.json", results)
    print(f"safety: {stats['violations']} violation(s) in {stats['runs']} runs; max relaxation "
          f"gap {stats['max_relax_gap']:.2e}")
    return 1 if stats["violations"] else 0
