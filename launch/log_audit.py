"""``signalfree audit LOG [--json] [--strict]``: is the recorded run safe? From the log alone.

The applied trajectories (each CAV's own plan messages: t and v at every grid position) go
through :func:`signalfree.common.safety.check`, which knows nothing of the controller; this
module imports nothing from ``signalfree.vehicle_agent`` either. Road parameters, t_δ and the
SOC bounds come from the log's ``params`` metadata; without it the defaults are used and a
warning line says so.

Violations (the run is unsafe): ``rear_end`` (same-lane time gap below t_δ), ``lateral``
(perpendicular CAVs in the merging zone at once), ``order`` (merging-zone entry out of
crossing order), ``non_finite``, and ``duplicate_order`` (two CAVs with one crossing order).

Warnings (safe, but something the model promises does not hold): those of ``safety.check``
(``speed_gap``, ``opposite_order``, ``speed_bounds``, ``exit_speed``, ``soc_bounds``,
``time_step``, ``missing_steps``, ``incomplete``) and, from the plans themselves,
``relax_gap`` (a plan with ζ·v̄ − 1 > 1e-3: the relaxation is not tight), ``slack`` (a plan
violating a time lower bound by more than 1e-4 s), ``fallback`` (a step with status
``fallback_tail`` or ``fallback_brake``), ``no_plans`` (a CAV of the scenario with no plan
in the log), ``undecodable`` (plan payloads that were skipped).

Each finding is printed with its vehicle (and the other of a pair), position [m] and margin
(how far inside the rule; negative = broken by that much, in the unit shown).

Exit codes: 0 no violation; 1 at least one violation (``--strict``: or a warning); 2 missing,
non-MCAP or newer-schema log, or one without a single plan message. A truncated log is
audited on its complete part and says so; its cut-off trajectories are ``incomplete``
warnings, not violations.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from signalfree.common.vocabulary import PlanStatus

RELAX_GAP_TOL = 1e-3  # [1] ζ·v̄ − 1 above this: the relaxation is not tight
SLACK_TOL_S = 1e-4  # [s] a time lower bound violated by more than this
FALLBACK_STATUSES = (PlanStatus.FALLBACK_TAIL, PlanStatus.FALLBACK_BRAKE)
UNITS = {"rear_end": "s", "speed_gap": "s", "lateral": "s", "order": "s", "non_finite": "samples",
         "opposite_order": "s", "speed_bounds": "m/s", "exit_speed": "m/s", "soc_bounds": "",
         "time_step": "(relative)", "missing_steps": "steps", "incomplete": "m",
         "relax_gap": "", "slack": "s", "fallback": "steps", "duplicate_order": "",
         "no_plans": "", "undecodable": "messages"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP log of a run")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 on any warning too, not only on a violation")


def _plan_findings(run, ds_m: float) -> list:
    """relax_gap, slack and fallback warnings: one per vehicle and kind, at its worst plan."""
    from signalfree.common.safety import Finding

    out = []
    for vid, plans in run.plans.items():
        steps = [m for m in plans if m.status != PlanStatus.EXIT]
        for kind, value, tol, text, unit in (
                ("relax_gap", lambda m: m.relax_gap, RELAX_GAP_TOL, "relaxation not tight: "
                 "ζ·v̄ − 1", ""),
                ("slack", lambda m: m.slack_s, SLACK_TOL_S, "time lower bound violated by", " s")):
            bad = [m for m in steps if value(m) > tol]
            if not bad:
                continue
            worst = max(bad, key=value)
            more = f", {len(bad)} plans in all" if len(bad) > 1 else ""
            out.append(Finding(kind, vid, None, worst.k, worst.k * ds_m, tol - value(worst),
                               f"{vid}: {text} {value(worst):.3g}{unit} > {tol:g}{unit} in the "
                               f"plan at k={worst.k} (s={worst.k * ds_m:g} m){more}"))
        falls = [m for m in steps if m.status in FALLBACK_STATUSES]
        if falls:
            kinds = sorted({m.status for m in falls})
            out.append(Finding("fallback", vid, None, falls[0].k, falls[0].k * ds_m,
                               -float(len(falls)),
                               f"{vid}: {len(falls)} fallback step(s) ({', '.join(kinds)}), "
                               f"first at k={falls[0].k} (s={falls[0].k * ds_m:g} m)"))
    return out


def audit(run) -> dict[str, Any]:
    """The audit of an open :class:`~signalfree.launch.logs.RunLog`, as a JSON-able dict."""
    from signalfree.common.params import Params
    from signalfree.common.safety import Finding, Trajectory, Verdict, check

    params = run.params or Params()
    road = params.road
    notes = []
    if run.params is None:
        notes.append(f"{run.path} has no usable 'params' metadata ({run.metadata_note}); "
                     f"audited with the default parameters (t_delta {road.t_delta_s:g} s, "
                     f"L {road.control_zone_m:g} m, S {road.merging_zone_m:g} m, "
                     f"ds {road.ds_m:g} m)")
    if run.truncated:
        st = run.reader.read_stats()
        notes.append(f"{run.path} is truncated: audited its complete part ({st['bytes_read']} "
                     f"of {st['bytes_total']} bytes); cut-off trips are 'incomplete' warnings")
    trips = list(run.trips.values())
    extra_v: list[Finding] = []
    extra_w: list[Finding] = []
    # safety.check needs distinct orders; a repeated one is a violation of its own, and the
    # CAVs sharing it are ranked by entry time so that the rest can still be checked.
    by_order: dict[int, list[str]] = {}
    for t in trips:
        by_order.setdefault(t.order, []).append(t.vid)
    for order, vids in sorted(by_order.items()):
        if len(vids) > 1:
            extra_v.append(Finding("duplicate_order", vids[1], vids[0], None, None, math.nan,
                                   f"{', '.join(vids)} all have crossing order {order}"))
    ranked = sorted(trips, key=lambda t: (t.order, float(t.t_s[0]), t.vid))
    trajs = []
    for rank, t in enumerate(ranked, start=1):
        order = t.order if len(by_order) == len(trips) else rank
        trajs.append(Trajectory(t.vid, order, t.direction, t.vtype, t.k, t.t_s, t.v_mps, t.soc))
    soc_bounds = {"shev": (params.shev.soc_min, params.shev.soc_max),
                  "bev": (params.bev.soc_min, params.bev.soc_max)}
    verdict = check(trajs, road, soc_bounds=soc_bounds) if trajs else Verdict()
    extra_w += _plan_findings(run, road.ds_m)
    if run.scenario is not None:
        for v in run.scenario.vehicles:
            if v.vid not in run.plans:
                extra_w.append(Finding("no_plans", v.vid, None, None, None, math.nan,
                                       f"{v.vid} is in the scenario but has no plan in the log"))
    if run.undecodable:
        extra_w.append(Finding("undecodable", "-", None, None, None, -float(run.undecodable),
                               f"{run.undecodable} plan message(s) did not decode and were "
                               "skipped"))
    violations = extra_v + list(verdict.violations)
    warnings = list(verdict.warnings) + extra_w

    def item(f: Finding) -> dict[str, Any]:
        d = f.to_dict()
        d["unit"] = UNITS.get(f.kind, "")
        return d

    counts: dict[str, int] = {}
    for f in violations + warnings:
        counts[f.kind] = counts.get(f.kind, 0) + 1
    return {
        "log": str(run.path), "truncated": run.truncated,
        "params_from": "log" if run.params is not None else "defaults",
        "t_delta_s": road.t_delta_s, "n_vehicles": len(trips),
        "ok": not violations, "counts": counts, "notes": notes,
        "violations": [item(f) for f in violations],
        "warnings": [item(f) for f in warnings],
    }


def _line(label: str, f: dict[str, Any]) -> str:
    who = f["vid"] if not f["other_vid"] else f"{f['vid']} (vs {f['other_vid']})"
    pos = "-" if f["position_m"] is None else f"{f['position_m']:g} m"
    margin = "-" if f["margin"] is None else f"{f['margin']:.4g} {f['unit']}".rstrip()
    return (f"{label:<9} {f['kind']:<15} {who:<16} at {pos:>8}  margin {margin:<14}  "
            f"{f['message']}")


def format_audit(r: dict[str, Any]) -> str:
    lines = [f"audit of {r['log']}: {r['n_vehicles']} vehicles, t_delta {r['t_delta_s']:g} s "
             f"(parameters: {r['params_from']})" + (", TRUNCATED" if r["truncated"] else "")]
    lines += [_line("VIOLATION", f) for f in r["violations"]]
    lines += [_line("warning", f) for f in r["warnings"]]
    head = "SAFE" if r["ok"] else "UNSAFE"
    nonzero = ", ".join(f"{k} {n}" for k, n in r["counts"].items())
    lines.append(f"{head}: {len(r['violations'])} violation(s), {len(r['warnings'])} "
                 f"warning(s)" + (f" ({nonzero})" if nonzero else ""))
    return "\n".join(lines)


def command(args: argparse.Namespace) -> int:
    from signalfree.common.errors import LogError
    from signalfree.launch.logs import open_log

    with open_log(args.log) as run:
        if not run.plans:
            why = " (it is truncated, and no plan survived)" if run.truncated else ""
            raise LogError(f"{run.path} holds no plan message to audit{why}")
        result = audit(run)
    for note in result["notes"]:
        print(f"warning: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        print(format_audit(result))
    if result["violations"] or (args.strict and result["warnings"]):
        return 1
    return 0
