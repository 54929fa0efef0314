"""Saturation of an intersection: is the queue of a run growing, or its delay too long?

The capacity study (``benchmarks/capacity.py``, ``docs/ordering.md`` "Capacity") calls a
run **saturated** when, over its arrivals in [0, horizon):

- the mean delay exceeds ``delay_limit_s`` (60 s), or
- the number of waiting vehicles **keeps growing**: the least-squares slope of N(t) over the
  last half of the horizon exceeds ``growth_fraction`` (5 %) of the arrival rate in that
  window *and* the fitted growth over the window is at least ``min_growth_veh`` (5)
  vehicles. N(t) is the number of vehicles that have arrived and not yet left the merging
  zone, sampled every ``step_s`` (1 s). The vehicles inside the zones are bounded in number,
  so a trend in N(t) is a trend in the queue; a slope of 5 % of the arrival rate means the
  intersection serves less than 95 % of the demand. The absolute floor keeps Poisson noise in
  a short window from reading as growth.

A vehicle that never left counts as in the system to the end. The rules take times only, so
they judge a signalfree run and a SUMO run alike.

Use::

    n = vehicles_in_system(arrival_s, exit_s, times_s)           # N(t) at times_s
    verdict = judge(arrival_s, exit_s, horizon_s=600.0, mean_delay_s=12.3)
    verdict.saturated, verdict.growing, verdict.trend_veh_per_min
    saturation_rate({300: v1, 500: v2, ...})                       # lowest saturated rate
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from signalfree.common.errors import ConfigError

DELAY_LIMIT_S = 60.0  # [s] mean delay above which a rate is saturated
GROWTH_FRACTION = 0.05  # queue trend / arrival rate above which the queue keeps growing
MIN_GROWTH_VEH = 5.0  # [veh] least fitted growth over the window to call it growing
STEP_S = 1.0  # [s] sampling step of N(t)


@dataclass(frozen=True)
class SaturationVerdict:
    saturated: bool
    growing: bool  # the queue keeps growing (the trend rule)
    over_delay: bool  # the mean delay exceeds the limit
    mean_delay_s: float | None
    trend_veh_per_min: float  # least-squares slope of N(t) over the window [veh/min]
    arrival_rate_veh_per_min: float  # arrivals in the window / its length [veh/min]
    window_s: tuple[float, float]  # [from, to) of the trend window [s]

    def to_dict(self) -> dict:
        return asdict(self)


def vehicles_in_system(arrival_s: Sequence[float], exit_s: Sequence[float],
                       times_s: Sequence[float]) -> np.ndarray:
    """N(t): vehicles with arrival ≤ t < exit at each t (an exit of inf or nan: never left)."""
    arr = np.sort(np.asarray(arrival_s, dtype=float))
    ext = np.asarray(exit_s, dtype=float)
    ext = np.sort(np.where(np.isnan(ext), np.inf, ext))
    t = np.asarray(times_s, dtype=float)
    return (np.searchsorted(arr, t, side="right") - np.searchsorted(ext, t, side="right"))


def trend_per_s(times_s: Sequence[float], values: Sequence[float]) -> float:
    """Least-squares slope of ``values`` over ``times_s`` [unit/s] (0 for fewer than 2)."""
    t = np.asarray(times_s, dtype=float)
    y = np.asarray(values, dtype=float)
    if len(t) < 2 or np.ptp(t) == 0:
        return 0.0
    t0 = t - t.mean()
    return float(np.dot(t0, y - y.mean()) / np.dot(t0, t0))


def judge(arrival_s: Sequence[float], exit_s: Sequence[float], *, horizon_s: float,
          mean_delay_s: float | None, delay_limit_s: float = DELAY_LIMIT_S,
          growth_fraction: float = GROWTH_FRACTION, min_growth_veh: float = MIN_GROWTH_VEH,
          step_s: float = STEP_S) -> SaturationVerdict:
    """The saturation verdict of one run (module docstring). ``exit_s[i]`` belongs to
    ``arrival_s[i]``; inf or nan for a vehicle that never left."""
    if not (horizon_s > 0 and math.isfinite(horizon_s)):
        raise ConfigError(f"horizon_s must be a finite number > 0, got {horizon_s!r}")
    if len(arrival_s) != len(exit_s):
        raise ConfigError(f"{len(arrival_s)} arrivals but {len(exit_s)} exits")
    lo = horizon_s / 2
    times = np.arange(lo, horizon_s, step_s)
    n = vehicles_in_system(arrival_s, exit_s, times)
    slope = trend_per_s(times, n)
    arr = np.asarray(arrival_s, dtype=float)
    rate = float(np.count_nonzero((arr >= lo) & (arr < horizon_s))) / (horizon_s - lo)
    growing = bool(slope > growth_fraction * rate and slope * (horizon_s - lo) >= min_growth_veh)
    over = mean_delay_s is not None and mean_delay_s > delay_limit_s
    return SaturationVerdict(growing or over, growing, over, mean_delay_s, slope * 60.0,
                             rate * 60.0, (lo, horizon_s))


def saturation_rate(verdicts: Mapping[float, SaturationVerdict]) -> float | None:
    """The lowest rate whose verdict is saturated (None: none of them)."""
    saturated = [r for r, v in verdicts.items() if v.saturated]
    return min(saturated) if saturated else None
