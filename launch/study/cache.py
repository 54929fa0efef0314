"""The run cache: :class:`RunStore` reads finished runs from disk and computes the rest.

Every finished run is one JSON file, ``<cache_dir>/<task.filename()>``, holding the run record
of :func:`~.runs.compute_run`. A file that does not load or does not match its task (schema,
key, inputs, vehicle count, a missing field, a number that is not finite) is logged, counted
and recomputed. Only the calling process writes, atomically, as each result arrives, so an
interrupted study resumes where it stopped (``docs/study.md``, "The cache").

Use::

    store = RunStore(Path(".signalfree-cache/study"), jobs=2)
    records = store.run(tasks, desc="tradeoff")   # in the order of tasks; failures left out
    store.check_failures()                        # SignalfreeError if a run failed
    print(store.summary_line())                   # "study: 6 runs: 6 from cache, 0 computed ..."
    store.entries[task.key]                       # every record read or computed so far
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from signalfree.common.errors import SignalfreeError
from signalfree.launch.study.runs import CACHE_SCHEMA, STATS_FIELDS, VEHICLE_FIELDS, run_tasks
from signalfree.launch.study.tasks import RunTask

log = logging.getLogger("signalfree.study")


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
            run_tasks(pending, jobs=self.jobs, progress=self.progress, desc=desc,
                      done=self._done)
        return [self.entries[t.key] for t in tasks if t.key in self.entries]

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
        """Raise :class:`SignalfreeError` (exit 3) naming the first failed runs, if any."""
        if self.failed:
            raise SignalfreeError(f"{len(self.failed)} run(s) failed (re-run to retry them): "
                                  + "; ".join(self.failed[:5]))
