"""The size table's spreads and the plausibility gate on a learnt size (model/size_priors.py)."""

from __future__ import annotations

import math

import pytest

from model.geometry.size_priors import (
    ALL_PRIORS,
    DEFAULT_LOG_SPREAD,
    PLAUSIBLE_SPREADS,
    SIZE_STD,
    TYPICAL_LOG_SPREAD,
    plausible_size,
    size_log_spread,
)


def test_a_published_spread_is_the_relative_std_widened_by_a_second_dataset() -> None:
    # cyclist: one dataset, the spread is std / mean
    for got, std, mean in zip(
        size_log_spread("cyclist"), SIZE_STD["cyclist"], ALL_PRIORS["cyclist"], strict=True
    ):
        assert got == pytest.approx(std / mean)
    # car: KITTI's and nuScenes' means differ; the spread is wider than KITTI's alone
    for got, std, mean in zip(
        size_log_spread("car"), SIZE_STD["car"], ALL_PRIORS["car"], strict=True
    ):
        assert got > std / mean
    assert size_log_spread("chair") == (DEFAULT_LOG_SPREAD,) * 3  # a dataset mean, no spread
    assert size_log_spread("lamp") == (TYPICAL_LOG_SPREAD,) * 3  # a typical size


def test_the_far_nuscenes_car_of_issue_24_is_no_car_but_a_real_nuscenes_car_is() -> None:
    assert not plausible_size((1.56, 0.66, 0.87), "car")
    assert plausible_size((4.73, 1.96, 1.91), "car")
    assert plausible_size(ALL_PRIORS["car"], "car")


def test_the_gate_is_per_axis_at_the_stated_number_of_spreads() -> None:
    mean, spread = ALL_PRIORS["pedestrian"], size_log_spread("pedestrian")
    inside = math.exp(0.99 * PLAUSIBLE_SPREADS * spread[1])
    outside = math.exp(1.01 * PLAUSIBLE_SPREADS * spread[1])
    assert plausible_size((mean[0], mean[1] * inside, mean[2]), "pedestrian")
    assert not plausible_size((mean[0], mean[1] * outside, mean[2]), "pedestrian")
    assert not plausible_size((mean[0], mean[1] / outside, mean[2]), "pedestrian")


@pytest.mark.parametrize(
    "size", [(0.0, 1.0, 1.0), (-1.0, 1.0, 1.0), (math.nan, 1.0, 1.0), (1.0, 1.0)]
)
def test_a_degenerate_size_is_never_plausible(size: tuple) -> None:
    assert not plausible_size(size, "car")
    assert not plausible_size(size, None)


def test_a_category_the_table_does_not_know_has_nothing_to_check() -> None:
    assert plausible_size((100.0, 0.01, 3.0), None)
    assert plausible_size((100.0, 0.01, 3.0), "spaceship")


def test_which_horizontal_side_is_the_length_is_a_convention() -> None:
    """SUN RGB-D's table is 0.79 long and 1.28 wide; a 1.3 × 0.8 one is the same table."""
    length, height, width = ALL_PRIORS["table"]
    assert plausible_size((width, height, length), "table")
    assert not plausible_size((width, height * 3.0, length), "table")
