"""``signalfree info LOG [--json]``: what a run log holds, in the manner of ``ros2 bag info``.

Prints the file, its size, whether it is truncated (and what survived), the time span of its
messages, the message count, every topic with its count and rate, every vehicle (type,
direction, crossing order, admission time, travel time, complete or not), the scenario the
run was made with and the software that wrote it. ``--json`` prints one JSON object instead
(keys as in :func:`info`).

Times: in a ``sim``-mode log (the default) log times are sim time, so the duration and the
rates are per sim second. In a ``wall``-mode log they are receipt wall times (Unix epoch);
``time_base`` says which.

Exit codes: 0 (a truncated log too: it is described, and says so), 2 for a missing file, a
file that is not MCAP, or a log of a newer message schema.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

NS = 1e-9


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP log of a run")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _mode(md: dict[str, dict[str, str]]) -> str:
    mode = md.get("recording", {}).get("mode")
    if mode is None:
        raw = md.get("params", {}).get("mode")
        try:
            mode = json.loads(raw) if raw is not None else None
        except ValueError:
            mode = None
    return mode if mode in ("sim", "wall") else "sim"


def info(run) -> dict[str, Any]:
    """The facts about an open :class:`~signalfree.launch.logs.RunLog`, JSON-able."""
    reader = run.reader
    md = reader.metadata()
    mode = _mode(md)
    stats = reader.read_stats()
    start = None if run.start_ns is None else run.start_ns * NS
    end = None if run.end_ns is None else run.end_ns * NS
    duration = 0.0 if start is None else end - start
    topics = reader.topics()
    scen = None
    if run.params is not None or run.scenario is not None:
        road = run.road
        sc = run.scenario
        scen = {"L_m": road.control_zone_m, "S_m": road.merging_zone_m, "ds_m": road.ds_m,
                "Np": road.horizon_steps, "t_delta_s": road.t_delta_s,
                "seed": None if sc is None else sc.seed,
                "rate_veh_h_lane": None if sc is None else sc.rate_veh_h_lane,
                "fleet": None if sc is None else sc.fleet,
                "n_vehicles": None if sc is None else len(sc.vehicles),
                "from_log": run.params is not None}
    specs = {} if run.scenario is None else {v.vid: v for v in run.scenario.vehicles}
    assessment = run.assessment()
    vehicles = []
    for vid, trip in run.trips.items():
        if trip.k[0] == 0:
            admit, source = float(trip.t_s[0]), "plan"
        elif vid in specs:
            admit, source = specs[vid].admit_s, "scenario"
        else:
            admit, source = None, None
        vehicles.append({"vid": vid, "vtype": trip.vtype, "direction": trip.direction,
                         "order": trip.order, "admit_s": admit, "admit_from": source,
                         "travel_time_s": (assessment.travel[vid].total_s
                                           if vid in assessment.travel else None),
                         "complete": trip.complete, "plans": len(run.plans[vid]),
                         "last_k": int(trip.k[-1])})
    for vid, spec in specs.items():  # in the scenario, but not one plan in the log
        if vid not in run.trips:
            vehicles.append({"vid": vid, "vtype": spec.vtype, "direction": spec.direction,
                             "order": None, "admit_s": spec.admit_s,
                             "admit_from": "scenario", "travel_time_s": None,
                             "complete": False, "plans": 0, "last_k": None})
    software = run.software()
    return {
        "file": str(run.path),
        "size_bytes": stats["bytes_total"],
        "truncated": run.truncated,
        "read": stats,
        "time_base": "sim" if mode == "sim" else "wall",
        "duration_s": duration,
        "start_s": start,
        "end_s": end,
        "messages": sum(topics.values()),
        "topics": [{"topic": t, "count": n, "rate_hz": n / duration if duration > 0 else None}
                   for t, n in sorted(topics.items())],
        "vehicles": vehicles,
        "undecodable_plans": run.undecodable,
        "duplicate_plans": run.duplicates,
        "scenario": scen,
        "metadata_note": run.metadata_note,
        "software": {"version": software["version"],
                     "schema_version": software["schema_version"]},
        "recovered": md.get("recovered"),
        "verdict": {"ok": assessment.ok, "violations": len(assessment.verdict.violations),
                    "warnings": len(assessment.verdict.warnings)},
        "metadata_records": sorted(md),
        "parts": [{"index": p.index, "file": str(p.path), "truncated": p.truncated,
                   "messages": p.messages} for p in run.parts],
        "missing_parts": run.missing_parts,
        "skipped": run.skipped,
    }


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"  # pragma: no cover


def _stamp(seconds: float | None, base: str) -> str:
    if seconds is None:
        return "-"
    if base == "wall":
        from datetime import datetime, timezone
        return datetime.fromtimestamp(seconds, tz=timezone.utc).isoformat(timespec="milliseconds")
    return f"{seconds:.3f} s"


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def format_info(d: dict[str, Any]) -> str:
    base = d["time_base"]
    r = d["read"]
    if d["truncated"]:
        trunc = (f"yes: its complete part is shown ({r['chunks']} complete chunk(s), "
                 f"{r['bytes_read']} of {r['bytes_total']} bytes"
                 + (f", {r['corrupt_chunks']} corrupt chunk(s) skipped" if r["corrupt_chunks"]
                    else "")
                 + (f", {r['orphans']} message(s) without a channel dropped" if r["orphans"]
                    else "") + "); `signalfree recover` rewrites it as a valid file")
    else:
        trunc = "no"
    lines = [
        f"File:          {d['file']}",
        f"Size:          {_size(d['size_bytes'])} ({d['size_bytes']} bytes)",
        f"Truncated:     {trunc}",
        f"Duration:      {d['duration_s']:.3f} s ({base} time)",
        f"Start:         {_stamp(d['start_s'], base)}",
        f"End:           {_stamp(d['end_s'], base)}",
        f"Messages:      {d['messages']}",
    ]
    if len(d["parts"]) > 1 or d["missing_parts"]:
        files = ", ".join(Path(p["file"]).name + (" (truncated)" if p["truncated"] else "")
                          for p in d["parts"])
        missing = (f"; MISSING part(s) {', '.join(map(str, d['missing_parts']))}"
                   if d["missing_parts"] else "")
        lines.append(f"Parts:         {len(d['parts'])} ({files}){missing}")
    lines += [
        f"Verdict:       {'SAFE' if d['verdict']['ok'] else 'UNSAFE'} "
        f"({d['verdict']['violations']} violation(s), {d['verdict']['warnings']} warning(s);"
        " `signalfree audit` lists them)",
    ]
    sw = d["software"]
    lines.append(f"Software:      signalfree {sw['version'] or '?'} "
                 f"(message schema {sw['schema_version'] if sw['schema_version'] else '?'})")
    if d["recovered"]:
        rec = d["recovered"]
        was = "truncated" if rec.get("truncated") == "true" else "not truncated"
        lines.append(f"Recovered:     from {rec.get('source')} ({was}; {rec.get('messages')} "
                     f"messages, {rec.get('bytes_read')} of {rec.get('bytes_total')} bytes)")
    sc = d["scenario"]
    if sc is None:
        lines.append(f"Scenario:      unknown ({d['metadata_note']})")
    else:
        rate = sc["rate_veh_h_lane"]
        lines.append(
            f"Scenario:      L {sc['L_m']:g} m, S {sc['S_m']:g} m, ds {sc['ds_m']:g} m, "
            f"Np {sc['Np']}, t_delta {sc['t_delta_s']:g} s, seed {sc['seed']}, "
            f"rate {'-' if rate is None else format(rate, 'g')} veh/h/lane, "
            f"fleet {sc['fleet'] or '-'}, {sc['n_vehicles'] or '-'} vehicles")
        if d["metadata_note"]:
            lines.append(f"               ({d['metadata_note']})")
    if d["undecodable_plans"] or d["duplicate_plans"]:
        lines.append(f"Plans skipped: {d['undecodable_plans']} undecodable, "
                     f"{d['duplicate_plans']} duplicate")
    if d["skipped"]:
        lines.append("Payloads skipped: " + ", ".join(f"{n} {why}"
                                                      for why, n in d["skipped"].items())
                     + " (plan and event topics)")
    unit = "sim s" if base == "sim" else "s"
    lines.append(f"Topics:        {len(d['topics'])}")
    width = max((len(t["topic"]) for t in d["topics"]), default=5)
    for t in d["topics"]:
        lines.append(f"  {t['topic']:<{width}}  {t['count']:6d} msgs  "
                     f"{_fmt(t['rate_hz'], '.2f'):>8} msg/{unit}")
    lines.append(f"Vehicles:      {len(d['vehicles'])}")
    if d["vehicles"]:
        lines.append("  vid      type  dir  order  admit_s   travel_s  complete  plans")
        for v in d["vehicles"]:
            star = "*" if v["admit_from"] == "scenario" else " "
            lines.append(
                f"  {v['vid']:<8} {v['vtype']:<5} {v['direction']:<4} "
                f"{_fmt(v['order'], 'd'):>5}  {_fmt(v['admit_s'], '.3f'):>7}{star}  "
                f"{_fmt(v['travel_time_s'], '.3f'):>8}  {'yes' if v['complete'] else 'no':<8}  "
                f"{v['plans']:5d}")
        if any(v["admit_from"] == "scenario" for v in d["vehicles"]):
            lines.append("  * scheduled admission (scenario): no plan at k=0 in the log")
    return "\n".join(lines)


def command(args: argparse.Namespace) -> int:
    from signalfree.launch.logs import open_log

    with open_log(args.log) as run:
        data = info(run)
    if args.json:
        print(json.dumps(data, allow_nan=False))
    else:
        print(format_info(data))
    if data["truncated"]:
        print(f"warning: {args.log} is truncated; described its complete part "
              f"({data['read']['bytes_read']} of {data['read']['bytes_total']} bytes)",
              file=sys.stderr)
    return 0
