"""Scenarios: sampling, the entry rule, TOML and dict round trips (common/scenario.py)."""

from __future__ import annotations

import collections
import json
import textwrap

import pytest

from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.fits import velocity_upper_fit
from signalfree.common.params import BodyParams, Params, RoadParams
from signalfree.common.scenario import (
    ENTRY_SEPARATION_S, Scenario, VehicleSpec, dump_toml, entry_conflicts, entry_gap_s,
    from_vehicles, generate, load_toml, paper_default)

ROAD, BODY = RoadParams(), BodyParams()


def traffic(sc: Scenario) -> list[tuple]:
    return [(v.vid, v.direction, v.arrival_s, v.v0_mps, v.admit_s) for v in sc.vehicles]


def write(tmp_path, text: str, name: str = "sc.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


# ----------------------------------------------------------------------------- sampling

def test_same_seed_same_traffic_for_every_fleet():
    runs = {fleet: generate(30, 700, seed=7, fleet=fleet)
            for fleet in ("mixed", "cv", "shev", "bev")}
    ref = traffic(runs["mixed"])
    for fleet, sc in runs.items():
        assert traffic(sc) == ref, fleet
        assert sc.fleet == fleet
    for fleet in ("cv", "shev", "bev"):
        assert {v.vtype for v in runs[fleet].vehicles} == {fleet}
    assert generate(30, 700, seed=7) == runs["mixed"]  # deterministic


def test_mixed_fleet_draws_all_three_types():
    counts = collections.Counter(v.vtype for v in generate(300, 700, seed=3).vehicles)
    assert set(counts) == {"shev", "cv", "bev"}
    assert min(counts.values()) > 60


def test_different_seeds_differ():
    a, b = generate(20, 700, seed=1), generate(20, 700, seed=2)
    assert [v.arrival_s for v in a.vehicles] != [v.arrival_s for v in b.vehicles]
    assert [v.v0_mps for v in a.vehicles] != [v.v0_mps for v in b.vehicles]


def test_longer_scenario_extends_a_shorter_one():
    short, long = generate(10, 700, seed=4), generate(25, 700, seed=4)
    by_arrival = sorted(long.vehicles, key=lambda v: v.arrival_s)[:10]
    def key(v):
        return (v.arrival_s, v.direction, v.v0_mps, v.vtype, v.admit_s)

    assert sorted(map(key, short.vehicles)) == sorted(map(key, by_arrival))


def test_rate_speed_and_direction_distributions():
    sc = generate(4000, 700, seed=11)
    arrivals = sorted(v.arrival_s for v in sc.vehicles)
    assert arrivals[0] == 0.0
    total_rate = (len(arrivals) - 1) / arrivals[-1] * 3600  # veh/h over the four lanes
    assert total_rate == pytest.approx(4 * 700, rel=0.05)
    per_lane = collections.Counter(v.direction for v in sc.vehicles)
    for d in "NSEW":
        assert per_lane[d] / arrivals[-1] * 3600 == pytest.approx(700, rel=0.15)
    v0 = [v.v0_mps for v in sc.vehicles]
    assert ROAD.v_min_mps <= min(v0) and max(v0) <= ROAD.v_max_mps
    assert sum(v0) / len(v0) == pytest.approx((ROAD.v_min_mps + ROAD.v_max_mps) / 2, rel=0.05)


def test_paper_default():
    sc = paper_default()
    assert (len(sc), sc.rate_veh_h_lane, sc.seed, sc.fleet, sc.entry_rule) == \
        (20, 700, 1, "mixed", "delay")
    assert [v.vid for v in sc.vehicles] == [f"v{i:02d}" for i in range(1, 21)]
    assert sc.roster() == [(v.vid, v.admit_s) for v in sc.vehicles]


# ----------------------------------------------------------------------------- entry rule

@pytest.mark.parametrize("seed", range(1, 11))
def test_delays_make_assumptions_2_and_3_hold(seed):
    sc = generate(40, 700, seed=seed)
    assert entry_conflicts(sc.vehicles, ROAD, BODY, sc.entry_margin_s) == []
    fit = velocity_upper_fit(BODY.mass_kg, ROAD.v_min_mps, ROAD.v_max_mps)
    admits = [v.admit_s for v in sc.vehicles]
    assert admits == sorted(admits)
    assert all(b - a >= ENTRY_SEPARATION_S - 1e-9 for a, b in zip(admits, admits[1:]))
    last = {}
    for v in sc.vehicles:
        assert v.admit_s >= v.arrival_s
        h = last.get(v.direction)
        if h is not None:
            beta = max((fit(0.5 * BODY.mass_kg * v.v0_mps**2) - h.v0_mps) / abs(ROAD.a_min_mps2),
                       ROAD.t_delta_s)
            assert v.admit_s - h.admit_s >= beta + 0.5 - 1e-9
        last[v.direction] = v


def test_the_paper_default_has_delays_reported_with_their_sizes():
    sc = paper_default()
    delayed = sc.delayed()
    assert delayed, "700 veh/h per lane with 20 CAVs needs some insertion delays"
    for vid, d in delayed:
        v = sc.vehicle(vid)
        assert d == pytest.approx(v.admit_s - v.arrival_s) and d > 0
    # a delayed CAV is admitted exactly at the earliest time the rule allows
    for vid, _ in delayed:
        v = sc.vehicle(vid)
        lane = [u for u in sc.vehicles if u.direction == v.direction and u.admit_s < v.admit_s]
        near = [u for u in sc.vehicles if u is not v and abs(u.admit_s - v.admit_s) < 2e-3]
        if lane and not near:
            h = lane[-1]
            need = entry_gap_s(v.v0_mps, h.v0_mps, ROAD, BODY.mass_kg)
            assert v.admit_s == pytest.approx(h.admit_s + need)


def test_fast_follower_behind_slow_leader_waits_longer():
    fast_behind_slow = entry_gap_s(15.0, 1.0, ROAD, BODY.mass_kg)
    slow_behind_fast = entry_gap_s(1.0, 15.0, ROAD, BODY.mass_kg)
    assert slow_behind_fast == pytest.approx(ROAD.t_delta_s + 0.5)
    fit = velocity_upper_fit(BODY.mass_kg, ROAD.v_min_mps, ROAD.v_max_mps)
    assert fast_behind_slow == pytest.approx((fit(0.5 * 1200 * 15**2) - 1.0) / 6.5 + 0.5)


def test_equal_arrivals_are_split_by_one_millisecond():
    sc = from_vehicles([
        {"arrival_s": 1.0, "v0_mps": 10.0, "direction": "N", "vtype": "cv"},
        {"arrival_s": 1.0, "v0_mps": 10.0, "direction": "E", "vtype": "cv"},
        {"arrival_s": 1.0, "v0_mps": 10.0, "direction": "S", "vtype": "cv"},
    ])
    assert [v.admit_s for v in sc.vehicles] == pytest.approx([1.0, 1.001, 1.002])
    assert [v.direction for v in sc.vehicles] == ["N", "E", "S"]  # ties keep the given order


def test_strict_generated_traffic_that_breaks_the_assumptions_is_rejected():
    with pytest.raises(ConfigError, match="Assumption 3"):
        generate(20, 700, seed=1, entry_rule="strict")
    # sparse enough traffic passes unchanged
    sc = generate(3, 10, seed=1, entry_rule="strict")
    assert sc.delayed() == []


# ----------------------------------------------------------------------------- TOML

EXPLICIT = """\
seed = 5
entry_rule = "{rule}"

[[vehicle]]
vid = "a"
arrival_s = 0.0
v0_mps = 2.0
direction = "N"
vtype = "shev"

[[vehicle]]
vid = "b"
arrival_s = 0.8
v0_mps = 14.0
direction = "N"
vtype = "bev"

[[vehicle]]
vid = "c"
arrival_s = 0.5
v0_mps = 8.0
direction = "E"
vtype = "cv"

[params.road]
t_delta_s = 1.0
"""


def test_explicit_list_is_admitted_by_the_delay_rule(tmp_path):
    sc = load_toml(write(tmp_path, EXPLICIT.format(rule="delay")))
    assert [v.vid for v in sc.vehicles] == ["a", "c", "b"]
    assert sc.source == "explicit" and sc.seed == 5 and sc.fleet == "mixed"
    assert sc.param_overrides == {"road": {"t_delta_s": 1.0}}
    b = sc.vehicle("b")
    need = entry_gap_s(14.0, 2.0, ROAD, BODY.mass_kg)
    assert b.admit_s == pytest.approx(need) and b.v0_mps == 14.0
    assert sc.delayed() == [("b", pytest.approx(need - 0.8))]


def test_strict_rule_names_the_offending_vehicles(tmp_path):
    path = write(tmp_path, EXPLICIT.format(rule="strict"))
    with pytest.raises(ConfigError) as err:
        load_toml(path)
    msg = str(err.value)
    assert "b" in msg and "a" in msg and "Assumption 3" in msg and str(path) in msg


def test_strict_rule_reports_assumption_2(tmp_path):
    path = write(tmp_path, """\
        entry_rule = "strict"
        [[vehicle]]
        arrival_s = 3.0
        v0_mps = 5.0
        direction = "N"
        vtype = "cv"
        [[vehicle]]
        arrival_s = 3.0002
        v0_mps = 5.0
        direction = "W"
        vtype = "cv"
        """)
    with pytest.raises(ConfigError, match=r"v02: Assumption 2.*v01"):
        load_toml(path)


def test_toml_round_trip_of_a_generated_scenario(tmp_path):
    sc = generate(25, 700, seed=3, fleet="mixed")
    path = tmp_path / "dump.toml"
    path.write_text(dump_toml(sc))
    back = load_toml(path)
    assert back.vehicles == sc.vehicles
    assert (back.seed, back.rate_veh_h_lane, back.fleet, back.entry_rule, back.entry_margin_s) == \
        (sc.seed, sc.rate_veh_h_lane, sc.fleet, sc.entry_rule, sc.entry_margin_s)


def test_toml_round_trip_keeps_params_and_single_type_fleet(tmp_path):
    sc = from_vehicles([{"arrival_s": 0.25, "v0_mps": 3.5, "direction": "S"}], fleet="bev",
                       param_overrides={"road": {"t_delta_s": 1.5},
                                        "solver": {"braking_bound": "paper"}})
    path = tmp_path / "one.toml"
    path.write_text(dump_toml(sc))
    back = load_toml(path)
    assert back.vehicles == sc.vehicles and back.fleet == "bev"
    assert back.param_overrides == sc.param_overrides


def test_generated_from_toml_keys(tmp_path):
    path = write(tmp_path, """\
        seed = 2
        rate_veh_h_lane = 500
        fleet = "cv"
        n_vehicles = 12
        entry_margin_s = 0.25
        """)
    sc = load_toml(path)
    assert sc == generate(12, 500, seed=2, fleet="cv", entry_margin_s=0.25)


def test_params_table_shapes_the_traffic(tmp_path):
    path = write(tmp_path, """\
        n_vehicles = 50
        [params.road]
        v_max_mps = 12.0
        v_exit_mps = 10.0
        """)
    sc = load_toml(path)
    assert max(v.v0_mps for v in sc.vehicles) <= 12.0
    assert Params.from_dict(sc.param_overrides).road.v_max_mps == 12.0
    # an explicit road wins over the file's
    sc15 = load_toml(path, road=ROAD, body=BODY)
    assert max(v.v0_mps for v in sc15.vehicles) > 12.0


def test_example_file_loads():
    import pathlib
    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "scenario.toml"
    sc = load_toml(path)
    assert len(sc) >= 1


@pytest.mark.parametrize("text, key", [
    ("seeed = 1\n", "seeed"),
    ('[[vehicle]]\narrival_s = 0.0\nv0_mps = 5.0\ndirection = "N"\nvtype = "cv"\nspeed = 3\n',
     "speed"),
    ("[params.road]\nt_delta = 1.0\n", "t_delta"),
])
def test_unknown_key_names_key_and_file(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(UnknownKeyError) as err:
        load_toml(path)
    assert key in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize("vehicle, match", [
    ('arrival_s = 0.0\nv0_mps = 16.0\ndirection = "N"\nvtype = "cv"', "outside"),
    ('arrival_s = 0.0\nv0_mps = 0.05\ndirection = "N"\nvtype = "cv"', "outside"),
    ('arrival_s = 0.0\nv0_mps = 5.0\ndirection = "X"\nvtype = "cv"', "direction"),
    ('arrival_s = 0.0\nv0_mps = 5.0\ndirection = "N"\nvtype = "truck"', "vtype"),
    ('arrival_s = -1.0\nv0_mps = 5.0\ndirection = "N"\nvtype = "cv"', "arrival_s"),
    ('arrival_s = 0.0\nv0_mps = "fast"\ndirection = "N"\nvtype = "cv"', "v0_mps"),
    ('v0_mps = 5.0\ndirection = "N"\nvtype = "cv"', "arrival_s"),
    ('arrival_s = 0.0\nv0_mps = 5.0\ndirection = "N"', "vtype"),
])
def test_bad_vehicle_values(tmp_path, vehicle, match):
    path = write(tmp_path, "[[vehicle]]\n" + vehicle + "\n")
    with pytest.raises(ConfigError, match=match) as err:
        load_toml(path)
    assert str(path) in str(err.value)


def test_duplicate_vid_and_partial_vids(tmp_path):
    v = '[[vehicle]]\n{vid}arrival_s = {t}\nv0_mps = 5.0\ndirection = "N"\nvtype = "cv"\n'
    dup = write(tmp_path, v.format(vid='vid = "x"\n', t=0.0) + v.format(vid='vid = "x"\n', t=9.0))
    with pytest.raises(ConfigError, match="duplicate"):
        load_toml(dup)
    partial = write(tmp_path, v.format(vid='vid = "x"\n', t=0.0) + v.format(vid="", t=9.0),
                    "p.toml")
    with pytest.raises(ConfigError, match="every vehicle"):
        load_toml(partial)


@pytest.mark.parametrize("text, match", [
    ('fleet = "trucks"\n', "fleet"),
    ('entry_rule = "reject"\n', "entry_rule"),
    ("n_vehicles = 0\n", "n_vehicles"),
    ("rate_veh_h_lane = -3\n", "rate_veh_h_lane"),
    ("seed = 1.5\n", "seed"),
    ('n_vehicles = 2\n[[vehicle]]\narrival_s = 0.0\nv0_mps = 5.0\ndirection = "N"\nvtype = "cv"\n',
     "n_vehicles"),
    ('fleet = "cv"\n[[vehicle]]\narrival_s = 0.0\nv0_mps = 5.0\ndirection = "N"\nvtype = "bev"\n',
     "fleet"),
    ("this is = not toml [", "TOML"),
])
def test_bad_top_level_values(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_toml(write(tmp_path, text))


def test_missing_file():
    with pytest.raises(ConfigError, match="not found"):
        load_toml("/nonexistent/scenario.toml")


# ----------------------------------------------------------------------------- dict form

def test_dict_round_trip_through_json():
    sc = from_vehicles([{"arrival_s": 0.0, "v0_mps": 5.0, "direction": "W", "vtype": "cv"},
                        {"arrival_s": 0.1, "v0_mps": 15.0, "direction": "W", "vtype": "shev"}],
                       param_overrides={"road": {"t_delta_s": 1.2}})
    back = Scenario.from_dict(json.loads(sc.to_json()))
    assert back == sc and back.param_overrides == sc.param_overrides
    gen = paper_default()
    assert Scenario.from_dict(json.loads(json.dumps(gen.to_dict()))) == gen


def test_from_dict_rejects_unknown_keys_and_bad_specs():
    d = paper_default().to_dict()
    with pytest.raises(UnknownKeyError, match="extra"):
        Scenario.from_dict({**d, "extra": 1})
    d2 = json.loads(json.dumps(d))
    d2["vehicles"][0]["colour"] = "red"
    with pytest.raises(UnknownKeyError, match="colour"):
        Scenario.from_dict(d2)
    d3 = json.loads(json.dumps(d))
    d3["vehicles"][1]["vid"] = d3["vehicles"][0]["vid"]
    with pytest.raises(ConfigError, match="duplicate"):
        Scenario.from_dict(d3)
    with pytest.raises(ConfigError, match="schema"):
        Scenario.from_dict({**d, "schema": 99})


def test_vehicle_spec_validation():
    v = VehicleSpec("v01", "cv", "N", 1.0, 5.0, 1.5)
    assert v.delay_s == pytest.approx(0.5)
    with pytest.raises(ConfigError):
        VehicleSpec("v01", "cv", "N", 1.0, 5.0, 0.5)  # admitted before it arrives
    with pytest.raises(ConfigError):
        VehicleSpec("v/1", "cv", "N", 1.0, 5.0, 1.0)  # not usable in a key expression
    with pytest.raises(ConfigError):
        Scenario(seed=1, rate_veh_h_lane=700, fleet="mixed",
                 vehicles=(VehicleSpec("b", "cv", "N", 0, 5, 2.0),
                           VehicleSpec("a", "cv", "S", 0, 5, 1.0)))


def test_dump_toml_of_a_value_toml_cannot_hold_is_a_config_error():
    sc = from_vehicles([{"arrival_s": 0.25, "v0_mps": 3.5, "direction": "S"}], fleet="bev",
                       param_overrides={"road": {"t_delta_s": None}})
    with pytest.raises(ConfigError, match="TOML"):
        dump_toml(sc)


def test_duration_samples_every_arrival_before_it_and_extends_the_shorter_run() -> None:
    from signalfree.common.scenario import arrivals_within

    for duration, rate, seed in ((600.0, 700.0, 1), (90.0, 300.0, 4), (3600.0, 700.0, 2)):
        n = arrivals_within(duration, rate, seed)
        sc = generate(rate_veh_h_lane=rate, seed=seed, duration_s=duration)
        arrivals = sorted(v.arrival_s for v in sc.vehicles)
        assert len(arrivals) == n and arrivals[0] == 0.0 and arrivals[-1] < duration
        longer = sorted(v.arrival_s for v in generate(n + 1, rate, seed).vehicles)
        assert longer[:n] == arrivals and longer[n] >= duration  # none left out
        assert abs(n - 4 * rate * duration / 3600) < 5 * (4 * rate * duration / 3600) ** 0.5
    assert arrivals_within(1e-9, 700.0) == 1  # the first arrival is at t = 0
    for bad in (0.0, -5.0, float("inf"), True):
        with pytest.raises(ConfigError):
            arrivals_within(bad, 700.0)
