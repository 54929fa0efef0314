"""launch/hbefa.py: SUMO's HBEFA model on speed profiles, and the CV's Willans line fitted to it."""

from __future__ import annotations

import numpy as np
import pytest
from signalfree.common.errors import ConfigError
from signalfree.common.params import Params
from signalfree.common.scenario import generate
from signalfree.launch import hbefa
from signalfree.launch.inprocess import run_inprocess
from signalfree.launch.sumo_baseline import available

needs_sumo = pytest.mark.skipif(not available(), reason="pip install 'signalfree[sumo]'")


def _trip(vid: str, alpha0: float, alpha1: float, rng: np.random.Generator) -> hbefa.TripScore:
    dt = rng.uniform(0.1, 0.3, 80)
    work = rng.uniform(0.0, 3.0, 80)
    fuel = alpha0 * dt + alpha1 * work
    return hbefa.TripScore(vid, float(dt.sum()), float(work.sum()), 0.0, float(fuel.sum()),
                           tuple(zip(dt, work, fuel)))


def test_the_fit_recovers_a_known_line():
    rng = np.random.default_rng(3)
    fit = hbefa.fit_willans([_trip(f"v{i}", 0.3, 0.07, rng) for i in range(10)])
    assert fit.idle_fuel_g_per_s == pytest.approx(0.3, rel=1e-9)
    assert fit.fuel_g_per_kj == pytest.approx(0.07, rel=1e-9)
    assert fit.r2_trips == pytest.approx(1.0) and fit.r2_steps == pytest.approx(1.0)
    assert (fit.trips, fit.steps) == (10, 800)


def test_the_fit_needs_trips():
    with pytest.raises(ConfigError, match="two complete CV trips"):
        hbefa.fit_willans([])


@pytest.mark.parametrize("t, v", [([0.0], [1.0]), ([0.0, 0.0], [1.0, 2.0]),
                                  ([0.0, 1.0], [1.0, float("nan")])])
def test_a_bad_profile_is_one_clear_error(t, v):
    with pytest.raises(ConfigError, match="speed profile"):
        hbefa.hbefa_fuel_g(t, v)


@needs_sumo
def test_fuel_grows_with_time_and_with_acceleration():
    cruise_10 = hbefa.hbefa_fuel_g([0.0, 10.0], [15.0, 15.0])
    cruise_20 = hbefa.hbefa_fuel_g([0.0, 20.0], [15.0, 15.0])
    assert cruise_20 == pytest.approx(2 * cruise_10, rel=1e-3)
    accelerate = hbefa.hbefa_fuel_g([0.0, 10.0], [5.0, 15.0])
    assert accelerate > cruise_10 > 0
    cum = hbefa.hbefa_fuel_profile_g([0.0, 4.0, 10.0], [5.0, 9.0, 15.0])
    assert cum[0] == 0.0 and cum[1] < cum[2] == pytest.approx(accelerate)


@needs_sumo
@pytest.mark.slow
def test_the_fitted_coefficients_are_what_the_code_derives():
    """FITTED_* are benchmarks/cv_fit.py's figures: re-derived here from the same run."""
    params = Params()
    scenario = generate(40, 700.0, 1, fleet="cv", road=params.road, body=params.body)
    scores = hbefa.score_plans(run_inprocess(scenario, params).plans, params)
    fit = hbefa.fit_willans(scores)
    assert len(scores) == 40
    assert fit.idle_fuel_g_per_s == pytest.approx(hbefa.FITTED_IDLE_FUEL_G_PER_S, abs=5e-5)
    assert fit.fuel_g_per_kj == pytest.approx(hbefa.FITTED_FUEL_G_PER_KJ, abs=5e-5)
    assert fit.r2_trips > 0.9
    # the run's own model, summed over a trip's steps, is the trip's recorded fuel
    for s in scores:
        steps = np.array(s.steps)
        assert s.model_fuel_g == pytest.approx(
            params.cv.idle_fuel_g_per_s * steps[:, 0].sum()
            + params.cv.fuel_g_per_kj * steps[:, 1].sum(), rel=1e-6)
