"""Running study tasks: one in-process run per :class:`~.tasks.RunTask`, and a worker pool.

:func:`compute_run` runs a task in this process (``launch/inprocess.py``: the coordinator and
the agents over the in-memory bus) and returns its *run record*, the JSON object the cache
stores: per vehicle the consumption and times (:data:`VEHICLE_FIELDS`, and more), and the run's
statistics (:data:`STATS_FIELDS`, and more). :func:`assess_run` is the one place a finished
run's trips become that record's content (safety, delays, solver statistics).

:func:`run_tasks` runs many tasks, in this process (``jobs=1``) or in a ``spawn`` pool of
``jobs`` workers with one BLAS thread each, and hands each outcome to a callback as it arrives;
a task that raises is reported as an error string, never raised.

Use::

    record = compute_run(make_task("cv", 1, 4, 700.0, Params(), 2.0))
    run_tasks(tasks, jobs=2, progress=True, desc="tradeoff",
              done=lambda task, record, error: ...)

Only light modules are imported at the top; the scenario, the runs and tqdm are imported where
they are used.
"""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Mapping, Sequence

from signalfree.common.errors import SignalfreeError
from signalfree.common.params import Params
from signalfree.launch.study.tasks import RunTask

CACHE_SCHEMA = 3  # layout of a run record (2: travel_time_s from arrival; 3: warning_counts);
# a record of another layout is recomputed
VEHICLE_FIELDS = ("vid", "vtype", "travel_time_s", "fuel_g", "elec_J", "soc_start", "soc_end",
                  "delay_s")  # every vehicle record has these (the cache checks them)
STATS_FIELDS = ("safety_ok", "violations", "violation_counts", "warnings", "warning_counts",
                "max_relax_gap",
                "status_counts", "steps", "cpu_s", "wall_s")  # and every run's statistics these
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "RAYON_NUM_THREADS")
MAX_TASKS_PER_CHILD = 8  # a fresh worker now and then: cvxpy caches grow with every problem

Outcome = tuple[RunTask, dict[str, Any] | None, str | None]  # (task, record, error)


_MPC_POOL: Any = None  # this process's inprocess.MpcPool: consecutive runs of one parameter
# set (the seeds of a W1) reuse its MPCs instead of building 20 again


def compute_run(task: RunTask) -> dict[str, Any]:
    """Run ``task`` in this process and return its run record (heavy imports here)."""
    global _MPC_POOL
    from signalfree.common.scenario import generate
    from signalfree.launch.inprocess import MpcPool, run_inprocess

    if _MPC_POOL is None:
        _MPC_POOL = MpcPool()
    params = Params.from_dict(task.params)
    scenario = generate(task.n, task.rate, task.seed, task.fleet, params.road, params.body)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result = run_inprocess(scenario, params, run_id=f"study-{task.key[:12]}",
                           mpc_pool=_MPC_POOL)
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    vehicles, stats = assess_run(scenario, result.plans, params)
    stats.update(cpu_s=cpu_s, wall_s=wall_s)
    return {"cache_schema": CACHE_SCHEMA, "key": task.key, "task": task.identity(),
            "vehicles": vehicles, "stats": stats}


def _counts(kinds) -> dict[str, int]:
    out: dict[str, int] = {}
    for kind in kinds:
        out[kind] = out.get(kind, 0) + 1
    return dict(sorted(out.items()))


def assess_run(scenario: Any, plans: Mapping[str, Any], params: Params
               ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """A finished run's vehicle records and statistics, from its assessment
    (``launch/analysis/assessment.assess``, the same one every log command uses).

    ``plans`` are the run's plan messages by vid. Returns (one record per vehicle of
    ``scenario``, in its order; the run's statistics without its timings, which
    :func:`compute_run` adds). Travel times are the assessment's: arrival to exit, with the
    entry delay (``delay_s``) and the control-zone time apart. A vehicle without a complete
    trip is an error. The costs are not here: they are computed from the consumption when the
    study is aggregated, in each price period.
    """
    import statistics

    from signalfree.launch.analysis.assessment import assess, status_counts

    a = assess(plans, params, scenario=scenario)
    unfinished = [v.vid for v in scenario.vehicles if v.vid not in a.travel]
    if unfinished:
        raise SignalfreeError(f"no complete trip from {', '.join(unfinished)}")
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
    violation_counts = _counts(f.kind for f in violations)
    statuses = status_counts(a.trips)
    solve_ms = [ms for t in a.trips.values() for ms in t.solve_ms]
    stats = {
        "safety_ok": a.ok, "violations": len(violations),
        "violation_counts": violation_counts,
        "violation_messages": [f.message for f in violations[:10]],
        "warnings": len(a.verdict.warnings),
        "warning_counts": _counts(f.kind for f in a.verdict.warnings),
        "max_relax_gap": max(t.max_relax_gap for t in a.trips.values()),
        "max_slack_s": max(t.max_slack_s for t in a.trips.values()),
        "status_counts": statuses, "incomplete": list(a.incomplete),
        "steps": int(sum(statuses.values())),
        "solve_ms_p50": statistics.median(solve_ms) if solve_ms else 0.0,
    }
    return vehicles, stats


def _worker_init() -> None:
    # The parent sets these before it starts the pool (see _single_threaded), so they are in
    # place before numpy is first imported here; this is belt and braces for a worker that the
    # pool replaces later.
    for name in THREAD_VARS:
        os.environ[name] = "1"


def _worker(task: RunTask) -> Outcome:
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


def run_tasks(tasks: Sequence[RunTask], *, jobs: int, progress: bool, desc: str,
              done: Callable[[RunTask, dict[str, Any] | None, str | None], None]) -> None:
    """Run ``tasks`` and call ``done(task, record, error)`` for each as it finishes.

    ``jobs`` <= 1 runs them in order in this process; more starts a ``spawn`` pool of
    min(jobs, len(tasks)) single-threaded workers (results in the order they finish). A tqdm
    bar on stderr shows the progress unless ``progress`` is false.
    """
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=desc, unit="run", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)
    try:
        if jobs <= 1:
            for task in tasks:
                bar.set_postfix_str(task.describe(), refresh=False)
                done(*_worker(task))
                bar.update(1)
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with _single_threaded(), ctx.Pool(min(jobs, len(tasks)), initializer=_worker_init,
                                              maxtasksperchild=MAX_TASKS_PER_CHILD) as pool:
                for outcome in pool.imap_unordered(_worker, tasks):
                    done(*outcome)
                    bar.update(1)
    finally:
        bar.close()
