"""The saturation rules of the capacity study on synthetic arrivals and exits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from signalfree.common.errors import ConfigError
from signalfree.launch.analysis.saturation import (
    judge,
    saturation_rate,
    trend_per_s,
    vehicles_in_system,
)

HORIZON_S = 600.0


def _arrivals(rate_per_s: float, horizon_s: float = HORIZON_S) -> np.ndarray:
    return np.arange(0.0, horizon_s, 1.0 / rate_per_s)


def _served(arrival: np.ndarray, service_per_s: float, transit_s: float = 12.0) -> np.ndarray:
    """Exits of a single server of ``service_per_s`` behind a transit of ``transit_s``."""
    exits, free = [], -math.inf
    for a in arrival:
        free = max(a + transit_s, free + 1.0 / service_per_s)
        exits.append(free)
    return np.array(exits)


def test_vehicles_in_system_counts_arrived_and_not_left() -> None:
    n = vehicles_in_system([0.0, 1.0, 2.0], [5.0, math.inf, 3.0], [0.5, 2.5, 4.0, 100.0])
    assert n.tolist() == [1, 3, 2, 1]  # the one that never left stays


def test_trend_of_a_line_is_its_slope() -> None:
    t = np.arange(0.0, 50.0)
    assert trend_per_s(t, 3.0 + 0.25 * t) == pytest.approx(0.25)
    assert trend_per_s([1.0], [2.0]) == 0.0


def test_a_served_demand_is_not_saturated() -> None:
    arrival = _arrivals(0.5)
    v = judge(arrival, _served(arrival, 1.0), horizon_s=HORIZON_S, mean_delay_s=2.0)
    assert not v.saturated and not v.growing and abs(v.trend_veh_per_min) < 0.5
    assert v.arrival_rate_veh_per_min == pytest.approx(30.0, rel=0.01)
    assert v.window_s == (300.0, 600.0)


def test_a_queue_served_slower_than_it_arrives_keeps_growing() -> None:
    arrival = _arrivals(0.5)
    v = judge(arrival, _served(arrival, 0.4), horizon_s=HORIZON_S, mean_delay_s=20.0)
    assert v.growing and v.saturated and not v.over_delay
    assert v.trend_veh_per_min == pytest.approx(6.0, rel=0.05)  # (0.5 − 0.4) veh/s


def test_a_small_deficit_in_a_short_window_is_noise() -> None:
    # 2 % short of the demand: under the 5 % growth fraction
    arrival = _arrivals(0.5)
    assert not judge(arrival, _served(arrival, 0.49), horizon_s=HORIZON_S,
                     mean_delay_s=5.0).growing
    # 20 % short, but the fitted growth over a 10 s window is under 5 vehicles
    arrival = _arrivals(0.5, 20.0)
    assert not judge(arrival, _served(arrival, 0.4), horizon_s=20.0, mean_delay_s=1.0).growing


def test_a_mean_delay_over_a_minute_is_saturated_without_growth() -> None:
    arrival = _arrivals(0.5)
    v = judge(arrival, _served(arrival, 1.0, transit_s=70.0), horizon_s=HORIZON_S,
              mean_delay_s=61.0)
    assert v.saturated and v.over_delay and not v.growing
    assert not judge(arrival, _served(arrival, 1.0), horizon_s=HORIZON_S,
                     mean_delay_s=None).saturated


def test_vehicles_that_never_leave_are_growth() -> None:
    arrival = _arrivals(0.5)
    exits = _served(arrival, 1.0)
    exits[arrival >= 300.0] = math.inf  # the intersection stops serving halfway
    assert judge(arrival, exits, horizon_s=HORIZON_S, mean_delay_s=3.0).growing


def test_the_saturation_rate_is_the_lowest_saturated_rate() -> None:
    arrival = _arrivals(0.5)
    ok = judge(arrival, _served(arrival, 1.0), horizon_s=HORIZON_S, mean_delay_s=1.0)
    bad = judge(arrival, _served(arrival, 0.4), horizon_s=HORIZON_S, mean_delay_s=9.0)
    assert saturation_rate({300: ok, 900: bad, 700: bad, 500: ok}) == 700
    assert saturation_rate({300: ok, 500: ok}) is None


def test_bad_input_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="horizon_s"):
        judge([0.0], [1.0], horizon_s=0.0, mean_delay_s=None)
    with pytest.raises(ConfigError, match="exits"):
        judge([0.0, 1.0], [1.0], horizon_s=10.0, mean_delay_s=None)
