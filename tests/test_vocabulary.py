"""The shared vocabulary: one definition of each word, equal to the strings on the wire."""

from __future__ import annotations

from enum import StrEnum

import pytest

from signalfree.common import messages, params, scenario, vocabulary
from signalfree.launch.analysis import safety
from signalfree.common.vocabulary import (
    DIRECTIONS,
    PLAN_STATUSES,
    VEHICLE_TYPES,
    Direction,
    DropReason,
    EventName,
    PlanStatus,
    VehicleType,
)


def test_the_tuples_are_the_enums_values_as_plain_strings() -> None:
    assert DIRECTIONS == ("N", "S", "E", "W")
    assert VEHICLE_TYPES == ("shev", "cv", "bev")
    assert PLAN_STATUSES == ("optimal", "inaccurate", "slack", "fallback_tail",
                             "fallback_brake", "exit")
    assert all(type(v) is str for v in DIRECTIONS + VEHICLE_TYPES + PLAN_STATUSES)


@pytest.mark.parametrize("enum", [Direction, VehicleType, PlanStatus, EventName, DropReason])
def test_values_are_unique_strings_and_members_equal_them(enum: type[StrEnum]) -> None:
    values = [m.value for m in enum]
    assert len(set(values)) == len(values)
    for m in enum:
        assert m == m.value and hash(m) == hash(m.value) and f"{m}" == m.value


def test_no_module_keeps_its_own_copy() -> None:
    assert messages.DIRECTIONS is DIRECTIONS and scenario.DIRECTIONS is DIRECTIONS
    assert safety.DIRECTIONS is DIRECTIONS and messages.PLAN_STATUSES is PLAN_STATUSES
    assert not hasattr(params, "VEHICLE_TYPES")
    assert messages.STATUS_EXIT is PlanStatus.EXIT


def test_an_unknown_word_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        PlanStatus("great")
    assert vocabulary.EventName("vanished") is EventName.VANISHED
