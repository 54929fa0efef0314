"""Trip costs checked by hand, the SOC correction, negative trips and the price-ratio property."""

from __future__ import annotations

import math

import pytest

from signalfree.launch.analysis.cost import (
    CostModel,
    FleetCost,
    TripCost,
    fleet_mean_cost,
    mean_cost_gap,
    shev_bev_ratio_factor,
    shev_energy_per_soc_j,
    trip_cost,
)
from signalfree.common.errors import ConfigError, UnknownKeyError
from signalfree.common.params import ShevParams
from signalfree.launch.analysis.prices import OCT_2021, OCT_2022, Q4_2021, PricePoint, price

M = CostModel()
OCT22 = price(OCT_2022)
OCT21 = price(OCT_2021)


def test_defaults_are_the_documented_ones():
    assert (M.petrol_density_kg_per_l, M.charging_efficiency, M.shev_soc_value) == (
        0.745, 0.90, "fuel")
    assert M.shev_marginal_fuel_g_per_kj == ShevParams().fuel_g_per_kj  # α_PS, one value
    assert shev_energy_per_soc_j() == 300.0 * 17960.0
    assert CostModel.from_dict(M.to_dict()) == M


def test_cv_cost_by_hand():
    # 14.9 g / 745 g/L = 0.02 L; 0.02 L × 163.62 p/L = 3.2724 p
    c = trip_cost("cv", 14.9, 0.0, None, None, OCT22, M)
    assert c.pence_fuel == pytest.approx(3.2724)
    assert (c.pence_elec, c.pence_soc_correction) == (0.0, 0.0)
    assert c.pence_total == c.pence_total_soc_corrected == pytest.approx(3.2724)
    assert (c.negative, c.vtype, c.period) == (False, "cv", OCT_2022)


def test_bev_cost_by_hand():
    # 324 kJ at the terminals / 0.9 = 360 kJ = 0.1 kWh = 1e-4 MWh; × 372.27 GBP/MWh = 0.037227 GBP
    c = trip_cost("bev", 0.0, 324e3, 0.6, 0.59, OCT22, M)
    assert c.pence_elec == pytest.approx(3.7227)
    assert c.pence_fuel == 0.0 and c.pence_total == pytest.approx(3.7227)
    assert c.pence_total_soc_corrected == c.pence_total  # the BEV's grid energy already restores it
    assert not c.negative


def test_negative_bev_trip_is_reported_not_clipped():
    c = trip_cost("bev", 0.0, -32.4e3, 0.6, 0.6001, OCT22, M)
    assert c.pence_elec == pytest.approx(-0.37227)
    assert c.pence_total < 0 and c.negative


def test_shev_cost_and_soc_correction_by_hand():
    # plain: 7.45 g = 0.01 L → 1.6362 p
    # SOC 0.60 → 0.59: deficit 0.01 × 300 V × 17 960 A·s = 53 880 J of stored energy;
    # fuel to restore = 0.059 g/kJ × 53.88 kJ / 0.97 = 3.27724 g → / 745 g/L × 163.62 p/L
    c = trip_cost("shev", 7.45, 12345.0, 0.60, 0.59, OCT22, M)
    assert c.pence_fuel == pytest.approx(1.6362)
    assert c.pence_elec == 0.0 and c.pence_total == pytest.approx(1.6362)
    restore_g = 0.059 * 53.88 / 0.97
    assert c.pence_soc_correction == pytest.approx(restore_g / 745 * 163.62)
    assert c.pence_soc_correction == pytest.approx(0.71977, abs=1e-5)
    assert c.pence_total_soc_corrected == pytest.approx(1.6362 + 0.71977, abs=1e-5)


def test_soc_correction_sign_and_symmetry():
    fell = trip_cost("shev", 5.0, 0.0, 0.60, 0.58, OCT22, M)
    rose = trip_cost("shev", 5.0, 0.0, 0.60, 0.62, OCT22, M)
    flat = trip_cost("shev", 5.0, 0.0, 0.60, 0.60, OCT22, M)
    assert fell.pence_soc_correction > 0 > rose.pence_soc_correction
    assert fell.pence_soc_correction == pytest.approx(-rose.pence_soc_correction)
    assert flat.pence_soc_correction == 0.0
    assert fell.pence_total == rose.pence_total == flat.pence_total  # plain cost ignores SOC
    assert rose.pence_total_soc_corrected < flat.pence_total_soc_corrected
    # a large SOC rise can make the corrected cost negative; the plain total stays the flag
    big = trip_cost("shev", 0.5, 0.0, 0.40, 0.80, OCT22, M)
    assert big.pence_total_soc_corrected < 0 and not big.negative


def test_soc_correction_options():
    none = CostModel(shev_soc_value="none")
    c = trip_cost("shev", 5.0, 0.0, None, None, OCT22, none)
    assert c.pence_soc_correction == 0.0 and c.pence_total_soc_corrected == c.pence_total
    # the pack's energy per SOC can be given; the correction is linear in it
    a = trip_cost("shev", 5.0, 0.0, 0.6, 0.59, OCT22, M, shev_battery_energy_per_soc_j=5e6)
    b = trip_cost("shev", 5.0, 0.0, 0.6, 0.59, OCT22, M, shev_battery_energy_per_soc_j=10e6)
    assert b.pence_soc_correction == pytest.approx(2 * a.pence_soc_correction)
    # lower path efficiency → more fuel to restore the same SOC
    lossy_model = CostModel(shev_charge_path_efficiency=0.5)
    lossy = trip_cost("shev", 5.0, 0.0, 0.6, 0.59, OCT22, lossy_model)
    assert lossy.pence_soc_correction == pytest.approx(
        trip_cost("shev", 5.0, 0.0, 0.6, 0.59, OCT22, M).pence_soc_correction * 0.97 / 0.5)


def test_costs_scale_linearly_with_price():
    for vt, f, e in (("cv", 10.0, 0.0), ("shev", 10.0, 0.0), ("bev", 0.0, 1e6)):
        a, b = trip_cost(vt, f, e, 0.6, 0.59, OCT21, M), trip_cost(vt, f, e, 0.6, 0.59, OCT22, M)
        if vt == "bev":
            assert b.pence_total / a.pence_total == pytest.approx(372.27 / 226.59)
        else:
            assert b.pence_total / a.pence_total == pytest.approx(163.62 / 138.64)
            assert b.pence_total_soc_corrected / a.pence_total_soc_corrected == pytest.approx(
                163.62 / 138.64)


def _ratio(period_price: PricePoint, corrected: bool) -> float:
    s = trip_cost("shev", 7.45, 0.0, 0.6, 0.59, period_price, M)
    b = trip_cost("bev", 0.0, 324e3, 0.6, 0.59, period_price, M)
    return (s.pence_total_soc_corrected if corrected else s.pence_total) / b.pence_total


@pytest.mark.parametrize("corrected", [False, True])
def test_shev_bev_ratio_falls_by_0718_from_oct21_to_oct22(corrected):
    factor = _ratio(OCT22, corrected) / _ratio(OCT21, corrected)
    assert factor == pytest.approx((163.62 / 372.27) / (138.64 / 226.59))
    assert round(factor, 3) == 0.718
    assert shev_bev_ratio_factor(OCT21, OCT22) == pytest.approx(factor)


def test_ratio_factor_from_derived_q4_is_114_over_152():
    q4 = price(Q4_2021)
    assert shev_bev_ratio_factor(q4, OCT22) == pytest.approx(1.14 / 1.52, abs=1e-3)
    assert _ratio(OCT22, True) / _ratio(q4, True) == pytest.approx(0.75, abs=1e-3)


def test_the_two_gap_claims_cannot_both_hold():
    f21 = shev_bev_ratio_factor(OCT21, OCT22)
    fq4 = shev_bev_ratio_factor(price(Q4_2021), OCT22)
    assert round(100 * (1.0 / f21 - 1)) == 39  # 0 % in Oct 2022 → 39 % in Oct 2021 (paper: 53)
    assert round(100 * (1.3 / fq4 - 1)) == 73  # 30 % in Oct 2022 → 73 % in 2021 Q4 (paper: 83)
    assert round(100 * (1.53 * f21 - 1)) == 10  # the paper's 53 % → 10 % in Oct 2022, not 0
    assert round(100 * (1.83 * fq4 - 1)) == 37  # the paper's 83 % → 37 % in Oct 2022, not 30


def test_missing_prices_refuse_to_price():
    q2, q3 = price("2022-Q2"), price("2022-Q3")
    assert trip_cost("shev", 5.0, 0.0, 0.6, 0.6, q2, M).pence_total > 0  # Q2 has petrol
    with pytest.raises(ConfigError, match="'2022-Q2' has no electricity price"):
        trip_cost("bev", 0.0, 1e5, 0.6, 0.6, q2, M)
    with pytest.raises(ConfigError, match="'2022-Q3' has no petrol price"):
        trip_cost("cv", 5.0, 0.0, None, None, q3, M)
    with pytest.raises(ConfigError, match="needs|need"):
        shev_bev_ratio_factor(q2, OCT22)


@pytest.mark.parametrize("args, match", [
    (("ev", 1.0, 0.0, 0.6, 0.6), "unknown vehicle type"),
    (("cv", -1.0, 0.0, None, None), "fuel_g must be >= 0"),
    (("cv", math.nan, 0.0, None, None), "fuel_g must be a finite"),
    (("cv", 1.0, 5.0, None, None), "no traction battery"),
    (("bev", 1.0, 5.0, 0.6, 0.6), "burns no fuel"),
    (("bev", 0.0, math.inf, 0.6, 0.6), "elec_J must be a finite"),
    (("shev", 1.0, 0.0, None, 0.6), "soc_start must be a finite"),
    (("shev", 1.0, 0.0, 0.6, 1.2), r"soc_end must lie in \[0, 1\]"),
])
def test_bad_inputs(args, match):
    with pytest.raises(ConfigError, match=match):
        trip_cost(*args, price=OCT22, model=M)


@pytest.mark.parametrize("kw, match", [
    ({"charging_efficiency": 1.2}, "charging_efficiency must lie in"),
    ({"charging_efficiency": 0.0}, "charging_efficiency must be a positive"),
    ({"petrol_density_kg_per_l": -0.7}, "petrol_density_kg_per_l"),
    ({"shev_soc_value": "battery"}, "shev_soc_value must be one of"),
])
def test_bad_cost_model(kw, match):
    with pytest.raises(ConfigError, match=match):
        CostModel(**kw)


def test_cost_model_from_dict_rejects_unknown_keys():
    with pytest.raises(UnknownKeyError):
        CostModel.from_dict({"fuel_price": 1.0})
    assert CostModel.from_dict({"charging_efficiency": 1}).charging_efficiency == 1.0


def _tc(vtype: str, pence: float, period: str = OCT_2022) -> TripCost:
    return TripCost(pence, 0.0, pence, 0.0, pence, pence < 0, vtype, period)


def test_fleet_mean_cost_by_hand():
    rows = [_tc("bev", 1.0), _tc("bev", 2.0), _tc("bev", 3.0), _tc("shev", 4.0), _tc("cv", 9.0),
            _tc("cv", -1.0)]
    fleet = fleet_mean_cost(rows)
    assert list(fleet) == ["shev", "cv", "bev"]
    assert fleet["bev"] == FleetCost("bev", 3, 2.0, 1.0, 0)
    assert fleet["cv"].mean_pence == 4.0 and fleet["cv"].n_negative == 1
    assert fleet["cv"].std_pence == pytest.approx(math.sqrt(50))
    assert fleet["shev"].n == 1 and math.isnan(fleet["shev"].std_pence)
    assert mean_cost_gap(fleet, "shev", "bev") == pytest.approx(1.0)


def test_fleet_mean_cost_accepts_mappings_and_a_field():
    rows = [{"vtype": "shev", "pence_total": 1.0, "pence_total_soc_corrected": 2.0},
            {"vtype": "shev", "pence_total": 3.0, "pence_total_soc_corrected": 4.0}]
    assert fleet_mean_cost(rows)["shev"].mean_pence == 2.0
    assert fleet_mean_cost(rows, "pence_total_soc_corrected")["shev"].mean_pence == 3.0


def test_fleet_mean_cost_refuses_mixed_periods_and_bad_rows():
    with pytest.raises(ConfigError, match="mix periods"):
        fleet_mean_cost([_tc("bev", 1.0, OCT_2021), _tc("bev", 1.0, OCT_2022)])
    with pytest.raises(ConfigError, match="unknown vehicle type"):
        fleet_mean_cost([{"vtype": "tram", "pence_total": 1.0}])
    with pytest.raises(ConfigError, match="no 'pence_total'"):
        fleet_mean_cost([{"vtype": "cv"}])
    with pytest.raises(ConfigError, match="no 'bev' trips"):
        mean_cost_gap(fleet_mean_cost([_tc("shev", 1.0)]))
