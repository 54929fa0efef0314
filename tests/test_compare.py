"""The one row builder of ``compare`` and ``baseline``, and the stop count."""

from __future__ import annotations

import pytest
from signalfree.launch.analysis.trips import count_stops
from signalfree.launch.compare import Crossing, format_table, make_row


def test_stops_are_falls_below_the_stop_speed() -> None:
    assert count_stops([10.0, 5.0, 0.2, 0.1, 3.0, 0.4, 8.0]) == 2
    assert count_stops([0.0, 0.0, 5.0]) == 1  # starting at rest is one stop
    assert count_stops([12.0, 0.1 + 0.5, 12.0]) == 0
    assert count_stops([]) == 0


def test_a_row_from_crossings() -> None:
    row = make_row("x", [Crossing(0.0, 10.0, 0), Crossing(2.0, 14.0, 2), Crossing(4.0, 18.0, 1)],
                   violations=0, decision_cpu_s=[1e-4, 2e-4], extra={"fuel [g]": 3.5})
    assert row.n == 3 and row.mean_s == pytest.approx(12.0)
    assert row.stops_per_veh == pytest.approx(1.0)
    assert row.throughput_veh_h == pytest.approx(3 / 18.0 * 3600)  # over first arrival..last exit
    assert row.decision_cpu_p99_ms == pytest.approx(0.199, abs=1e-3)
    assert row.to_dict()["extra"] == {"fuel [g]": 3.5}
    table = format_table([row, make_row("empty", [])])
    assert "fuel [g]" in table.splitlines()[0] and "3.5" in table.splitlines()[1]
    empty = make_row("y", [Crossing(0.0, 10.0)])
    assert empty.stops_per_veh is None and empty.mean_s == 10.0
