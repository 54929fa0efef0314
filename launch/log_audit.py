"""``signalfree audit LOG [--json] [--strict]``: is the recorded run safe? From the log alone.

The verdict is the log's assessment (``launch/analysis/assessment.py``: the applied
trajectories, each CAV's own plan messages, through ``analysis/safety.py``, which knows
nothing of the controller), the same one ``signalfree run`` reports. Road parameters, t_δ,
SOC bounds and tolerances come from the log's ``params`` metadata; without it the defaults
are used and a warning line says so.

Violations (the run is unsafe): ``rear_end`` (same-lane time gap below t_δ), ``lateral``
(perpendicular CAVs in the merging zone at once), ``order`` (merging-zone entry out of
crossing order), ``non_finite``, ``duplicate_order`` (two CAVs with one crossing order) and
``unchecked`` (a trip whose record cannot be checked).

Warnings (safe, but something the model promises does not hold): those of ``safety.check``
(``speed_gap``, ``opposite_order``, ``speed_bounds``, ``exit_speed``, ``soc_bounds``,
``time_step``, ``missing_steps``, ``incomplete``) and, from the plans themselves,
``relax_gap`` (a plan with ζ·v − 1 above ``tolerances.relax_gap``: the relaxation is not
tight), ``slack`` (a plan violating a time lower bound by more than ``solver.slack_tol_s``),
``fallback`` (a step with status ``fallback_tail`` or ``fallback_brake``), ``no_plans`` (a
CAV of the scenario with no plan in the log), ``not_in_scenario``, ``undecodable`` and
``duplicate_plans`` (plan payloads that were skipped), ``cost`` (a trip that cannot be
priced). The assessment's module docstring lists them all.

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
import sys
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP log of a run")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 on any warning too, not only on a violation")


def audit(run) -> dict[str, Any]:
    """The audit of an open :class:`~signalfree.launch.logs.RunLog`, as a JSON-able dict:
    its assessment's verdict (the one ``run``'s summary reports) and notes on the log."""
    road = run.road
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
    verdict = run.assessment().verdict.to_dict()
    counts = {k: n for k, n in verdict["counts"].items() if n}
    return {
        "log": str(run.path), "truncated": run.truncated,
        "params_from": "log" if run.params is not None else "defaults",
        "t_delta_s": road.t_delta_s, "n_vehicles": verdict["n_vehicles"],
        "ok": verdict["ok"], "counts": counts, "notes": notes,
        "violations": verdict["violations"], "warnings": verdict["warnings"],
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
