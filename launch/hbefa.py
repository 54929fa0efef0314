"""SUMO's HBEFA emission model as an outside check of the CV's fuel model, and the CV's
Willans line fitted to it.

The CV's fuel model (``common/plant.py``, ``CvParams``) is a Willans line: fuel =
α0 · (time) + α1 · (positive work of the traction force). This module scores the same speed
profiles with SUMO's implementation of HBEFA (the Handbook Emission Factors for Road Transport,
``emissionsDrivingCycle`` of the ``sumo`` extra, run as a local binary on files in a temporary
directory) and fits α0, α1 to it by non-negative least squares, so that each coefficient has a
named public source.

A profile is a trip's applied states at the grid points (times ``t_s``, speeds ``v_mps``).
SUMO is given the profile resampled to :data:`STEP_S` with the acceleration of each interval
(``emissionsDrivingCycle --compute-a`` assumes 1 s rows); its fuel rate [mg/s] is integrated
over the resampled times. The road is flat.

Use::

    fuel_g = hbefa_fuel_g(t_s, v_mps)                       # one profile, default class
    rows = score_trips(log)                                  # every CV trip of a RunLog
    fit = fit_willans(rows)                                  # WillansFit: α0, α1, R²
    cv_fuel_columns(cv_trips)      # signalfree baseline's CV columns: model vs HBEFA [g/CV]

``signalfree`` users reach it through ``benchmarks/cv_fit.py`` (the fit, printed) and the
study report's sources section.
"""

from __future__ import annotations

import subprocess
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from signalfree.common.errors import ConfigError, SignalfreeError
from signalfree.common.messages import PlanMessage
from signalfree.common.params import Params
from signalfree.launch.analysis.trips import Trip
from signalfree.launch.sumo_baseline import INSTALL_HINT, find_binary

# A Euro 6 petrol passenger car (HBEFA 4.2 as shipped with SUMO 1.28): the CV the paper's cost
# comparison needs is an ordinary petrol car of the UK fleet of 2021–2022.
DEFAULT_CLASS = "HBEFA4/PC_petrol_Euro-6ab"
STEP_S = 0.1  # [s] resampling step of the profile given to SUMO
FUEL_COLUMN = 9  # emissionsDrivingCycle's CSV: time;speed;accel;slope;CO;CO2;HC;PMx;NOx;fuel;el


@dataclass(frozen=True)
class TripScore:
    """One CV trip: what our model and HBEFA say it burnt, and the regressors of the fit."""

    vid: str
    duration_s: float  # [s] time from the first to the last applied state
    traction_work_kj: float  # [kJ] positive work of the traction force (from the log)
    model_fuel_g: float  # [g] the run's own CV model
    hbefa_fuel_g: float  # [g] SUMO's HBEFA class over the same profile
    steps: tuple[tuple[float, float, float], ...]  # per step: (Δt [s], W [kJ], HBEFA fuel [g])


@dataclass(frozen=True)
class WillansFit:
    """α0 [g/s], α1 [g/kJ] fitted to HBEFA's fuel per trip; R² over trips and over steps."""

    emission_class: str
    idle_fuel_g_per_s: float
    fuel_g_per_kj: float
    r2_trips: float
    r2_steps: float
    trips: int
    steps: int


# The fit of benchmarks/cv_fit.py (40 CVs, seed 1, 700 veh/h/lane, default parameters, class
# DEFAULT_CLASS); tests/test_hbefa.py re-derives both. The study runs them as a sensitivity.
FITTED_IDLE_FUEL_G_PER_S = 0.3834  # [g/s] α0
FITTED_FUEL_G_PER_KJ = 0.0690  # [g/kJ] α1


def _resample(t_s: Sequence[float], v_mps: Sequence[float]) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(v_mps, dtype=float)
    if t.size < 2 or not np.all(np.isfinite(t)) or not np.all(np.isfinite(v)) \
            or np.any(np.diff(t) <= 0):
        raise ConfigError("a speed profile needs at least two states with increasing times")
    grid = np.arange(t[0], t[-1], STEP_S)
    if grid[-1] < t[-1]:
        grid = np.append(grid, t[-1])
    speed = np.interp(grid, t, v)
    accel = np.gradient(speed, grid)
    return grid, speed, accel


def _rates_mg_per_s(grid: np.ndarray, speed: np.ndarray, accel: np.ndarray,
                    emission_class: str, work: Path) -> np.ndarray:
    timeline = work / "timeline.csv"
    out = work / "emissions.csv"
    timeline.write_text("".join(f"{t:.4f};{v:.6f};{a:.6f}\n"
                                for t, v, a in zip(grid, speed, accel)))
    try:
        binary = find_binary("emissionsDrivingCycle")
    except ConfigError:
        raise ConfigError(INSTALL_HINT) from None
    proc = subprocess.run([binary, "-e", emission_class, "-t", str(timeline), "-o", str(out)],
                          capture_output=True, text=True, timeout=120, check=False)
    if proc.returncode != 0 or not out.exists():
        msg = (proc.stderr or proc.stdout).strip().splitlines()
        raise SignalfreeError(f"emissionsDrivingCycle ({emission_class}) failed: "
                              f"{msg[-1] if msg else proc.returncode}")
    rows = [line.split(";") for line in out.read_text().splitlines() if line.strip()]
    if len(rows) != grid.size:
        raise SignalfreeError(f"emissionsDrivingCycle wrote {len(rows)} rows for {grid.size}")
    return np.array([float(r[FUEL_COLUMN]) for r in rows])


def hbefa_fuel_profile_g(t_s: Sequence[float], v_mps: Sequence[float],
                         emission_class: str = DEFAULT_CLASS) -> np.ndarray:
    """Cumulative HBEFA fuel [g] at each of the profile's own times (0 at the first)."""
    grid, speed, accel = _resample(t_s, v_mps)
    with tempfile.TemporaryDirectory(prefix="signalfree-hbefa-") as tmp:
        rate = _rates_mg_per_s(grid, speed, accel, emission_class, Path(tmp)) / 1000.0  # [g/s]
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(grid))))
    return np.interp(np.asarray(t_s, dtype=float), grid, cum)


def hbefa_fuel_g(t_s: Sequence[float], v_mps: Sequence[float],
                 emission_class: str = DEFAULT_CLASS) -> float:
    """HBEFA fuel [g] over one profile."""
    return float(hbefa_fuel_profile_g(t_s, v_mps, emission_class)[-1])


def score_plans(plans: Mapping[str, Sequence[PlanMessage]], params: Params,
                emission_class: str = DEFAULT_CLASS) -> list[TripScore]:
    """Every complete CV trip among ``plans`` (vid -> its plans sorted by k, as a log or an
    in-process run holds them) scored by HBEFA beside the run's own model. The traction work of
    each step is recovered from the run's cumulative fuel and its own α0, α1
    (``W = (Δfuel − α0 Δt) / α1``)."""
    cv = params.cv
    exit_step = params.road.exit_step
    scores = []
    for vid in sorted(plans):
        trip = plans[vid]
        if not trip or trip[0].vtype != "cv" or trip[-1].k != exit_step:
            continue
        t = [m.t for m in trip]
        v = [m.v for m in trip]
        fuel = np.array([m.fuel_g for m in trip])
        dt = np.diff(t)
        work = np.maximum((np.diff(fuel) - cv.idle_fuel_g_per_s * dt) / cv.fuel_g_per_kj, 0.0)
        hb = np.diff(hbefa_fuel_profile_g(t, v, emission_class))
        scores.append(TripScore(vid, float(t[-1] - t[0]), float(work.sum()),
                                float(fuel[-1] - fuel[0]), float(hb.sum()),
                                tuple(zip(dt.tolist(), work.tolist(), hb.tolist()))))
    return scores


def score_trips(log, emission_class: str = DEFAULT_CLASS) -> list[TripScore]:
    """:func:`score_plans` over a :class:`~signalfree.launch.logs.RunLog` (its own params)."""
    return score_plans(log.plans, log.params or Params(), emission_class)


def cv_fuel_columns(cv_trips: Mapping[str, Trip],
                    emission_class: str = DEFAULT_CLASS) -> dict[str, float | None]:
    """``signalfree baseline``'s CV scorer (``baseline.CV_SCORERS``): the mean fuel per
    completed CV trip [g], by the run's own model and by HBEFA over the same profiles."""
    if not cv_trips:
        return {"CV fuel, model [g]": None, "CV fuel, HBEFA [g]": None}
    trips = [cv_trips[vid] for vid in sorted(cv_trips)]
    model = float(np.mean([t.fuel_g for t in trips]))
    hb = float(np.mean([hbefa_fuel_g(t.t_s, t.v_mps, emission_class) for t in trips]))
    return {"CV fuel, model [g]": model, "CV fuel, HBEFA [g]": hb}


def _r2(y: np.ndarray, yhat: np.ndarray) -> float:
    ss = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum((y - yhat) ** 2)) / ss if ss > 0 else float("nan")


def fit_willans(scores: Iterable[TripScore], emission_class: str = DEFAULT_CLASS) -> WillansFit:
    """α0, α1 ≥ 0 minimising the squared error of each trip's fuel against HBEFA's (a cost
    counts trips); the same line's R² over single steps is reported beside it."""
    from scipy.optimize import nnls

    scores = list(scores)
    if len(scores) < 2:
        raise ConfigError("the fit needs at least two complete CV trips")
    trip_x = np.array([[s.duration_s, s.traction_work_kj] for s in scores])
    trip_y = np.array([s.hbefa_fuel_g for s in scores])
    coef, _ = nnls(trip_x, trip_y)
    steps = np.array([s for trip in scores for s in trip.steps])
    return WillansFit(emission_class, float(coef[0]), float(coef[1]),
                      _r2(trip_y, trip_x @ coef), _r2(steps[:, 2], steps[:, :2] @ coef),
                      len(scores), int(steps.shape[0]))
