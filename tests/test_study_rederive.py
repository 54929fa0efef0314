"""The committed report's claims table is re-derived from its ``study.json`` by the report's
own code (``launch/study/rederive.py``), and a hand edit of either file is caught.

No run is made: the stored curves are aggregated again, so the whole module takes about a
second.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from signalfree.common.errors import ConfigError
from signalfree.launch.study import rederive

REPORT = Path(__file__).resolve().parents[1] / "docs" / "study-report"


@pytest.fixture
def copy(tmp_path) -> Path:
    for name in ("study.json", "report.md"):
        shutil.copy(REPORT / name, tmp_path / name)
    return tmp_path


def test_every_number_of_the_committed_claims_table_is_rederived_from_study_json():
    assert rederive.differences(REPORT) == []
    table = rederive.table_in((REPORT / "report.md").read_text(encoding="utf-8"))
    assert len(table) == 2 + 6  # header, rule, six claims: the comparison saw every row


def test_a_hand_edited_gap_in_study_json_is_caught(copy):
    data = json.loads((copy / "study.json").read_text(encoding="utf-8"))
    # the sHEV's SOC-corrected Oct 2022 cost at its fastest point, where the gap claims read
    point = min(data["tradeoff"]["curves"]["shev"], key=lambda p: p["mean_control_zone_s"])
    point["cost"]["2022-10"]["soc"] *= 1.05
    (copy / "study.json").write_text(json.dumps(data), encoding="utf-8")
    found = rederive.differences(copy)
    assert found and any("numbers" in d for d in found), found


def test_a_hand_edited_number_in_report_md_is_caught(copy):
    text = (copy / "report.md").read_text(encoding="utf-8")
    table = rederive.table_in(text)
    row = table[3]  # the first gap claim
    cells = row.split(" | ")
    edited = cells[2].replace("gap ", "gap 1", 1)  # "gap 34 %" -> "gap 134 %"
    assert edited != cells[2]
    (copy / "report.md").write_text(text.replace(row, row.replace(cells[2], edited)),
                                    encoding="utf-8")
    found = rederive.differences(copy)
    assert len(found) == 1 and "row 2, column 3" in found[0], found


def test_a_study_json_without_its_setup_parameters_is_refused(copy):
    data = json.loads((copy / "study.json").read_text(encoding="utf-8"))
    del data["setup"]["params"]
    (copy / "study.json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ConfigError, match="lacks params"):
        rederive.differences(copy)
