"""Transfer metrics against hand-computed learning curves."""

import math

import numpy as np
import pytest
from scipy import stats

from sb3_mistransfer.experiments.metrics import (
    area,
    choose_by_area,
    metric_grid,
    paired_difference,
    run_metrics,
    step_curve,
    time_to_threshold,
    transfer_ratio,
    value_after,
)

GRID = metric_grid(10)  # 0, 1, ..., 10 target episodes


def test_grid_includes_the_budget() -> None:
    np.testing.assert_array_equal(metric_grid(10, 4), [0, 4, 8, 10])
    np.testing.assert_array_equal(metric_grid(100, 50), [0, 50, 100])


def test_step_curve_holds_each_iterate_until_the_next_batch_is_used() -> None:
    # iterates after 0, 3 and 7 target episodes
    curve = step_curve(np.array([0.0, 3.0, 7.0]), np.array([0.5, 0.3, 0.1]), GRID)
    np.testing.assert_array_equal(curve, [0.5, 0.5, 0.5, 0.3, 0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.1])
    assert math.isnan(step_curve(np.array([2.0]), np.array([1.0]), np.array([1.0]))[0])


def test_area_is_the_mean_over_target_episode_counts() -> None:
    curve = step_curve(np.array([0.0, 3.0, 7.0]), np.array([0.5, 0.3, 0.1]), GRID)
    assert area(curve, higher_is_better=False) == pytest.approx((3 * 0.5 + 4 * 0.3 + 4 * 0.1) / 11)


def test_time_to_threshold_counts_from_the_last_entry_into_the_band() -> None:
    # dips into the band (< 0.15) at 2, leaves it at 4, enters again at 6 and stays
    values = np.array([0.5, 0.4, 0.1, 0.12, 0.2, 0.3, 0.14, 0.1, 0.09, 0.05, 0.05])
    assert time_to_threshold(GRID, values, 0.15, higher_is_better=False) == 6.0
    # the threshold is strict: sitting exactly on it is outside
    assert time_to_threshold(GRID, np.full(11, 0.15), 0.15, higher_is_better=False) == math.inf
    # higher is better: returns above -10 from episode 8 on, after a dip in and out at 3
    returns = np.array([-20, -15, -12, -9, -11, -14, -12, -11, -8, -7, -6], dtype=float)
    assert time_to_threshold(GRID, returns, -10.0, higher_is_better=True) == 8.0
    # in the band from the start
    assert time_to_threshold(GRID, np.full(11, 0.01), 0.15, higher_is_better=False) == 0.0


def test_a_curve_that_never_enters_or_leaves_at_the_end_has_not_reached() -> None:
    assert time_to_threshold(GRID, np.full(11, 0.3), 0.15, higher_is_better=False) == math.inf
    leaves = np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.2])
    assert time_to_threshold(GRID, leaves, 0.15, higher_is_better=False) == math.inf


def test_a_diverged_run_never_enters_and_has_the_worst_area() -> None:
    # finite and close, then a non-finite gradient: the rest of the curve is inf / NaN
    values = np.array([0.5, 0.1, 0.05, np.inf, np.inf, np.nan, np.nan, np.nan, np.nan, np.nan, np.nan])
    metrics = run_metrics(GRID, values, (0.15,), 1, higher_is_better=False)
    assert metrics.times[0.15] == math.inf
    assert metrics.area == math.inf and metrics.final == math.inf
    assert metrics.jumpstart == 0.1
    returns = run_metrics(GRID, -values, (-0.15,), 1, higher_is_better=True)
    assert returns.area == -math.inf and returns.times[-0.15] == math.inf


def test_jumpstart_and_final() -> None:
    grid = metric_grid(600, 50)
    curve = step_curve(np.array([0.0, 40.0, 120.0, 590.0]), np.array([-19.0, -15.0, -9.0, -5.0]), grid)
    assert value_after(grid, curve, 50) == -15.0  # the policy in force after 50 target episodes
    metrics = run_metrics(grid, curve, (-10.0,), 50, higher_is_better=True)
    assert metrics.jumpstart == -15.0 and metrics.final == -5.0 and metrics.times[-10.0] == 150.0


def test_transfer_ratio_is_above_one_when_transfer_helps_in_both_directions() -> None:
    assert transfer_ratio(0.156, 0.084, higher_is_better=False) == pytest.approx(0.156 / 0.084)
    assert transfer_ratio(0.084, 0.156, higher_is_better=False) < 1
    assert transfer_ratio(100.0, 150.0, higher_is_better=True) == pytest.approx(1.5)  # positive returns
    assert transfer_ratio(-17.1, -9.1, higher_is_better=True) == pytest.approx(17.1 / 9.1)  # negative returns
    assert transfer_ratio(-9.1, -17.1, higher_is_better=True) < 1
    assert math.isnan(transfer_ratio(-1.0, 2.0, higher_is_better=True))
    assert math.isnan(transfer_ratio(math.inf, 0.1, higher_is_better=False))


def test_the_step_chosen_by_area_is_the_hand_written_argmin() -> None:
    rng = np.random.default_rng(0)
    areas = {f"step-{k}": list(rng.uniform(0.05, 0.5, size=6)) for k in range(7)}
    lowest = "step-0"
    for key, values in areas.items():
        if np.mean(values) < np.mean(areas[lowest]):
            lowest = key
    assert choose_by_area(areas, higher_is_better=False) == lowest
    highest = "step-0"
    for key, values in areas.items():
        if np.mean(values) > np.mean(areas[highest]):
            highest = key
    assert choose_by_area(areas, higher_is_better=True) == highest
    # a step that diverged on one seed is never chosen, however good the other seeds are
    areas["lucky"] = [0.001] * 5 + [math.inf]
    assert choose_by_area(areas, higher_is_better=False) == lowest


def test_paired_interval_by_hand() -> None:
    a = {0: 0.10, 1: 0.12, 2: 0.08, 3: 0.11, 7: 0.5}  # seed 7 has no partner
    b = {0: 0.20, 1: 0.19, 2: 0.18, 3: 0.20, 9: 0.1}
    diffs = [0.10, 0.07, 0.10, 0.09]  # b - a: lower is better, positive = a better
    mean = sum(diffs) / 4
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / 3)
    half = stats.t.ppf(0.975, 3) * sd / 2
    result = paired_difference(a, b, higher_is_better=False)
    assert result.n == 4
    assert result.mean == pytest.approx(mean) and result.half_width == pytest.approx(half)
    assert result.verdict == "better"
    assert paired_difference(b, a, higher_is_better=False).verdict == "worse"
    assert paired_difference(a, b, higher_is_better=True).mean == pytest.approx(-mean)
    same = paired_difference({0: 1.0, 1: 2.0}, {0: 2.0, 1: 1.0}, higher_is_better=True)
    assert same.verdict == "no significant difference"
