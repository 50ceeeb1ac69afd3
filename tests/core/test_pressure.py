"""The one pressure rule (core/pressure.py): one entry per channel, each in [0, its max]."""

from __future__ import annotations

import math

import pytest

from core.pressure import PressureError, PressureLimits

LIMITS = PressureLimits.of((30e3, 20e3), cap_pa=25e3)


def test_a_vector_within_the_limits_comes_back_in_pa():
    assert LIMITS.check([30.0, 0.0], scale=1e3) == (30e3, 0.0)
    assert LIMITS.check((1.5e3, 20e3)) == (1.5e3, 20e3)


def test_the_effective_limit_is_the_channel_under_the_cap():
    assert LIMITS.effective_pa == (25e3, 20e3)
    assert PressureLimits.of((30e3,)).effective_pa == (30e3,)


@pytest.mark.parametrize("values, index", [
    ([31.0, 0.0], 0), ([0.0, 20.5], 1), ([-0.1, 0.0], 0), ([math.nan, 0.0], 0),
    ([0.0, math.inf], 1),
])
def test_an_entry_outside_its_channel_is_refused_with_where_and_why(values, index):
    with pytest.raises(PressureError) as err:
        LIMITS.check(values, scale=1e3)
    assert err.value.index == index
    assert err.value.top == (30.0, 20.0)[index]


@pytest.mark.parametrize("values", [[1.0], [1.0, 2.0, 3.0], "ab", None])
def test_a_wrong_length_or_no_vector_is_refused(values):
    with pytest.raises(PressureError) as err:
        LIMITS.check(values)
    assert err.value.index is None and "one per channel" in str(err.value)


def test_the_board_refusal_rule_is_the_same_check():
    from core.devices.base import check_setpoints

    assert check_setpoints((1e3, 2e3), (30e3, 20e3)) == (1e3, 2e3)
    with pytest.raises(ValueError, match=r"channel 2: 25000.0 Pa outside \[0, 20000.0\] Pa"):
        check_setpoints((1e3, 25e3), (30e3, 20e3))
