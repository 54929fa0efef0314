"""The summary ``signalfree run`` prints: the run's assessment plus what the run itself counted.

The verdict, travel times and costs are the assessment's (``assessment.py``), the same that
``audit`` and the other log commands report; the summary adds solve statistics, plan
statuses, relaxation tightness, the dropped-message counts from the run's events, and the
traffic served (:func:`traffic_served`: the rate of arrivals served and the live CAVs, in sim
time, so a deterministic run reports the same numbers every time).

Use::

    from signalfree.launch import open_log
    with open_log("run.mcap") as log:
        s = summarise(log.assessment(price("2022-10")), dropped=log.dropped_counts(),
                      log_truncated=log.truncated)
    print(format_summary(s))        # or json.dumps(s): every value is JSON-able
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np
from signalfree.launch.analysis.assessment import Assessment, status_counts


def _percentile(values: Iterable[float], q: float) -> float:
    arr = np.asarray(list(values), dtype=float)
    return float(np.percentile(arr, q)) if arr.size else 0.0


def traffic_served(travel: Iterable[Any]) -> dict[str, Any]:
    """The rate of arrivals served and the CAVs live at once, from completed trips.

    A CAV is live from its arrival at s = 0 (a CAV held at the entry counts) to its exit past
    L+S, in sim time. Over the span from the first arrival to the last exit:
    ``served_rate_veh_h`` = trips completed per hour (``_lane``: per lane, of four),
    ``live_peak`` = most CAVs live at once, ``live_mean`` = their time-average.
    """
    spans = sorted((t.arrival_s, t.exit_s) for t in travel)
    out: dict[str, Any] = {"served": len(spans), "span_s": 0.0, "served_rate_veh_h": None,
                           "served_rate_veh_h_lane": None, "live_peak": 0, "live_mean": None}
    if not spans:
        return out
    start, end = spans[0][0], max(e for _, e in spans)
    span = end - start
    edges = sorted([(a, 1) for a, _ in spans] + [(e, -1) for _, e in spans],
                   key=lambda x: (x[0], x[1]))  # an exit before an arrival at the same t
    live = peak = 0
    for _, step in edges:
        live += step
        peak = max(peak, live)
    out.update(span_s=span, live_peak=peak)
    if span > 0:
        rate = 3600.0 * len(spans) / span
        out.update(served_rate_veh_h=rate, served_rate_veh_h_lane=rate / 4.0,
                   live_mean=sum(e - a for a, e in spans) / span)
    return out


def summarise(a: Assessment, *, dropped: Mapping[str, int] | None = None,
              log_truncated: bool = False, log_lacks: Mapping[str, int] | None = None,
              log_parts: int = 1) -> dict[str, Any]:
    """The run summary as a JSON-able dict (``signalfree run --json`` prints it).
    ``log_lacks``: ``RunLog.lacks()`` ({topic: messages the log lacks}; {}: complete)."""
    trips = a.trips
    solve = [ms for t in trips.values() for ms in t.solve_ms]
    admit = {} if a.scenario is None else {v.vid: v.admit_s for v in a.scenario.vehicles}
    delayed = []
    for t in a.travel.values():
        if t.entry_delay_s > 1e-9:
            row = {"vid": t.vid, "arrival_s": t.arrival_s, "entry_s": t.entry_s,
                   "entry_delay_s": t.entry_delay_s}
            if t.vid in admit:  # its parts: the schedule's, and the entry rule's at run time
                row["schedule_delay_s"] = admit[t.vid] - t.arrival_s
                row["entry_hold_s"] = t.entry_s - admit[t.vid]
            delayed.append(row)
    delayed.sort(key=lambda d: (d["arrival_s"], d["vid"]))
    whole = a.to_dict()
    return {
        "vehicles": len(trips),
        "completed": len(a.travel),
        "incomplete": list(a.incomplete),
        "missing": list(a.missing),
        "mean_travel_time_s": whole["mean_travel_time_s"],
        "mean_entry_delay_s": whole["mean_entry_delay_s"],
        "mean_control_zone_s": whole["mean_control_zone_s"],
        "price_period": None if a.price is None else a.price.period,
        "by_type": whole["by_type"],
        "solve_ms_p50": _percentile(solve, 50),
        "solve_ms_p99": _percentile(solve, 99),
        "status_counts": status_counts(trips),
        "max_relax_gap": max((t.max_relax_gap for t in trips.values()), default=0.0),
        "max_slack_s": max((t.max_slack_s for t in trips.values()), default=0.0),
        "max_step_time_error_s": max((t.max_step_time_error_s for t in trips.values()),
                                     default=0.0),
        "delayed_entries": delayed,
        "dropped_messages": dict(sorted((dropped or {}).items())),
        "processes": len({p for t in trips.values() for p in t.pids}),
        "traffic": traffic_served(a.travel.values()),
        "log_truncated": log_truncated,
        "log_lacks": dict(log_lacks or {}),
        "log_parts": log_parts,
        "safety": whole["verdict"],
    }


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_summary(s: Mapping[str, Any]) -> str:
    """The human-readable form of :func:`summarise`."""
    head = f"vehicles: {s['vehicles']}, completed {s['completed']}"
    if s["incomplete"]:
        head += f"  (incomplete: {', '.join(s['incomplete'])})"
    if s.get("missing"):
        head += f"  (no plan: {', '.join(s['missing'])})"
    lines = [head,
             f"mean travel time: {_num(s['mean_travel_time_s'], '.2f')} s = entry delay "
             f"{_num(s['mean_entry_delay_s'], '.2f')} s + control zone "
             f"{_num(s['mean_control_zone_s'], '.2f')} s (arrival to exit, completed trips)",
             f"cost at {s['price_period']} prices:"]
    if s.get("order") is not None:  # a run's summary says how the CAVs were ordered
        lines.insert(1, f"crossing order: {s['order']}; entry rule: "
                        f"{s.get('entry_rule') or '-'}")
    for vtype, row in s["by_type"].items():
        extra = (f" (SOC-corrected {_num(row['mean_cost_soc_corrected_pence'], '.2f')} p)"
                 if vtype == "shev" else "")
        elec = None if row["mean_elec_J"] is None else row["mean_elec_J"] / 1e3
        lines.append(f"  {vtype:4}  n={row['n']:2d}  travel "
                     f"{_num(row['mean_travel_time_s'], '6.2f')} s  "
                     f"fuel {_num(row['mean_fuel_g'], '6.2f')} g  elec {_num(elec, '8.1f')} kJ"
                     f"  cost {_num(row['mean_cost_pence'], '6.2f')} p{extra}")
    lines.append(f"solve: p50 {s['solve_ms_p50']:.2f} ms, p99 {s['solve_ms_p99']:.2f} ms; "
                 f"statuses {s['status_counts']}")
    lines.append(f"relaxation tightness: max ζ·v − 1 = {s['max_relax_gap']:.2e}; "
                 f"max time-bound slack {s['max_slack_s']:.2e} s; largest planned − applied "
                 f"step time {s['max_step_time_error_s']:.2e} s")
    d = s["delayed_entries"]
    lines.append(f"delayed entries: {len(d)}" + ("" if not d else " (" + ", ".join(
        f"{e['vid']} +{e['entry_delay_s']:.2f} s" for e in d) + ")"))
    tr = s.get("traffic")
    if tr and tr["served"]:
        lines.append(f"traffic served: {tr['served']} CAVs in {tr['span_s']:.1f} s of sim time"
                     f" = {_num(tr['served_rate_veh_h'], '.0f')} veh/h "
                     f"({_num(tr['served_rate_veh_h_lane'], '.0f')} per lane); live CAVs peak "
                     f"{tr['live_peak']}, mean {_num(tr['live_mean'], '.1f')}")
    dropped = s["dropped_messages"]
    lines.append(f"dropped messages: {sum(dropped.values()) if dropped else 0}"
                 + (f" {dropped}" if dropped else ""))
    lacks = s.get("log_lacks") or {}
    parts = s.get("log_parts", 1)
    where = f" ({parts} parts)" if parts > 1 else ""
    if lacks:
        lines.append(f"log: INCOMPLETE{where}, lacks {sum(lacks.values())} message(s): "
                     + ", ".join(f"{t} {n}" for t, n in lacks.items()))
    elif s.get("log_truncated"):
        lines.append(f"log: complete{where}: a part was cut off by a crashed recorder, and "
                     "no message is missing (sequence numbers and every CAV's end)")
    if s.get("log_truncated") and lacks:
        lines.append("log: TRUNCATED (the recorder did not close it; see `signalfree recover`)")
    safety = s["safety"]
    verdict = "SAFE" if safety.get("ok") else "UNSAFE"
    lines.append(f"safety verdict: {verdict} ({len(safety.get('violations', []))} violations, "
                 f"{len(safety.get('warnings', []))} warnings)")
    for v in safety.get("violations", [])[:10]:
        lines.append(f"  ! {v.get('message', v)}")
    return "\n".join(lines)
