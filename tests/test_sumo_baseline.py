"""The SUMO baseline on a signalfree scenario's arrivals (skipped when SUMO is not installed)."""

from __future__ import annotations

import pytest
from signalfree.common.errors import ConfigError
from signalfree.common.params import Params
from signalfree.common.scenario import from_vehicles
from signalfree.launch import sumo_baseline
from signalfree.launch.cli import main

P = Params()
needs_sumo = pytest.mark.skipif(not sumo_baseline.available(),
                                reason="SUMO not installed (pip install 'signalfree[sumo]')")


def _scenario():
    rows = [("N", 0.0), ("E", 1.0), ("S", 2.5), ("W", 4.0)]
    return from_vehicles([{"vid": f"v{i + 1}", "vtype": "cv", "direction": d,
                           "arrival_s": t, "v0_mps": 10.0} for i, (d, t) in enumerate(rows)],
                         P.road, P.body, fleet="cv")


@needs_sumo
@pytest.mark.parametrize("signal", sumo_baseline.SIGNAL_TYPES)
def test_every_vehicle_crosses_and_no_faster_than_free_flow(signal, tmp_path) -> None:
    sc = _scenario()
    res = sumo_baseline.run_sumo(sc, P, signal, workdir=tmp_path)
    assert set(res.travel_s) == {v.vid for v in sc.vehicles} and not res.incomplete
    # the fastest possible: accelerate from 10 to 15 m/s and cruise over L + S
    road = P.road
    free = 5 / road.a_max_mps2 + (road.control_zone_m + road.merging_zone_m - 125 / 6) / 15
    assert min(res.travel_s.values()) >= free - 0.2
    net = (tmp_path / "net.net.xml").read_text()
    assert 'id="s2c_0" index="0" speed="15.00" length="150.00"' in net  # L, from the params


def test_an_unknown_signal_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="signal must be one of"):
        sumo_baseline.run_sumo(_scenario(), P, "roundabout")


def test_missing_sumo_is_one_line_and_exit_2(monkeypatch, capsys) -> None:
    monkeypatch.setattr(sumo_baseline.shutil, "which", lambda name: None)
    monkeypatch.setitem(__import__("sys").modules, "sumo", None)  # the wheel's module: absent
    assert not sumo_baseline.available()
    assert main(["compare", "--vehicles", "2", "--sumo"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ConfigError: SUMO is not installed: pip install 'signalfree[sumo]'"]


def test_compare_rejects_an_unknown_policy(capsys) -> None:
    assert main(["compare", "--vehicles", "2", "--orders", "fifo,best", "--no-sumo"]) == 2
    assert "unknown crossing-order policy best" in capsys.readouterr().err
