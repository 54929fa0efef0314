"""The packaged price series: provenance, the paper's values, the derived 2021 Q4, bad files."""

from __future__ import annotations

from importlib import resources

import pytest

from signalfree.common.errors import ConfigError
from signalfree.launch.analysis.prices import (
    COLUMNS,
    KINDS,
    OCT_2021,
    OCT_2022,
    PAPER_PERIODS,
    Q4_2021,
    PricePoint,
    load_prices,
    parse_prices,
    price,
)

HEADER = ",".join(COLUMNS)


def test_packaged_csv_is_found_by_importlib_resources():
    res = resources.files("signalfree.launch.analysis").joinpath("data/prices.csv")
    assert res.is_file()
    assert res.read_text(encoding="utf-8").splitlines()[0] == HEADER


def test_loads_in_chronological_order_with_provenance():
    pts = load_prices()
    assert [p.period for p in pts] == [OCT_2021, Q4_2021, "2022-Q1", "2022-Q2", "2022-Q3",
                                       OCT_2022]
    for p in pts:
        assert isinstance(p, PricePoint)
        assert p.kind in KINDS
        assert len(p.source) > 40 and p.label


def test_paper_rows_exact():
    a, b = price(OCT_2021), price(OCT_2022)
    assert (a.kind, a.label, a.petrol_p_per_l, a.electricity_gbp_per_mwh) == (
        "paper", "Oct 2021", 138.64, 226.59)
    assert (b.kind, b.label, b.petrol_p_per_l, b.electricity_gbp_per_mwh) == (
        "paper", "Oct 2022", 163.62, 372.27)
    assert PAPER_PERIODS == (OCT_2021, OCT_2022)
    for p in (a, b):
        assert "weekly-road-fuel-prices" in p.source and "tradingeconomics" in p.source
    # the paper's own rounded 12-month rises (Section 1): +18 % petrol, +64 % electricity
    assert round(100 * (b.petrol_p_per_l / a.petrol_p_per_l - 1)) == 18
    assert round(100 * (b.electricity_gbp_per_mwh / a.electricity_gbp_per_mwh - 1)) == 64
    assert [p.period for p in load_prices() if p.is_paper] == list(PAPER_PERIODS)


def test_derived_q4_matches_the_papers_percentages():
    q4, oct22 = price(Q4_2021), price(OCT_2022)
    assert q4.kind == "derived"
    assert q4.petrol_p_per_l == pytest.approx(oct22.petrol_p_per_l / 1.14, abs=0.05)
    assert q4.electricity_gbp_per_mwh == pytest.approx(oct22.electricity_gbp_per_mwh / 1.52,
                                                       abs=0.05)
    assert q4.petrol_p_per_l == pytest.approx(143.5, abs=0.05)
    assert q4.electricity_gbp_per_mwh == pytest.approx(244.9, abs=0.05)
    assert "14 %" in q4.source and "52 %" in q4.source


def test_approximation_rows_labelled_sourced_and_never_filled_in():
    approx = [p for p in load_prices() if p.kind == "approximation"]
    assert [p.period for p in approx] == ["2022-Q1", "2022-Q2", "2022-Q3"]
    for p in approx:
        assert p.label == p.period.replace("-", " ")
        assert "not from the paper" in p.source.lower() or "no defensible" in p.source.lower()
    q1, q2, q3 = approx
    # petrol Q1: the mean of the two press figures the source names
    assert q1.petrol_p_per_l == pytest.approx((146.45 + 163.3) / 2, abs=0.05)
    assert "146.45" in q1.source and "163.3" in q1.source
    # electricity Q1: the EnAppSys day-ahead figure, flagged as another series
    assert q1.electricity_gbp_per_mwh == pytest.approx(200.8)
    assert "DIFFERENT SERIES" in q1.source
    assert q2.petrol_p_per_l == pytest.approx((163 + 185) / 2)
    assert q2.electricity_gbp_per_mwh is None and "left empty" in q2.source
    assert q3.petrol_p_per_l is None and q3.electricity_gbp_per_mwh is None
    assert q3.petrol_to_electricity is None


def test_price_unknown_period():
    with pytest.raises(ConfigError, match="no price for period '2023-01'"):
        price("2023-01")


def test_load_from_path(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text(HEADER + "\nX,x,100,200,approximation,made up for a test\n", encoding="utf-8")
    (p,) = load_prices(f)
    assert p.petrol_to_electricity == 0.5
    assert price("X", [p]) is p


@pytest.mark.parametrize("body, match", [
    ("period,label,petrol_p_per_l,kind,source\nA,a,1,paper,s\n",
     r"line 1: missing column\(s\) electricity_gbp_per_mwh"),
    (HEADER + "\nA,a,1,2,paper,s\nB,b,abc,2,paper,s\n", r"line 3: petrol_p_per_l must be a number"),
    (HEADER + "\nA,a,1,-2,paper,s\n", r"line 2: electricity_gbp_per_mwh must be a positive"),
    (HEADER + "\nA,a,1,nan,paper,s\n", r"line 2: electricity_gbp_per_mwh must be a positive"),
    (HEADER + "\nA,a,1,2,guess,s\n", r"line 2: unknown kind 'guess'"),
    (HEADER + "\nA,a,1,2,paper,\n", r"line 2: empty source"),
    (HEADER + "\nA,a,,2,derived,s\n", r"line 2: a 'derived' row needs both prices"),
    (HEADER + "\nA,a,1,2,paper,s\nA,a,1,2,paper,s\n", r"line 3: period 'A' repeats line 2"),
    (HEADER + "\nA,a,1,2,paper\n", r"line 2: expected 6 fields"),
    (HEADER + "\nA,a,1,2,paper,s,extra\n", r"line 2: expected 6 fields"),
    ("", r"empty file"),
])
def test_bad_csv_raises_config_error_naming_file_and_row(tmp_path, body, match):
    f = tmp_path / "bad.csv"
    f.write_text(body, encoding="utf-8")
    with pytest.raises(ConfigError, match=match) as e:
        load_prices(f)
    assert "bad.csv" in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_prices(tmp_path / "nope.csv")


def test_parse_prices_names_the_source():
    with pytest.raises(ConfigError, match="^mine, line 2"):
        parse_prices(HEADER + "\nA,a,x,2,paper,s\n", "mine")
