"""The safety verdict on applied trajectories (launch/analysis/safety.py), on hand-made trajectories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from signalfree.common.params import RoadParams
from signalfree.launch.analysis.safety import Trajectory, check

ROAD = RoadParams()  # L = 150, S = 10, ds = 2: entry k = 75, exit k = 80; t_delta = 1 s
K = np.arange(ROAD.exit_step + 1)
SOC = {"shev": (0.4, 0.8), "bev": (0.1, 0.95)}


def times_from_speeds(t0: float, v: np.ndarray) -> np.ndarray:
    """Kinematically consistent times: trapezoid in space (constant acceleration per step)."""
    return t0 + np.concatenate(([0.0], np.cumsum(2 * ROAD.ds_m / (v[:-1] + v[1:]))))


def traj(vid, order, direction, t0, v=10.0, vtype="shev", soc=0.6, **changes) -> Trajectory:
    speeds = np.full(K.size, float(v)) if np.isscalar(v) else np.asarray(v, dtype=float)
    fields = dict(vid=vid, order=order, direction=direction, vtype=vtype, k=K,
                  t_s=times_from_speeds(t0, speeds), v_mps=speeds,
                  soc=None if vtype == "cv" else np.full(K.size, soc))
    fields.update(changes)
    return Trajectory(**fields)


def clean_set() -> list[Trajectory]:
    # At 10 m/s: t(L) = t0 + 15, t(L+S) = t0 + 16.
    return [traj("v01", 1, "N", 0.0), traj("v02", 2, "N", 1.5, vtype="cv"),
            traj("v03", 3, "E", 2.6, vtype="bev"), traj("v04", 4, "S", 3.7),
            traj("v05", 5, "S", 5.0, vtype="cv")]


def kinds(findings):
    return sorted(f.kind for f in findings)


def only(findings, kind):
    out = [f for f in findings if f.kind == kind]
    assert len(out) == 1, findings
    return out[0]


def test_clean_set_passes_with_no_warnings():
    v = check(clean_set(), ROAD, soc_bounds=SOC)
    assert v.ok and v.violations == [] and v.warnings == []
    assert v.summary().startswith("SAFE")
    assert v.to_dict()["ok"] is True and v.n_vehicles == 5


def test_rear_end_violation_at_the_worst_position():
    h = traj("v01", 1, "N", 0.0)
    t = h.t_s + 1.5
    t[40] = h.t_s[40] + 0.7
    t[41] = h.t_s[41] + 0.9
    i = traj("v02", 2, "N", 0.0, t_s=t)
    v = check([h, i], ROAD, warnings=False)
    f = only(v.violations, "rear_end")
    assert (f.vid, f.other_vid, f.k, f.position_m) == ("v02", "v01", 40, 80.0)
    assert f.margin == pytest.approx(-0.3)
    assert "2 positions" in f.message
    assert v.warnings == [] and not v.ok


def test_rear_end_checks_only_consecutive_lane_pairs_but_catches_overtaking():
    a, b, c = traj("v01", 1, "W", 0.0), traj("v02", 2, "W", 1.2), traj("v03", 3, "W", 2.4)
    assert check([a, b, c], ROAD).ok  # a-c is 2.4 s, b-c 1.2 s
    b_over = traj("v02", 2, "W", 3.0)  # overtaken by v03 behind it
    v = check([a, b_over, c], ROAD, warnings=False)
    f = only(v.violations, "rear_end")
    assert (f.vid, f.other_vid) == ("v03", "v02") and f.margin == pytest.approx(-1.6)
    assert "order" in kinds(v.violations)  # v03 enters before v02


def test_lateral_overlap_with_a_non_consecutive_perpendicular_pair():
    # v01 (N) crawls through the merging zone at 2 m/s: [15, 20] s.
    speeds = np.where(K >= ROAD.entry_step, 2.0, 10.0)
    speeds[ROAD.entry_step] = 10.0
    n1 = traj("v01", 1, "N", 0.0, v=speeds)
    s2 = traj("v02", 2, "S", 1.0)      # opposite: no lateral conflict, [16, 17]
    e3 = traj("v03", 3, "E", 3.0)      # perpendicular to v01: [18, 19] inside [15, ~19.7]
    v = check([n1, s2, e3], ROAD, warnings=False)
    lat = [f for f in v.violations if f.kind == "lateral"]
    pairs = {(f.vid, f.other_vid) for f in lat}
    assert ("v03", "v01") in pairs and ("v03", "v02") not in pairs
    f = next(f for f in lat if f.other_vid == "v01")
    t_out = n1.time_at(ROAD.exit_step)
    assert f.k == ROAD.entry_step and f.position_m == 150.0
    assert f.margin == pytest.approx(18.0 - t_out)


def test_lateral_overlap_consecutive():
    n2 = traj("v02", 2, "N", 1.5)          # [16.5, 17.5]
    e3 = traj("v03", 3, "E", 1.9)          # [16.9, 17.9]
    v = check([traj("v01", 1, "N", 0.0), n2, e3], ROAD)
    f = only(v.violations, "lateral")
    assert (f.vid, f.other_vid) == ("v03", "v02") and f.margin == pytest.approx(-0.6)


def test_order_violation_for_every_pair():
    # v03 (S) enters at 14.5 s, before v01 (N, 15 s) and v02 (N, 16.2 s): two pairs.
    a = traj("v01", 1, "N", 0.0)
    b = traj("v02", 2, "N", 1.2)
    c = traj("v03", 3, "S", -0.5)
    v = check([a, b, c], ROAD, warnings=False)
    orders = [f for f in v.violations if f.kind == "order"]
    assert {(f.vid, f.other_vid) for f in orders} == {("v03", "v01"), ("v03", "v02")}
    f = next(f for f in orders if f.other_vid == "v01")
    assert f.k == ROAD.entry_step and f.margin == pytest.approx(-0.5)


def test_non_finite_samples_are_a_violation():
    bad = traj("v01", 1, "N", 0.0)
    t = bad.t_s.copy()
    t[30] = np.nan
    v = check([traj("v01", 1, "N", 0.0, t_s=t)], ROAD, warnings=False)
    f = only(v.violations, "non_finite")
    assert f.k == 30 and f.margin == -1.0
    json.dumps(v.to_dict(), allow_nan=False)  # the summary stays strict JSON


# ----------------------------------------------------------------------------- warnings

def test_speed_gap_warning():
    h = traj("v01", 1, "N", 0.0, v=5.0)
    i = traj("v02", 2, "N", 0.0, v=15.0, t_s=h.t_s + 1.2)  # t_δ holds, (15-5)/6.5 = 1.54 s not
    v = check([h, i], ROAD)
    assert v.ok
    f = only(v.warnings, "speed_gap")
    assert (f.vid, f.other_vid) == ("v02", "v01")
    assert f.margin == pytest.approx(1.2 - 10 / 6.5)


def test_opposite_exit_order_warning():
    speeds = np.where(K > ROAD.entry_step, 5.0, 10.0)  # v01 slows in the merging zone
    n1 = traj("v01", 1, "N", 0.0, v=speeds)
    s2 = traj("v02", 2, "S", 0.5)  # enters at 15.5 after v01 (15.0), leaves at 16.5
    v = check([n1, s2], ROAD)
    assert v.ok
    f = only(v.warnings, "opposite_order")
    assert (f.vid, f.other_vid, f.k) == ("v02", "v01", ROAD.exit_step)
    assert f.margin == pytest.approx(16.5 - n1.time_at(ROAD.exit_step))
    assert "exit_speed" in kinds(v.warnings)  # v01 leaves at 5 m/s


def test_speed_bounds_warning():
    speeds = np.full(K.size, 10.0)
    speeds[20:23] = [12.0, 15.6, 12.0]
    v = check([traj("v01", 1, "E", 0.0, v=speeds)], ROAD)
    f = only(v.warnings, "speed_bounds")
    assert f.k == 21 and f.margin == pytest.approx(-0.6)
    speeds[20:23] = [12.0, 15.0 + 1e-9, 12.0]  # within the tolerance
    assert "speed_bounds" not in kinds(check([traj("v01", 1, "E", 0.0, v=speeds)], ROAD).warnings)


def test_exit_speed_warning_and_tolerance():
    for v_end, warned in ((10.005, False), (10.02, True)):
        speeds = np.full(K.size, 10.0)
        speeds[-1] = v_end
        v = check([traj("v01", 1, "W", 0.0, v=speeds)], ROAD)
        assert ("exit_speed" in kinds(v.warnings)) is warned
    f = only(v.warnings, "exit_speed")
    assert f.k == ROAD.exit_step and f.margin == pytest.approx(0.01 - 0.02)


def test_soc_bounds_warning_only_with_bounds():
    soc = np.full(K.size, 0.6)
    soc[50] = 0.35
    tr = traj("v01", 1, "N", 0.0, soc=soc, vtype="shev")
    assert check([tr], ROAD).warnings == []
    f = only(check([tr], ROAD, soc_bounds=SOC).warnings, "soc_bounds")
    assert f.k == 50 and f.margin == pytest.approx(-0.05)


def test_time_step_warning():
    tr = traj("v01", 1, "N", 0.0)
    t = tr.t_s.copy()
    t[10:] += 0.01  # the step 9 -> 10 takes 0.21 s instead of 0.2 s
    v = check([traj("v01", 1, "N", 0.0, t_s=t)], ROAD)
    f = only(v.warnings, "time_step")
    assert f.k == 9 and f.margin == pytest.approx(1e-3 - 0.05)


def test_incomplete_and_missing_steps_warnings():
    full = traj("v01", 1, "N", 0.0)
    keep = K <= 60
    part = Trajectory("v01", 1, "N", "cv", K[keep], full.t_s[keep], full.v_mps[keep])
    f = only(check([part], ROAD).warnings, "incomplete")
    assert f.k == 60 and f.margin == pytest.approx(-40.0)
    holes = K != 30
    gappy = Trajectory("v01", 1, "N", "cv", K[holes], full.t_s[holes], full.v_mps[holes])
    v = check([gappy], ROAD)
    assert kinds(v.warnings) == ["missing_steps"]
    assert only(v.warnings, "missing_steps").k == 29


def test_incomplete_cav_in_the_merging_zone_still_blocks_perpendicular_traffic():
    full = traj("v01", 1, "N", 0.0)
    keep = K <= 78  # last record at k = 78, t = 15.6 s
    part = Trajectory("v01", 1, "N", "cv", K[keep], full.t_s[keep], full.v_mps[keep])
    e2 = traj("v02", 2, "E", 0.3)  # enters at 15.3
    v = check([part, e2], ROAD)
    f = only(v.violations, "lateral")
    assert f.margin == pytest.approx(15.3 - 15.6)


def test_warnings_false_skips_warnings_only():
    speeds = np.full(K.size, 10.0)
    speeds[-1] = 12.0
    v = check([traj("v01", 1, "N", 0.0, v=speeds)], ROAD, warnings=False)
    assert v.warnings == [] and v.ok


def test_bad_inputs():
    tr = traj("v01", 1, "N", 0.0)
    with pytest.raises(ValueError):
        Trajectory("v01", 1, "N", "cv", tr.k, tr.t_s[:-1], tr.v_mps)
    with pytest.raises(ValueError):
        Trajectory("v01", 1, "N", "cv", tr.k[::-1], tr.t_s, tr.v_mps)
    with pytest.raises(ValueError):
        Trajectory("v01", 1, "Q", "cv", tr.k, tr.t_s, tr.v_mps)
    with pytest.raises(ValueError):
        check([tr, traj("v01", 2, "S", 5.0)], ROAD)



def test_duplicate_crossing_order_is_a_violation_not_an_error():
    tr = traj("v01", 1, "N", 0.0)
    verdict = check([tr, traj("v02", 1, "S", 5.0)], ROAD)
    assert not verdict.ok
    dup = [f for f in verdict.violations if f.kind == "duplicate_order"]
    assert [(f.vid, f.other_vid) for f in dup] == [("v02", "v01")]  # v01 was first in time
    assert verdict.counts()["duplicate_order"] == 1


def test_trajectory_arrays_are_read_only_copies():
    t = np.arange(3, dtype=float)
    tr = Trajectory("v01", 1, "N", "cv", [0, 1, 2], t, [10.0, 10.0, 10.0])
    t[0] = 99.0
    assert tr.t_s[0] == 0.0
    with pytest.raises(ValueError):
        tr.t_s[0] = 1.0
