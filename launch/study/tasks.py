"""One run of the study and its cache key: :class:`RunTask` and :func:`make_task`.

A task names everything a run depends on (fleet, seed, CAVs, arrival rate, the full
``Params`` dict, the software version); its :attr:`RunTask.key` is the sha256 of the canonical
JSON of that identity, so equal inputs give the same key in every process and session.

Use::

    task = make_task("shev", seed=1, n=20, rate=700.0, base=Params(), w1=4.0)
    task.key          # the cache key (docs/study.md, "The cache")
    task.filename()   # "shev-seed1-n20-<key[:24]>.json"
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any, Mapping

from signalfree.common.params import Params
from signalfree.common.version import __version__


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
    """The run of ``fleet`` and ``seed`` with ``base`` and the time weight W1 set to ``w1``."""
    params = base.replace(weights={"time_per_s": float(w1)})
    return RunTask(fleet, int(seed), int(n), float(rate), params.to_dict())
