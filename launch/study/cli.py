"""``signalfree study`` on the command line: the arguments, the checks, and the command.

:func:`add_arguments` and :func:`command` are the two functions ``launch/cli.py`` plugs in
(the package re-exports them); :func:`build_setup` turns the arguments into a checked
:class:`~.design.Setup` before the first run (``ConfigError``, exit 2, otherwise).
:func:`command` runs the studies asked for, prints their tables, draws the figures and writes
``<what>.json`` (``study.json`` for ``report``) and, for ``report``, ``report.md``.

Use::

    signalfree study report --quick -o /tmp/q --jobs 1
    cli.main(["study", "tradeoff", "--quick", "-o", "/tmp/q"])   # in-process
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from signalfree.common.errors import ConfigError
from signalfree.common.version import __version__
from signalfree.launch.analysis.prices import load_prices, price
from signalfree.launch.jsonsafe import json_safe
from signalfree.launch.study.aggregate import run_stats
from signalfree.launch.study.cache import RunStore
from signalfree.launch.study.claims import claim_rows
from signalfree.launch.study.design import (
    FLEETS,
    GRIDS,
    N_CAVS,
    PANELS,
    QUICK_GRIDS,
    QUICK_N_CAVS,
    QUICK_SEEDS,
    RATE_VEH_H_LANE,
    SEEDS,
    Setup,
)
from signalfree.launch.study.figures import plot_prices, plot_tradeoff
from signalfree.launch.study.report import format_prices, format_tradeoff, write_report
from signalfree.launch.study.sensitivity import sensitivity
from signalfree.launch.study.studies import prices_study, tradeoff

DEFAULT_CACHE = Path(".signalfree-cache") / "study"
DEFAULT_OUT = Path("study-out")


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
    from signalfree.launch.configuration import add_arguments as add_configuration

    add_configuration(parser, traffic=False, scenario_help=(
        "a scenario file whose [params] every run takes (its traffic is not used: the study "
        "samples its own, by fleet, seed, --n-cavs and --rate)"))
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def build_setup(args: argparse.Namespace) -> Setup:
    from signalfree.launch.configuration import from_args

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
    base = from_args(args, traffic=False).params  # launch/configuration.py: the one loader
    return Setup(base=base, seeds=seeds, n=n, rate=args.rate, grids=grids,
                 prices=prices, panels=panels,
                 prices_path=str(args.prices) if args.prices else "the packaged series",
                 quick=args.quick)


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(json_safe(data), indent=1, allow_nan=False) + "\n", encoding="utf-8")


def command(args: argparse.Namespace) -> int:
    setup = build_setup(args)  # every input is checked before the first run
    store = RunStore(args.cache, jobs=args.jobs, progress=not args.no_progress)
    out: Path = args.out
    started = time.perf_counter()
    try:
        trade = tradeoff(setup, store)
        prices = prices_study(setup, store, trade) if args.what != "tradeoff" else None
        sens = sensitivity(setup, store) if args.what == "report" else None
    finally:
        print(store.summary_line(), file=sys.stderr)
    stats = run_stats(list(store.entries.values()))
    results: dict[str, Any] = {"setup": {
        "seeds": list(setup.seeds), "n": setup.n, "rate": setup.rate,
        "grids": {f: list(g) for f, g in setup.grids.items()}, "panels": list(setup.panels),
        "prices": setup.prices_path, "software_version": __version__, "quick": setup.quick,
        # what rederive.setup_of rebuilds the Setup from (the claims table is re-derived)
        "params": setup.base.to_dict(),
        "price_series": [dataclasses.asdict(p) for p in setup.prices]},
        "tradeoff": trade, "stats": stats}
    out.mkdir(parents=True, exist_ok=True)
    if args.what in ("tradeoff", "report"):
        print(format_tradeoff(trade))
        plot_tradeoff(setup, trade, out)
    if prices is not None:
        results["prices"] = prices
        print(format_prices(prices))
        plot_prices(setup, prices, out)
    if args.what == "report" and prices is not None and sens is not None:
        rows = claim_rows(setup, trade, prices, stats)
        results["claims"] = rows
        results["sensitivity"] = sens
        elapsed = {"wall_s": time.perf_counter() - started, "cpu_count": os.cpu_count(),
                   "jobs": args.jobs, "platform": platform.platform(),
                   "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}
        results["elapsed"] = elapsed
        path = write_report(setup, store, trade, prices, stats, rows, out, sens, elapsed)
        print(f"report: {path}")
    _write_json(out / f"{'study' if args.what == 'report' else args.what}.json", results)
    print(f"safety: {stats['violations']} violation(s) in {stats['runs']} runs; max relaxation "
          f"gap {stats['max_relax_gap']:.2e}")
    return 1 if stats["violations"] else 0
